"""Bad input: every checked argument raises a package exception that names it (docs/architecture.md, conventions).

Each case is one callable that must raise; the exception must subclass :class:`dualmpc.DualMPCError` and
:class:`ValueError` or :class:`TypeError`, and its message must name the argument.
"""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc import _validate as v

NAN, INF = float("nan"), float("inf")
SYS = dm.double_integrator(0.1)
Q = np.diag([10.0, 1.0])
R = np.eye(1)
COST = dm.MPCCost(Q=Q, R=R, P=Q, N=3, u_min=-10.0, u_max=10.0)
TH = SYS.theta
S6 = np.eye(6)
Z = np.array([0.4, 0.1, 1.0])
XN = np.array([0.4, 0.2])
BEL = dm.Belief(TH, S6, 2)
H2 = np.array([[2.0, 0.5], [0.5, 1.0]])
F2 = np.array([1.0, -1.0])
LB2, UB2 = -np.ones(2), np.ones(2)


def _with(arr, index, value):
    out = np.array(arr, dtype=float)
    out[index] = value
    return out


NONSYM6 = _with(S6, (0, 1), 0.5)
INDEF6 = _with(S6, (0, 0), -1.0)
NONSYM2 = np.array([[1.0, 0.3], [0.0, 1.0]])
INDEF2 = np.diag([1.0, -1.0])
COST_KW = {"Q": Q, "R": R, "P": Q, "N": 3, "u_min": -10.0, "u_max": 10.0}


def _cost(**kw):
    return dm.MPCCost(**{**COST_KW, **kw})


def _dual(**kw):
    return dm.DualPolicy(**{"cost": COST, "alpha": 1.0, "sigma_w2": 5e-4, **kw})


def _blr(**kw):
    args = {"theta": TH, "Sigma": S6, "z": Z, "x_next": XN, "sigma_w2": 5e-4}
    args.update(kw)
    return dm.blr_update(args.pop("theta"), args.pop("Sigma"), args.pop("z"), args.pop("x_next"), **args)


def _qp(**kw):
    args = {"H": H2, "f": F2, "lb": LB2, "ub": UB2}
    args.update(kw)
    return dm.solve_box_qp(args.pop("H"), args.pop("f"), args.pop("lb"), args.pop("ub"), **args)


def _mah(**kw):
    return dm.max_alpha_hessian(
        **{"A": SYS.A, "B": SYS.B, "Sigma": S6, "Q": Q, "R": R, "P": Q, "N": 3, "sigma_w2": 5e-4, **kw}
    )


