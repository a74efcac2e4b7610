"""The global references of ``tests/qp/reference.py`` and the paper's QP instances of :mod:`dualmpc.policies.instances`.

SCIP (:func:`tests.qp.reference.scip_global`) must agree with exact face enumeration on random and paper
non-convex box QPs; :func:`dualmpc.policies.instances.paper_dual_qps` must be reproducible from its seed and
give convex, indefinite and concave problems; :func:`dualmpc.policies.instances.dual_qp` must be the QP that
:class:`dualmpc.DualPolicy` solves.
"""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.exceptions import NotPositiveDefiniteError, OutOfRangeError, ShapeError
from dualmpc.model.belief import vec
from dualmpc.model.systems import double_integrator
from dualmpc.policies.instances import dual_qp, paper_dual_qps
from dualmpc.qp.box import solve_box_qp
from dualmpc.qp.condense import mpc_cost
from tests.qp.reference import box_objective, enumerate_box, scip_global

RTOL = 1e-7


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(2025_07, spawn_key=key))


def _nonconvex_qp(rng: np.random.Generator, k: int) -> tuple[np.ndarray, ...]:
    """A random box QP with at least one negative eigenvalue (mixed inertia: from one negative to all)."""
    V, _ = np.linalg.qr(rng.standard_normal((k, k)))
    lam = rng.standard_normal(k) * np.exp(rng.uniform(-1.0, 2.0, k))
    lam[0] = -abs(lam[0]) - 0.1
    H = (V * lam) @ V.T
    H = 0.5 * (H + H.T)
    f = rng.standard_normal(k) * 3.0
    lb = -rng.uniform(0.2, 2.0, k)
    ub = rng.uniform(0.2, 2.0, k)
    return H, f, lb, ub


def _agree(res, H, f, lb, ub) -> None:
    _, ref = enumerate_box(H, f, lb, ub)
    assert res.proved_optimal, res.status
    assert res.u is not None and np.all(res.u >= lb) and np.all(res.u <= ub)
    assert abs(res.objective - ref) <= RTOL * max(1.0, abs(ref)), (res.objective, ref)
    assert res.objective == pytest.approx(box_objective(H, f, res.u), rel=1e-14, abs=1e-14)
    # the dual bound is a lower bound, up to SCIP's feasibility tolerance on the scaled objective
    assert res.dual_bound <= ref + RTOL * max(1.0, abs(ref))


# ----------------------------------------------------------------------------------------------------------------------
# SCIP against enumeration


def test_scip_agrees_with_enumeration_on_50_random_nonconvex_qps():
    for i in range(50):
        rng = _rng(1, i)
        k = int(rng.integers(1, 9))
        qp = _nonconvex_qp(rng, k)
        _agree(scip_global(*qp, time_limit=30.0), *qp)


def test_scip_agrees_with_enumeration_on_paper_instances():
    qps = paper_dual_qps(8, 12, seed=11)
    assert {"convex", "concave"} <= set(qps.curvature)
    for qp in qps:
        _agree(scip_global(*qp, time_limit=30.0), *qp)


def test_scip_convex_problem_and_fields():
    H = np.array([[2.0, 0.5], [0.5, 1.0]])
    f = np.array([-1.0, 3.0])
    lb, ub = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    res = scip_global(H, f, lb, ub)
    sol = solve_box_qp(H, f, lb, ub)
    assert res.status == "optimal" and res.proved_optimal
    np.testing.assert_allclose(res.u, sol.u, atol=1e-6)
    assert res.objective == pytest.approx(float(sol.objective), rel=1e-9)
    assert res.seconds >= 0.0 and res.gap >= -1e-9


def test_scip_with_linear_constraints():
    # concave, separable: on the simplex corner {u >= 0, u1 + u2 <= 1} the minimum -1 sits at (1, 0) or (0, 1)
    H = -2.0 * np.eye(2)
    res = scip_global(H, np.zeros(2), np.zeros(2), np.full(2, 5.0), G=np.ones((1, 2)), h=np.ones(1))
    assert res.proved_optimal
    assert res.objective == pytest.approx(-1.0, abs=1e-7)
    assert res.u is not None and res.u.sum() <= 1.0 + 1e-7
    # a constraint that is never binding leaves the box problem unchanged
    qp = _nonconvex_qp(_rng(2), 3)
    loose = scip_global(*qp, G=np.ones((1, 3)), h=np.array([100.0]))
    _agree(loose, *qp)