# (id, thunk, exception, regex on the message naming the argument)
CASES = [
    # --- systems
    ("system-A-not-square", lambda: dm.LinearSystem(A=np.ones((2, 3)), B=np.ones((2, 1)), sigma_w2=1.0), dm.ShapeError, r"^A: "),
    ("system-A-1d", lambda: dm.LinearSystem(A=np.ones(2), B=np.ones((2, 1)), sigma_w2=1.0), dm.ShapeError, r"^A: "),
    ("system-B-rows", lambda: dm.LinearSystem(A=np.eye(2), B=np.ones((3, 1)), sigma_w2=1.0), dm.ShapeError, r"^B: "),
    ("system-B-no-input", lambda: dm.LinearSystem(A=np.eye(2), B=np.ones((2, 0)), sigma_w2=1.0), dm.ShapeError, r"^B: "),
    ("system-A-nan", lambda: dm.LinearSystem(A=_with(np.eye(2), (1, 0), NAN), B=np.ones((2, 1)), sigma_w2=1.0), dm.NonFiniteError, r"^A: "),
    ("system-B-inf", lambda: dm.LinearSystem(A=np.eye(2), B=_with(np.ones((2, 1)), (0, 0), INF), sigma_w2=1.0), dm.NonFiniteError, r"^B: "),
    ("system-A-string", lambda: dm.LinearSystem(A="eye", B=np.ones((2, 1)), sigma_w2=1.0), dm.InvalidTypeError, r"^A: "),
    ("system-sigma-zero", lambda: dm.LinearSystem(A=np.eye(2), B=np.ones((2, 1)), sigma_w2=0.0), dm.OutOfRangeError, r"^sigma_w2: "),
    ("system-sigma-negative", lambda: dm.LinearSystem(A=np.eye(2), B=np.ones((2, 1)), sigma_w2=-1.0), dm.OutOfRangeError, r"^sigma_w2: "),
    ("system-sigma-nan", lambda: dm.LinearSystem(A=np.eye(2), B=np.ones((2, 1)), sigma_w2=NAN), dm.NonFiniteError, r"^sigma_w2: "),
    ("system-sigma-string", lambda: dm.LinearSystem(A=np.eye(2), B=np.ones((2, 1)), sigma_w2="5e-4"), dm.InvalidTypeError, r"^sigma_w2: "),
    ("di-Ts-zero", lambda: dm.double_integrator(0.0), dm.OutOfRangeError, r"^Ts: "),
    ("di-Ts-inf", lambda: dm.double_integrator(INF), dm.NonFiniteError, r"^Ts: "),
    ("di-sigma-negative", lambda: dm.double_integrator(0.1, sigma_w2=-5e-4), dm.OutOfRangeError, r"^sigma_w2: "),
    ("step-x-shape", lambda: SYS.step(np.ones(3), np.ones(1)), dm.ShapeError, r"^x: "),
    ("step-u-nan", lambda: SYS.step(np.ones(2), [NAN]), dm.NonFiniteError, r"^u: "),
    ("step-w-shape", lambda: SYS.step(np.ones(2), np.ones(1), np.ones(3)), dm.ShapeError, r"^w: "),
    # --- belief
    ("blr-theta-shape", lambda: _blr(theta=np.ones(5)), dm.ShapeError, r"^theta: "),
    ("blr-theta-nan", lambda: _blr(theta=_with(TH, 2, NAN)), dm.NonFiniteError, r"^theta: "),
    ("blr-Sigma-shape", lambda: _blr(Sigma=np.eye(5)), dm.ShapeError, r"^Sigma: "),
    ("blr-Sigma-nonsym", lambda: _blr(Sigma=NONSYM6), dm.NotSymmetricError, r"^Sigma: "),
    ("blr-Sigma-indefinite", lambda: _blr(Sigma=INDEF6), dm.NotPositiveDefiniteError, r"^Sigma: "),
    ("blr-Sigma-inf", lambda: _blr(Sigma=_with(S6, (3, 3), INF)), dm.NonFiniteError, r"^Sigma: "),
    ("blr-z-nan", lambda: _blr(z=_with(Z, 2, NAN)), dm.NonFiniteError, r"^z: "),
    ("blr-z-too-short", lambda: _blr(z=np.ones(2)), dm.ShapeError, r"^z: "),
    ("blr-xnext-inf", lambda: _blr(x_next=_with(XN, 0, -INF)), dm.NonFiniteError, r"^x_next: "),
    ("blr-sigma-zero", lambda: _blr(sigma_w2=0.0), dm.OutOfRangeError, r"^sigma_w2: "),
    ("blr-sigma-nan", lambda: _blr(sigma_w2=NAN), dm.NonFiniteError, r"^sigma_w2: "),
    ("blr-sigma-string", lambda: _blr(sigma_w2="0.1"), dm.InvalidTypeError, r"^sigma_w2: "),
    ("blr-form-unknown", lambda: _blr(form="kalman"), dm.OutOfRangeError, r"^form: "),
    ("belief-theta-nan", lambda: dm.Belief(_with(TH, 0, NAN), S6, 2), dm.NonFiniteError, r"^theta: "),
    ("belief-theta-length", lambda: dm.Belief(np.ones(5), np.eye(5), 2), dm.ShapeError, r"^theta: "),
    ("belief-Sigma-indefinite", lambda: dm.Belief(TH, INDEF6, 2), dm.NotPositiveDefiniteError, r"^Sigma: "),
    ("belief-Sigma-nonsym", lambda: dm.Belief(TH, NONSYM6, 2), dm.NotSymmetricError, r"^Sigma: "),
    ("belief-n-zero", lambda: dm.Belief(TH, S6, 0), dm.OutOfRangeError, r"^n: "),
    ("belief-n-string", lambda: dm.Belief(TH, S6, "2"), dm.InvalidTypeError, r"^n: "),
    ("belief-update-x-shape", lambda: BEL.update(np.ones(3), [1.0], XN, sigma_w2=5e-4), dm.ShapeError, r"^x: "),
    ("belief-update-u-nan", lambda: BEL.update(np.ones(2), [NAN], XN, sigma_w2=5e-4), dm.NonFiniteError, r"^u: "),
    ("belief-update-sigma", lambda: BEL.update(np.ones(2), [1.0], XN, sigma_w2=-1.0), dm.OutOfRangeError, r"^sigma_w2: "),
    ("vec-1d", lambda: dm.vec(np.ones(3)), dm.ShapeError, r"^Theta: "),
    ("mat-length", lambda: dm.mat(np.ones(6), 4), dm.ShapeError, r"^theta: "),
    ("mat-n-zero", lambda: dm.mat(np.ones(6), 0), dm.OutOfRangeError, r"^n: "),
    ("mat-n-string", lambda: dm.mat(np.ones(6), "2"), dm.InvalidTypeError, r"^n: "),
    ("regressor-n-zero", lambda: dm.regressor(Z, 0), dm.OutOfRangeError, r"^n: "),
    ("infogain-Sigma-indefinite", lambda: dm.information_gain(INDEF6, Z, sigma_w2=1.0, n=2), dm.NotPositiveDefiniteError, r"^Sigma: "),
    ("infogain-Sigma-shape", lambda: dm.information_gain(np.eye(4), Z, sigma_w2=1.0, n=2), dm.ShapeError, r"^Sigma: "),
    ("infogain-z-nan", lambda: dm.information_gain(S6, _with(Z, 0, NAN), sigma_w2=1.0, n=2), dm.NonFiniteError, r"^z: "),
    ("infogain-sigma-zero", lambda: dm.information_gain(S6, Z, sigma_w2=0.0, n=2), dm.OutOfRangeError, r"^sigma_w2: "),
    ("infogain-n-string", lambda: dm.information_gain(S6, Z, sigma_w2=1.0, n="2"), dm.InvalidTypeError, r"^n: "),
    ("infogain-approx-sigma", lambda: dm.information_gain_approx(S6, Z, sigma_w2=-1.0, n=2), dm.OutOfRangeError, r"^sigma_w2: "),
    ("infogain-approx-nonsym", lambda: dm.information_gain_approx(NONSYM6, Z, sigma_w2=1.0, n=2), dm.NotSymmetricError, r"^Sigma: "),
    ("infogain-approx-z-inf", lambda: dm.information_gain_approx(S6, _with(Z, 1, INF), sigma_w2=1.0, n=2), dm.NonFiniteError, r"^z: "),
    ("mahalanobis-Sigma-indefinite", lambda: dm.mahalanobis2(TH, TH, INDEF6), dm.NotPositiveDefiniteError, r"^Sigma: "),
    ("mahalanobis-theta-nan", lambda: dm.mahalanobis2(TH, _with(TH, 0, NAN), S6), dm.NonFiniteError, r"^theta: "),
    ("mahalanobis-theta-shape", lambda: dm.mahalanobis2(TH, np.ones(5), S6), dm.ShapeError, r"^theta: "),
    # --- information
    ("W-sigma-zero", lambda: dm.info_weight(S6, sigma_w2=0.0, n=2), dm.OutOfRangeError, r"^sigma_w2: "),
    ("W-Sigma-not-square", lambda: dm.info_weight(np.ones((6, 4)), sigma_w2=1.0, n=2), dm.ShapeError, r"^Sigma: "),
    ("W-Sigma-not-multiple", lambda: dm.info_weight(np.eye(5), sigma_w2=1.0, n=2), dm.ShapeError, r"^Sigma: "),
    ("W-Sigma-nan", lambda: dm.info_weight(_with(S6, (0, 0), NAN), sigma_w2=1.0, n=2), dm.NonFiniteError, r"^Sigma: "),
    ("W-Sigma-nonsym", lambda: dm.info_weight(NONSYM6, sigma_w2=1.0, n=2), dm.NotSymmetricError, r"^Sigma: "),
    ("W-Sigma-indefinite", lambda: dm.info_weight(INDEF6, sigma_w2=1.0, n=2), dm.NotPositiveDefiniteError, r"^Sigma: "),
    ("W-n-zero", lambda: dm.info_weight(S6, sigma_w2=1.0, n=0), dm.OutOfRangeError, r"^n: "),
    ("alpha-stage-Q-indefinite", lambda: dm.max_alpha_stage(S6, Q=INDEF2, R=R, sigma_w2=1.0), dm.NotPositiveDefiniteError, r"^Q: "),
    ("alpha-stage-Q-nonsym", lambda: dm.max_alpha_stage(S6, Q=NONSYM2, R=R, sigma_w2=1.0), dm.NotSymmetricError, r"^Q: "),
    ("alpha-stage-R-zero", lambda: dm.max_alpha_stage(S6, Q=Q, R=np.zeros((1, 1)), sigma_w2=1.0), dm.NotPositiveDefiniteError, r"^R: "),
    ("alpha-stage-Q-nan", lambda: dm.max_alpha_stage(S6, Q=_with(Q, (0, 0), NAN), R=R, sigma_w2=1.0), dm.NonFiniteError, r"^Q: "),
    ("alpha-stage-sigma", lambda: dm.max_alpha_stage(S6, Q=Q, R=R, sigma_w2=-1.0), dm.OutOfRangeError, r"^sigma_w2: "),
    ("alpha-hess-P-indefinite", lambda: _mah(P=INDEF2), dm.NotPositiveDefiniteError, r"^P: "),
    ("alpha-hess-P-nonsym", lambda: _mah(P=NONSYM2), dm.NotSymmetricError, r"^P: "),
    ("alpha-hess-N-zero", lambda: _mah(N=0), dm.OutOfRangeError, r"^N: "),
    ("alpha-hess-N-float", lambda: _mah(N=2.5), dm.InvalidTypeError, r"^N: "),
    ("alpha-hess-A-shape", lambda: _mah(A=np.eye(3)), dm.ShapeError, r"^A: "),
    ("alpha-hess-B-inf", lambda: _mah(B=_with(SYS.B, (0, 0), INF)), dm.NonFiniteError, r"^B: "),
    # --- box QP
    ("qp-H-nonsym", lambda: _qp(H=NONSYM2), dm.NotSymmetricError, r"^H: "),
    ("qp-H-not-square", lambda: _qp(H=np.ones((2, 3))), dm.ShapeError, r"^H: "),
    ("qp-H-inf", lambda: _qp(H=_with(H2, (0, 0), INF)), dm.NonFiniteError, r"^H: "),
    ("qp-f-shape", lambda: _qp(f=np.ones(3)), dm.ShapeError, r"^f: "),
    ("qp-f-nan", lambda: _qp(f=_with(F2, 1, NAN)), dm.NonFiniteError, r"^f: "),
    ("qp-lb-nan", lambda: _qp(lb=_with(LB2, 0, NAN)), dm.OutOfRangeError, r"^lb: "),
    ("qp-ub-nan", lambda: _qp(ub=_with(UB2, 0, NAN)), dm.OutOfRangeError, r"^ub: "),
    ("qp-lb-above-ub", lambda: _qp(lb=np.array([2.0, -1.0])), dm.OutOfRangeError, r"^lb, ub: .*lb = 2 > ub = 1"),
    ("qp-empty-box", lambda: _qp(lb=np.array([INF, -1.0]), ub=np.array([INF, 1.0])), dm.OutOfRangeError, r"^lb, ub: "),
    ("qp-lb-shape", lambda: _qp(lb=np.ones(3)), dm.ShapeError, r"^lb: "),
    ("qp-tol-zero", lambda: _qp(tol=0.0), dm.OutOfRangeError, r"^tol: "),
    ("qp-tol-nan", lambda: _qp(tol=NAN), dm.NonFiniteError, r"^tol: "),
    ("qp-tol-string", lambda: _qp(tol="1e-10"), dm.InvalidTypeError, r"^tol: "),
    ("qp-pdtol-negative", lambda: _qp(pd_tol=-1.0), dm.OutOfRangeError, r"^pd_tol: "),
    ("qp-maxenum-large", lambda: _qp(max_enum_size=17), dm.OutOfRangeError, r"^max_enum_size: "),
    ("qp-maxenum-zero", lambda: _qp(max_enum_size=0), dm.OutOfRangeError, r"^max_enum_size: "),
    ("qp-nonconvex-unknown", lambda: _qp(nonconvex="maybe"), dm.OutOfRangeError, r"^nonconvex: "),
    ("qp-method-unknown", lambda: _qp(method="simplex"), dm.OutOfRangeError, r"^method: "),
    ("qp-onfailure-unknown", lambda: _qp(on_failure="ignore"), dm.OutOfRangeError, r"^on_failure: "),
    ("qp-warmstart-shape", lambda: _qp(warm_start=np.zeros(3)), dm.ShapeError, r"^warm_start: "),
    ("qp-warmstart-nan", lambda: _qp(warm_start=np.array([NAN, 0.0])), dm.NonFiniteError, r"^warm_start: "),
    ("qp-warmstart-value", lambda: _qp(warm_start=np.array([2.0, 0.0])), dm.OutOfRangeError, r"^warm_start: expected entries -1 .* found 2 at index \(0,\)"),
    ("qp-warmstart-half", lambda: _qp(warm_start=np.array([0.5, 0.0])), dm.OutOfRangeError, r"^warm_start: .* found 0\.5"),
    ("qp-warmstart-batch", lambda: _qp(H=np.broadcast_to(H2, (4, 2, 2)), warm_start=np.zeros((3, 2))), dm.ShapeError, r"^warm_start, H, f, lb, ub: .*warm_start \(3,\), H, f, lb, ub \(4,\)"),
    ("qp-batch-H-f", lambda: _qp(H=np.broadcast_to(H2, (4, 2, 2)), f=np.ones((5, 2))), dm.ShapeError, r"^H, f, lb, ub: expected batch shapes .* found H \(4,\), f \(5,\), lb \(\), ub \(\)"),
    ("qp-batch-lb", lambda: _qp(lb=-np.ones((3, 2)), ub=np.ones((2, 2))), dm.ShapeError, r"^H, f, lb, ub: .*lb \(3,\), ub \(2,\)"),
    ("qp-k-zero", lambda: _qp(H=np.zeros((0, 0)), f=np.zeros(0), lb=np.zeros(0), ub=np.zeros(0)), dm.ShapeError, r"^H: expected at least one decision variable"),
    ("qp-threads-zero", lambda: _qp(threads=0), dm.OutOfRangeError, r"^threads: "),
    ("qp-threads-float", lambda: _qp(threads=2.0), dm.InvalidTypeError, r"^threads: "),
    ("qp-maxiter-zero", lambda: _qp(max_iter=0), dm.OutOfRangeError, r"^max_iter: "),
    ("qp-batch-numba", lambda: _qp(H=np.broadcast_to(H2, (4, 2, 2)), f=np.ones((5, 2)), backend="numba"), dm.ShapeError, r"^H, f, lb, ub: "),
    # --- MPC cost
    ("cost-Q-nonsym", lambda: _cost(Q=NONSYM2), dm.NotSymmetricError, r"^Q: "),
    ("cost-Q-indefinite", lambda: _cost(Q=INDEF2), dm.NotPositiveDefiniteError, r"^Q: "),
    ("cost-Q-nan", lambda: _cost(Q=_with(Q, (1, 1), NAN)), dm.NonFiniteError, r"^Q: "),
    ("cost-Q-string", lambda: _cost(Q="diag(10, 1)"), dm.InvalidTypeError, r"^Q: "),
    ("cost-R-zero", lambda: _cost(R=0.0), dm.NotPositiveDefiniteError, r"^R: "),
    ("cost-R-inf", lambda: _cost(R=INF), dm.NonFiniteError, r"^R: "),
    ("cost-P-indefinite", lambda: _cost(P=INDEF2), dm.NotPositiveDefiniteError, r"^P: "),
    ("cost-P-nonsym", lambda: _cost(P=NONSYM2), dm.NotSymmetricError, r"^P: "),
    ("cost-P-shape", lambda: _cost(P=np.eye(3)), dm.ShapeError, r"^P: "),
    ("cost-N-zero", lambda: _cost(N=0), dm.OutOfRangeError, r"^N: "),
    ("cost-N-float", lambda: _cost(N=3.0), dm.InvalidTypeError, r"^N: "),
    ("cost-umin-above-umax", lambda: _cost(u_min=5.0, u_max=-5.0), dm.OutOfRangeError, r"^u_min, u_max: "),
    ("cost-umin-nan", lambda: _cost(u_min=NAN), dm.NonFiniteError, r"^u_min: "),
    ("cost-umax-minus-inf", lambda: _cost(u_max=-INF), dm.OutOfRangeError, r"^u_max: "),  # +inf is allowed
    ("cost-umin-shape", lambda: _cost(u_min=[-1.0, -2.0]), dm.ShapeError, r"^u_min: "),
    ("cost-umax-string", lambda: _cost(u_max="10"), dm.InvalidTypeError, r"^u_max: "),
    ("cost-from-dict-unknown", lambda: dm.MPCCost.from_dict({**COST_KW, "horizon": 3}), dm.UnknownKeywordError, r"^MPCCost: .*unknown \['horizon'\]"),
    # --- policies
    ("dual-alpha-negative", lambda: _dual(alpha=-0.1), dm.OutOfRangeError, r"^alpha: "),
    ("dual-alpha-string", lambda: _dual(alpha="1"), dm.InvalidTypeError, r"^alpha: "),
    ("dual-alpha-nan", lambda: _dual(alpha=NAN), dm.NonFiniteError, r"^alpha: "),
    ("dual-alpha-inf", lambda: _dual(alpha=INF), dm.NonFiniteError, r"^alpha: "),
    ("dual-alpha-bool", lambda: _dual(alpha=True), dm.InvalidTypeError, r"^alpha: "),
    ("dual-sigma-zero", lambda: _dual(sigma_w2=0.0), dm.OutOfRangeError, r"^sigma_w2: "),
    ("dual-nonconvex-unknown", lambda: _dual(nonconvex="ignore"), dm.OutOfRangeError, r"^nonconvex: "),
    ("dual-clip-fraction-one", lambda: _dual(clip_fraction=1.0), dm.OutOfRangeError, r"^clip_fraction: "),
    ("dual-cost-type", lambda: _dual(cost={"Q": Q}), dm.InvalidTypeError, r"^cost: "),
    ("ce-cost-type", lambda: dm.CEPolicy("cost"), dm.InvalidTypeError, r"^cost: "),
    ("ce-x-shape", lambda: dm.CEPolicy(COST)(np.ones(3), BEL), dm.ShapeError, r"^x: "),
    ("ce-x-nan", lambda: dm.CEPolicy(COST)(np.array([NAN, 0.0]), BEL), dm.NonFiniteError, r"^x: "),
    ("ce-belief-type", lambda: dm.CEPolicy(COST)(np.ones(2), (TH, S6)), dm.InvalidTypeError, r"^belief: "),
    ("ce-belief-dims", lambda: dm.CEPolicy(COST)(np.ones(2), dm.Belief(np.ones(8), np.eye(8), 2)), dm.ShapeError, r"^belief: "),
    ("dual-x-inf", lambda: _dual()(np.array([INF, 0.0]), BEL), dm.NonFiniteError, r"^x: "),
    ("oracle-system-type", lambda: dm.OraclePolicy(cost=COST, system=(SYS.A, SYS.B)), dm.InvalidTypeError, r"^system: "),
    ("oracle-system-dims", lambda: dm.OraclePolicy(cost=COST, system=dm.LinearSystem(A=np.eye(3), B=np.ones((3, 1)), sigma_w2=1.0)), dm.ShapeError, r"^system: "),
    ("oracle-x-shape", lambda: dm.OraclePolicy(cost=COST, system=SYS)(np.ones((4, 3))), dm.ShapeError, r"^x: "),
    ("make-policy-unknown-kw", lambda: dm.make_policy("dual", cost=COST, alpha=1.0, sigma_w2=5e-4, beta=2.0), dm.UnknownKeywordError, r"^make_policy\('dual'\): .*unknown \['beta'\]"),
    ("make-policy-ce-alpha", lambda: dm.make_policy("ce", cost=COST, alpha=1.0), dm.UnknownKeywordError, r"^make_policy\('ce'\): .*unknown \['alpha'\]"),
    ("make-policy-kind", lambda: dm.make_policy("mpc", cost=COST), dm.OutOfRangeError, r"^kind: "),
    ("as-policy-m-zero", lambda: dm.as_policy(lambda x, b: x, m=0), dm.OutOfRangeError, r"^m: "),
    ("as-policy-not-callable", lambda: dm.as_policy("ce", m=1), dm.InvalidTypeError, r"^fn: "),
    # --- metrics
    ("G-eps-zero", lambda: dm.covariance_sensitivity(np.ones(1), np.zeros(1), S6, eps=0.0), dm.OutOfRangeError, r"^eps: "),
    ("G-eps-negative", lambda: dm.covariance_sensitivity(np.ones(1), np.zeros(1), S6, eps=-0.05), dm.OutOfRangeError, r"^eps: "),
    ("G-eps-nan", lambda: dm.covariance_sensitivity(np.ones(1), np.zeros(1), S6, eps=NAN), dm.NonFiniteError, r"^eps: "),
    ("G-eps-string", lambda: dm.covariance_sensitivity(np.ones(1), np.zeros(1), S6, eps="0.05"), dm.InvalidTypeError, r"^eps: "),
]  # fmt: skip


@pytest.mark.parametrize(("thunk", "exc", "pattern"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_raises_package_error_naming_the_argument(thunk, exc, pattern):
    assert issubclass(exc, dm.DualMPCError)
    assert issubclass(exc, (ValueError, TypeError))
    with pytest.raises(exc, match=pattern):
        thunk()


def test_case_ids_are_unique():
    ids = [c[0] for c in CASES]
    assert len(ids) == len(set(ids))


def test_every_exception_class_is_a_package_error_and_a_builtin():
    for exc, builtin in [
        (dm.ShapeError, ValueError),
        (dm.NonFiniteError, ValueError),
        (dm.NotSymmetricError, ValueError),
        (dm.NotPositiveDefiniteError, ValueError),
        (dm.OutOfRangeError, ValueError),
        (dm.InvalidTypeError, TypeError),
        (dm.UnknownKeywordError, TypeError),
        (dm.ConfigError, ValueError),
        (dm.NonConvexError, ValueError),
        (dm.ProblemTooLargeError, ValueError),
        (dm.UncertifiedSolutionError, ArithmeticError),
    ]:
        assert issubclass(exc, dm.DualMPCError) and issubclass(exc, builtin), exc


def test_messages_show_expected_and_found():
    """The design's message form: '<name>: expected <what>, found <what>'."""
    with pytest.raises(dm.ShapeError, match=r"^P: expected shape \(2, 2\), found \(3, 3\)$"):
        _cost(P=np.eye(3))
    with pytest.raises(dm.OutOfRangeError, match=r"^alpha: expected a value >= 0, found -0\.1$"):
        _dual(alpha=-0.1)
    with pytest.raises(dm.NotPositiveDefiniteError, match=r"^Sigma: .*smallest eigenvalue -1$"):
        _blr(Sigma=INDEF6)


def test_validators_accept_good_input():
    """The shared checks pass what they should (the other side of every branch above)."""
    assert v.scalar("a", np.float32(0.5), low=0.0) == 0.5
    assert v.scalar("a", np.array(2.0), low=0.0, low_open=True) == 2.0
    assert v.integer("k", np.int64(3), low=1) == 3
    S = v.positive_definite("S", np.array([[2.0, 1.0], [1.0 + 1e-14, 2.0]]))  # asymmetry below the tolerance
    assert np.array_equal(S, S.T)
    assert v.positive_definite("S", np.zeros((2, 2)), semi=True).shape == (2, 2)
    assert v.array("x", np.ones((4, 3)), (3,)).shape == (4, 3)
    assert v.array("lb", [-np.inf, 0.0], (2,), finite=False)[0] == -np.inf