def test_enumerate_box_is_the_global_minimum():
    H, f, lb, ub = _nonconvex_qp(_rng(3), 5)
    u, obj = enumerate_box(H, f, lb, ub)
    assert obj == pytest.approx(box_objective(H, f, u), rel=1e-12)
    # no vertex of the box is better (a concave direction makes the minimiser a vertex-or-face point)
    rng = _rng(4)
    for _ in range(200):
        w = np.where(rng.random(5) < 0.5, lb, ub)
        assert box_objective(H, f, w) >= obj - 1e-9 * max(1.0, abs(obj))


# ----------------------------------------------------------------------------------------------------------------------
# paper_dual_qps


def test_paper_dual_qps_reproducible_from_the_seed():
    a = paper_dual_qps(6, 20, seed=5)
    b = paper_dual_qps(6, 20, seed=5)
    for name in ("H", "f", "lb", "ub", "c", "x", "A", "B", "Sigma", "alpha", "isotropic", "eigenvalues"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    c = paper_dual_qps(6, 20, seed=6)
    assert not np.array_equal(a.H, c.H)
    # problem i depends on (seed, i) only: a prefix of a larger set, the same draws at another horizon
    d = paper_dual_qps(6, 8, seed=5)
    np.testing.assert_array_equal(d.H, a.H[:8])
    e = paper_dual_qps(9, 20, seed=5)
    for name in ("x", "A", "B", "Sigma", "alpha"):
        np.testing.assert_array_equal(getattr(e, name), getattr(a, name), err_msg=name)
    assert e.k == 9 and e.cost.N == 9


def test_paper_dual_qps_mixes_curvatures():
    qps = paper_dual_qps(10, 300, seed=0)
    assert len(qps) == 300 and qps.H.shape == (300, 10, 10)
    shares = {c: float(np.mean(qps.curvature == c)) for c in ("convex", "indefinite", "concave")}
    assert all(s > 0.1 for s in shares.values()), shares
    neg = qps.negative_eigenvalues
    assert np.all(neg[qps.curvature == "convex"] == 0) and np.all(neg[qps.curvature == "concave"] == 10)
    ind = qps.curvature == "indefinite"
    tol = 1e-12 * np.max(np.abs(qps.eigenvalues[ind]), axis=-1)
    assert np.all(qps.eigenvalues[ind, 0] <= tol) and np.all(qps.eigenvalues[ind, -1] >= -tol)
    assert np.all(neg[ind] <= 9)
    assert 0.3 < np.mean(qps.isotropic) < 0.7
    # the paper's state every 10th problem, the rest in the state box
    np.testing.assert_array_equal(qps.x[::10], np.broadcast_to([0.4, 0.1], (30, 2)))
    assert np.all(np.abs(qps.x) <= 1.0)
    assert np.all(np.max(np.abs(np.linalg.eigvals(qps.A)), axis=-1) <= 1.2)
    assert np.all((qps.alpha >= 1e-4) & (qps.alpha <= 1.0))
    # the paper's cost with N = k
    np.testing.assert_array_equal(qps.cost.Q, np.diag([10.0, 1.0]))
    np.testing.assert_array_equal(qps.lb, -10.0)
    np.testing.assert_array_equal(qps.ub, 10.0)
    # indexing and iteration give (H, f, lb, ub)
    H, f, lb, ub = qps[3]
    for got, want in ((H, qps.H[3]), (f, qps.f[3]), (lb, qps.lb[3]), (ub, qps.ub[3])):
        np.testing.assert_array_equal(got, want)
    assert sum(1 for _ in qps) == 300
    # convexity as the box-QP solver decides it
    sol = solve_box_qp(*paper_dual_qps(6, 60, seed=1).arrays())
    np.testing.assert_array_equal(sol.convex, paper_dual_qps(6, 60, seed=1).curvature == "convex")


def test_paper_dual_qps_options():
    iso = paper_dual_qps(4, 10, seed=2, sigma="isotropic", x0_every=None)
    assert np.all(iso.isotropic)
    for S in iso.Sigma:
        np.testing.assert_array_equal(S, S[0, 0] * np.eye(6))
    rot = paper_dual_qps(4, 10, seed=2, sigma="rotated", sigma_range=(0.1, 0.2))
    assert not np.any(rot.isotropic)
    lam = np.linalg.eigvalsh(rot.Sigma)
    assert np.all(lam > 0.1 - 1e-12) and np.all(lam < 0.2 + 1e-12)
    other = paper_dual_qps(6, 5, seed=0, system="two_input")
    assert other.k == 6 and other.cost.N == 3 and other.system == "two_input"
    with pytest.raises(ShapeError):
        paper_dual_qps(5, 3, seed=0, system="two_input")
    with pytest.raises(OutOfRangeError):
        paper_dual_qps(4, 3, seed=0, sigma="diagonal")
    with pytest.raises(OutOfRangeError):
        paper_dual_qps(4, 3, seed=0, alpha_range=(0.0, 1.0))
    with pytest.raises(OutOfRangeError):
        paper_dual_qps(4, 3, seed=0, system="nope")


# ----------------------------------------------------------------------------------------------------------------------
# dual_qp against DualPolicy


def _paper_cost(N: int) -> dm.MPCCost:
    Q = np.diag([10.0, 1.0])
    return dm.MPCCost(Q=Q, R=np.eye(1), P=Q, N=N, u_min=-10.0, u_max=10.0)


@pytest.mark.parametrize("N", [3, 8, 12])
def test_dual_qp_is_the_policy_qp(N):
    sys = double_integrator()
    cost = _paper_cost(N)
    s2 = 5e-4
    rng = _rng(5, N)
    for alpha in (0.0, 1e-3, 1.0):
        x = rng.uniform(-1.0, 1.0, 2)
        A = sys.A + 0.05 * rng.standard_normal((2, 2))
        B = sys.B + 0.05 * rng.standard_normal((2, 1))
        M = rng.standard_normal((6, 6))
        Sigma = 0.01 * (M @ M.T) + 0.01 * np.eye(6)
        qp = dual_qp(cost, x, A, B, Sigma, alpha=alpha, sigma_w2=s2)
        H, f, lb, ub = qp
        assert qp.k == N and H.shape == (N, N)
        policy = dm.DualPolicy(cost, alpha=alpha, sigma_w2=s2)
        res = policy.solve_model(x, A, B, Sigma)
        sol = solve_box_qp(H, f, lb, ub)
        np.testing.assert_allclose(sol.u, res.U.reshape(-1), rtol=0, atol=1e-12)
        assert float(qp.lambda_min_L) == pytest.approx(float(res.lambda_min_L), abs=1e-12)
        # through the Policy call with a belief, too
        belief = dm.Belief(theta=vec(np.concatenate([A, B], axis=1)), Sigma=Sigma, n=2)
        np.testing.assert_allclose(policy(x, belief).U.reshape(-1), sol.u, rtol=0, atol=1e-12)
        # 1/2 U'HU + f'U + c is the MPC cost with the stage matrix L
        U = sol.u.reshape(N, 1)
        direct = mpc_cost(A, B, x, U, qp.L, cost.P)
        assert box_objective(H, f, sol.u) + float(qp.c) == pytest.approx(float(direct), rel=1e-10, abs=1e-10)


def test_dual_qp_batches_and_checks():
    sys = double_integrator()
    cost = _paper_cost(4)
    xs = np.array([[0.4, 0.1], [-0.3, 0.2]])
    qp = dual_qp(cost, xs, sys.A, sys.B, np.eye(6), alpha=1.0, sigma_w2=5e-4)
    assert qp.H.shape == (4, 4) and qp.f.shape == (2, 4) and qp.lb.shape == (2, 4)
    one = dual_qp(cost, xs[1], sys.A, sys.B, np.eye(6), alpha=1.0, sigma_w2=5e-4)
    np.testing.assert_array_equal(one.f, qp.f[1])
    assert float(one.lambda_min_L) == pytest.approx(1.0 - 4000.0)  # W = 4000 I_3 at Sigma = I_6
    with pytest.raises(NotPositiveDefiniteError):
        dual_qp(cost, xs[0], sys.A, sys.B, -np.eye(6), alpha=1.0, sigma_w2=5e-4)
    with pytest.raises(ShapeError):
        dual_qp(cost, xs[0], sys.A, sys.B, np.eye(5), alpha=1.0, sigma_w2=5e-4)
    with pytest.raises(OutOfRangeError):
        dual_qp(cost, xs[0], sys.A, sys.B, np.eye(6), alpha=-1.0, sigma_w2=5e-4)
