"""Dual MPC with the covariance propagated over the horizon (the paper's future work), solved by SQP.

The fixed-covariance dual MPC (eq. (22)) weighs every prediction step with the current
``Sigma_t``. Here the stage cost at prediction step ``k`` uses the covariance the filter would
have after the planned inputs:

    J(U) = sum_{k<N} z_k' (blkdiag(Q, R) - alpha W(Sigma_k)) z_k + x_N' P x_N,

    Sigma_0 = Sigma_t,  Sigma_{k+1} = Sigma_k - Sigma_k Phi_k' (sigma_w^2 I + Phi_k Sigma_k Phi_k')^{-1} Phi_k Sigma_k,

with ``x_{k+1} = A_hat x_k + B_hat u_k`` (the posterior mean model), ``z_k = [x_k; u_k]`` and
``Phi_k = z_k' kron I_n`` (eqs. (5)-(8); the covariance update does not depend on the
observation, so the prediction is exact given the plan). ``J`` is not quadratic in ``U``
(``D-BASELINES``: ``Sigma_t`` itself at ``k = 0``, no ``W`` in the terminal cost).

**Solver (sequential QP).** Starting from the fixed-covariance dual plan ``U^0`` (the global
minimiser of eq. (22)), iteration ``i`` builds a quadratic model of ``J`` at ``U^i`` from the
**exact** gradient ``g_i = grad J(U^i)`` (:func:`horizon_objective`: the adjoint of the
prediction and of the covariance recursion) and a Hessian ``H_i``: by default central
differences of the exact gradient (``hessian="exact"``, step ``1e-6`` times the box width;
the Hessian only sets the speed, the stopping test uses the exact gradient), or with
``hessian="frozen"`` the Hessian of the QP whose stage matrices
``L_k = blkdiag(Q, R) - alpha W(Sigma_k(U^i))`` freeze the predicted covariances
(:func:`~dualmpc.qp.condense.condense_stages`; cheaper per iteration, slower to converge). It solves

    min_d  g_i' d + 1/2 d' H_i d   over the box  lb <= U^i + d <= ub

exactly (globally where ``H_i`` is indefinite, :func:`~dualmpc.qp.box.solve_box_qp`). The step
is accepted by backtracking on the exact ``J`` (``s = 1, 1/2, ..., 2^-40``, sufficient decrease
relative to the quadratic model); when that fails, a projected-gradient arc
``P_box(U - s g)`` is searched with Armijo's rule (:meth:`HorizonDualPolicy._line_search`).
``J`` therefore never increases (beyond rounding, ``64 eps |J|`` per step), and the answer is
never worse in ``J`` than the fixed-covariance dual plan it starts from.

**Stopping rule.** Stop with status ``converged`` when the first-order residual
``r(U) = ||U - P_box(U - g)||_inf / max(1, ||g||_inf)`` is at most ``tol`` (default 1e-8;
``r = 0`` exactly at a KKT point of ``min J`` over the box); with ``stalled`` when neither step
decreases ``J``; with ``max_iter`` after ``max_iter`` iterations. The result carries the
iterations, the residual, the status and ``J`` at the start and the end (``D-HORIZON-SQP``).

Every function broadcasts over leading batch dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import OutOfRangeError
from dualmpc.model.belief import Belief, phi_times, sigma_phi_t
from dualmpc.model.information import info_weight_unchecked
from dualmpc.policies.base import MPCCost, PolicyResult, check_call
from dualmpc.policies.mpc import DualPolicy
from dualmpc.qp.box import solve_box_qp
from dualmpc.qp.condense import condense_stages, predict_states

__all__ = [
    "HORIZON_INFO",
    "SQP_CONVERGED",
    "SQP_MAX_ITER",
    "SQP_STALLED",
    "HorizonDualPolicy",
    "HorizonResult",
    "horizon_objective",
    "predict_covariances",
]

F64 = NDArray[np.float64]

SQP_CONVERGED = 0
"""Status: the first-order residual reached ``tol``."""
SQP_MAX_ITER = 1
"""Status: ``max_iter`` iterations without reaching ``tol``."""
SQP_STALLED = 2
"""Status: neither the QP step nor the projected-gradient step decreased ``J``."""

HORIZON_INFO = ("iterations", "status", "residual", "J", "J_start", "gradient_steps")
"""The fields of :class:`HorizonResult` that :meth:`HorizonDualPolicy.__call__` returns in ``PolicyResult.info``."""

_ARMIJO = 1e-4
_ROUNDING = 64 * float(np.finfo(np.float64).eps)
_BACKTRACKS = 40


def predict_covariances(Sigma: F64, Z: F64, sigma_w2: float, n: int) -> tuple[F64, F64]:
    """Covariances along a planned trajectory: ``Sigma_k`` for ``k = 0..N`` and ``Sigma_k Phi_k'``.

    Parameters
    ----------
    Sigma : ndarray, shape (..., p, p)
        ``Sigma_0`` (the current posterior covariance).
    Z : ndarray, shape (..., N, n + m)
        Planned ``z_k = [x_k; u_k]``.
    sigma_w2 : float
    n : int

    Returns
    -------
    Sig : ndarray, shape (..., N + 1, p, p)
        ``Sigma_k`` by the covariance-form update (eq. (8)) with regressors ``Phi_k``.
    SPt : ndarray, shape (..., N, p, n)
        ``Sigma_k Phi_k'`` (used by the gradient).
    """
    N = Z.shape[-2]
    p = Sigma.shape[-1]
    batch = np.broadcast_shapes(Sigma.shape[:-2], Z.shape[:-2])
    Sig = np.empty((*batch, N + 1, p, p))
    SPt = np.empty((*batch, N, p, n))
    Sig[..., 0, :, :] = Sigma
    eye = np.eye(n)
    for k in range(N):
        S = Sig[..., k, :, :]
        z = Z[..., k, :]
        sp = sigma_phi_t(S, z, n)
        innov = sigma_w2 * eye + phi_times(sp, z, n)
        gain = np.swapaxes(np.linalg.solve(innov, np.swapaxes(sp, -1, -2)), -1, -2)  # Sigma Phi' N^{-1}
        new = S - gain @ np.swapaxes(sp, -1, -2)
        Sig[..., k + 1, :, :] = 0.5 * (new + np.swapaxes(new, -1, -2))
        SPt[..., k, :, :] = sp
    return Sig, SPt


def horizon_objective(
    A: F64, B: F64, x0: F64, Sigma: F64, U: F64, cost: MPCCost, *, alpha: float, sigma_w2: float, grad: bool = True
) -> tuple[F64, F64 | None, F64]:
    """``J(U)`` of the covariance-propagated dual MPC, its exact gradient and the predicted covariances.

    Gradient (by the adjoint): with ``c_k = z_k' W(Sigma_k) z_k`` and
    ``Sigma_k = (Sigma_0^{-1} + sum_{j<k} z_j z_j' kron I / sigma_w^2)^{-1}``,
    ``d c_k / d z_j = -(2 / sigma_w^2) T(Sigma_k Phi_k' Phi_k Sigma_k / sigma_w^2) z_j`` for ``j < k``
    (``T`` the ``n x n``-block trace, as in eq. (18)) and ``2 W(Sigma_k) z_k`` for ``j = k``; the
    partials in ``z_j`` are then carried through ``x_{j+1} = A x_j + B u_j`` backwards.

    Parameters
    ----------
    A, B : ndarray, shapes (..., n, n), (..., n, m)
        The planning model (posterior mean).
    x0 : ndarray, shape (..., n)
    Sigma : ndarray, shape (..., p, p)
    U : ndarray, shape (..., N, m)
    cost : MPCCost
    alpha, sigma_w2 : float
    grad : bool
        Also return the gradient.

    Returns
    -------
    J : ndarray, shape (...)
    g : ndarray, shape (..., N, m) or None
    Sig : ndarray, shape (..., N + 1, p, p)
        The predicted covariances along ``U``.
    """
    n, N = cost.n, U.shape[-2]
    X = predict_states(A, B, x0, U)
    Ub = np.broadcast_to(U, (*X.shape[:-2], N, U.shape[-1]))
    Z = np.concatenate([X[..., :N, :], Ub], axis=-1)
    Sig, SPt = predict_covariances(Sigma, Z, sigma_w2, n)
    W = info_weight_unchecked(Sig[..., :N, :, :], sigma_w2, n)  # (..., N, d, d)
    Lk = cost.stage - alpha * W
    xN = X[..., N, :]
    J = np.einsum("...ki,...kij,...kj->...", Z, Lk, Z) + np.einsum("...i,ij,...j->...", xN, cost.P, xN)
    if not grad:
        return J, None, Sig
    # T(Sigma_k Phi_k' Phi_k Sigma_k) / sigma_w^4, summed over k > j: the covariance's share of the gradient
    Tk = info_weight_unchecked(SPt @ np.swapaxes(SPt, -1, -2), sigma_w2 * sigma_w2, n)  # (..., N, d, d)
    later = np.zeros_like(Tk)
    if N > 1:
        later[..., :-1, :, :] = np.flip(np.cumsum(np.flip(Tk[..., 1:, :, :], axis=-3), axis=-3), axis=-3)
    gz = 2.0 * np.einsum("...kij,...kj->...ki", Lk + alpha * later, Z)  # partials in z_k, (..., N, d)
    lam = 2.0 * np.einsum("ij,...j->...i", cost.P, xN)
    g = np.empty_like(Ub)
    AT, BT = np.swapaxes(A, -1, -2), np.swapaxes(B, -1, -2)
    for k in range(N - 1, -1, -1):
        g[..., k, :] = gz[..., k, n:] + np.einsum("...ij,...j->...i", BT, lam)
        lam = gz[..., k, :n] + np.einsum("...ij,...j->...i", AT, lam)
    return J, g, Sig


@dataclass(frozen=True, eq=False)
class HorizonResult:
    """The covariance-propagated dual MPC's answer for a batch, with the SQP diagnostics.

    Attributes
    ----------
    u : ndarray, shape (..., m)
        First planned input.
    U : ndarray, shape (..., N, m)
        The plan.
    J : ndarray, shape (...)
        ``J(U)`` at the answer.
    J_start : ndarray, shape (...)
        ``J`` at the starting plan (the fixed-covariance dual plan unless one was given).
    residual : ndarray, shape (...)
        First-order residual ``r(U)`` (module docstring).
    iterations : ndarray of int, shape (...)
        SQP iterations taken.
    status : ndarray of int8, shape (...)
        :data:`SQP_CONVERGED`, :data:`SQP_MAX_ITER` or :data:`SQP_STALLED`.
    gradient_steps : ndarray of int, shape (...)
        Iterations that fell back to a projected-gradient step.
    """

    u: F64
    U: F64
    J: F64
    J_start: F64
    residual: F64
    iterations: NDArray[np.int32]
    status: NDArray[np.int8]
    gradient_steps: NDArray[np.int32]

    @property
    def converged(self) -> NDArray[np.bool_]:
        """Per problem: whether the residual reached ``tol``."""
        return self.status == SQP_CONVERGED


def _residual(U: F64, g: F64, lb: F64, ub: F64) -> F64:
    proj = np.clip(U - g, lb, ub)
    scale = np.maximum(1.0, np.max(np.abs(g), axis=(-2, -1)))
    out: F64 = np.max(np.abs(U - proj), axis=(-2, -1)) / scale
    return out


@dataclass(frozen=True, eq=False)
class HorizonDualPolicy:
    """Dual MPC with the covariance propagated over the horizon, solved by SQP (module docstring).

    Parameters
    ----------
    cost : MPCCost
    alpha : float
        Exploration weight (``>= 0``).
    sigma_w2 : float
        Noise variance in ``W`` and in the covariance prediction (``> 0``).
    max_iter : int
        Largest number of SQP iterations (``>= 1``).
    tol : float
        Stopping threshold on the first-order residual (``> 0``).
    nonconvex : {"global", "raise"}
        Indefinite QP subproblems (and the starting fixed-covariance dual QP): solved exactly by
        face enumeration (``D-NONCONVEX``), or :class:`~dualmpc.exceptions.NonConvexError`.
    hessian : {"exact", "frozen"}
        The SQP's Hessian: central differences of the exact gradient, or the Hessian with the
        predicted covariances frozen along the current plan (module docstring).

    Raises
    ------
    InvalidTypeError, OutOfRangeError, NonFiniteError
        As :class:`~dualmpc.policies.mpc.DualPolicy` for ``cost``, ``alpha`` and ``sigma_w2``;
        ``max_iter < 1``, ``tol <= 0``, ``nonconvex="clip"`` or an unknown ``hessian``.
    """

    cost: MPCCost
    alpha: float
    sigma_w2: float
    max_iter: int = 50
    tol: float = 1e-8
    nonconvex: Literal["global", "raise"] = "global"
    hessian: Literal["exact", "frozen"] = "exact"
    randomized: ClassVar[bool] = False

    def __post_init__(self) -> None:
        if self.nonconvex not in ("global", "raise"):
            raise OutOfRangeError(f"nonconvex: expected 'global' or 'raise', found {self.nonconvex!r}")
        start = self._start()  # checks cost, alpha and sigma_w2 as the fixed-covariance dual does
        object.__setattr__(self, "alpha", start.alpha)
        object.__setattr__(self, "sigma_w2", start.sigma_w2)
        object.__setattr__(self, "max_iter", v.integer("max_iter", self.max_iter, low=1))
        object.__setattr__(self, "tol", v.scalar("tol", self.tol, low=0.0, low_open=True))
        if self.hessian not in ("exact", "frozen"):
            raise OutOfRangeError(f"hessian: expected 'exact' or 'frozen', found {self.hessian!r}")

    def __call__(
        self, x: ArrayLike, belief: Belief, *, t: int = 0, rng: np.random.Generator | None = None
    ) -> PolicyResult:
        """First input for each state and belief of the batch: the :class:`~dualmpc.policies.base.Policy` call.

        The belief's mean is the planning model, its covariance ``Sigma_0``; ``t`` and ``rng`` are
        ignored. The result holds ``u``, the plan ``U`` and, in ``info``, the SQP diagnostics of
        :class:`HorizonResult` named in :data:`HORIZON_INFO` (arrays of the batch shape). Bad
        arguments raise as in :func:`~dualmpc.policies.base.check_call`; with ``nonconvex="raise"``
        a non-convex QP raises :class:`~dualmpc.exceptions.NonConvexError`.
        """
        xa, b, _ = check_call(self.cost, x, belief, t, rng)
        res = self.solve_model(xa, b.A, b.B, b.Sigma)
        info = {name: getattr(res, name) for name in HORIZON_INFO}
        return PolicyResult(u=res.u, U=res.U, info=info)

    def solve_model(
        self, x: F64, A: F64, B: F64, Sigma: F64, *, U0: F64 | None = None, warm_start: ArrayLike | None = None
    ) -> HorizonResult:
        """Solve for model matrices ``A`` (..., n, n), ``B`` (..., n, m) and covariance ``Sigma`` (..., p, p).

        ``U0`` (..., N, m) is the starting plan (default: the fixed-covariance dual plan, solved
        here); ``warm_start`` is an active set for the QP subproblems (shape (..., N m)).
        """
        cost = self.cost
        N, m = cost.N, cost.m
        if U0 is None:
            r0 = self._start().solve_model(x, A, B, Sigma, warm_start=warm_start)
            assert r0.U is not None
            U0 = r0.U
        batch = np.broadcast_shapes(x.shape[:-1], A.shape[:-2], B.shape[:-2], Sigma.shape[:-2], U0.shape[:-2])
        U = np.broadcast_to(U0, (*batch, N, m)).copy()
        A_b = np.broadcast_to(A, (*batch, *A.shape[-2:]))
        B_b = np.broadcast_to(B, (*batch, *B.shape[-2:]))
        x_b = np.broadcast_to(x, (*batch, x.shape[-1]))
        S_b = np.broadcast_to(Sigma, (*batch, *Sigma.shape[-2:]))
        lb = np.broadcast_to(cost.u_min, (N, m))
        ub = np.broadcast_to(cost.u_max, (N, m))
        ws = None if warm_start is None else np.broadcast_to(np.asarray(warm_start, dtype=np.int8), (*batch, N * m))

        def objective(idx: NDArray[np.intp], Uc: F64, grad: bool) -> tuple[F64, F64 | None, F64]:
            return horizon_objective(
                A_b[idx], B_b[idx], x_b[idx], S_b[idx], Uc, cost, alpha=self.alpha, sigma_w2=self.sigma_w2, grad=grad
            )

        flat = int(np.prod(batch)) if batch else 1
        A_b, B_b, x_b, S_b = (a.reshape(flat, *a.shape[len(batch) :]) for a in (A_b, B_b, x_b, S_b))
        U = U.reshape(flat, N, m)
        if ws is not None:
            ws = ws.reshape(flat, N * m).copy()
        all_idx = np.arange(flat)
        J, g, Sig = objective(all_idx, U, True)
        assert g is not None
        J_start = J.copy()
        res = _residual(U, g, lb, ub)
        iters = np.zeros(flat, dtype=np.int32)
        gsteps = np.zeros(flat, dtype=np.int32)
        status = np.full(flat, SQP_MAX_ITER, dtype=np.int8)
        status[res <= self.tol] = SQP_CONVERGED
        active = status != SQP_CONVERGED
        for _ in range(self.max_iter):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            Uc, gc, Jc = U[idx], g[idx], J[idx]
            Hc = self._hessian(objective, (A_b, B_b, x_b), idx, Uc, Sig[idx])
            ucf = Uc.reshape(idx.size, N * m)
            sol = solve_box_qp(
                Hc,
                gc.reshape(idx.size, N * m) - np.einsum("bij,bj->bi", Hc, ucf),
                np.broadcast_to(cost.lb, ucf.shape),
                np.broadcast_to(cost.ub, ucf.shape),
                nonconvex=self.nonconvex,
                warm_start=None if ws is None else ws[idx],
                validate=False,
                compute_lambda_min=False,
            )
            if ws is not None:
                ws[idx] = sol.active
            d_qp = sol.u.reshape(idx.size, N, m) - Uc
            U_new, took = self._line_search(objective, idx, Uc, Jc, gc, Hc, d_qp)
            iters[idx] += 1
            gsteps[idx] += (took == 2).astype(np.int32)
            moved = took > 0
            stalled = idx[~moved]
            status[stalled] = SQP_STALLED
            active[stalled] = False
            upd = idx[moved]
            if upd.size:
                U[upd] = U_new[moved]
                Jn, gn, Sn = objective(upd, U[upd], True)
                assert gn is not None
                J[upd], g[upd], Sig[upd] = Jn, gn, Sn
                res[upd] = _residual(U[upd], gn, lb, ub)
                done = upd[res[upd] <= self.tol]
                status[done] = SQP_CONVERGED
                active[done] = False
        res = _residual(U, g, lb, ub)
        U_out = U.reshape(*batch, N, m)
        return HorizonResult(
            u=U_out[..., 0, :],
            U=U_out,
            J=J.reshape(batch),
            J_start=J_start.reshape(batch),
            residual=res.reshape(batch),
            iterations=iters.reshape(batch),
            status=status.reshape(batch),
            gradient_steps=gsteps.reshape(batch),
        )

    def _start(self) -> DualPolicy:
        """The fixed-covariance dual MPC whose plan the SQP starts from."""
        return DualPolicy(self.cost, alpha=self.alpha, sigma_w2=self.sigma_w2, nonconvex=self.nonconvex)

    def _hessian(self, objective: object, model: tuple[F64, F64, F64], idx: NDArray[np.intp], Uc: F64, Sig: F64) -> F64:
        """Hessian of ``J`` at ``Uc``: central differences of the exact gradient (step 1e-6 x box width).

        With ``hessian="frozen"`` the Hessian of the QP with the covariances frozen along ``Uc``.
        """
        cost, N, m = self.cost, self.cost.N, self.cost.m
        if self.hessian == "frozen":
            W = info_weight_unchecked(Sig[:, :N], self.sigma_w2, cost.n)
            A_b, B_b, x_b = model
            return condense_stages(A_b[idx], B_b[idx], x_b[idx], cost.stage - self.alpha * W, cost.P, N).H
        k = N * m
        width = np.maximum(1.0, np.tile(cost.u_max - cost.u_min, N))
        h = 1e-6 * width
        nb = idx.size
        steps = np.zeros((2 * k, N * m))
        for i in range(k):
            steps[2 * i, i] = h[i]
            steps[2 * i + 1, i] = -h[i]
        trial = (Uc.reshape(nb, 1, k) + steps[None]).reshape(nb * 2 * k, N, m)
        _, g, _ = objective(np.repeat(idx, 2 * k), trial, True)  # type: ignore[operator]
        g = g.reshape(nb, k, 2, k)
        Hc = (g[:, :, 0, :] - g[:, :, 1, :]) / (2.0 * h[None, :, None])  # row i: d g / d U_i
        return 0.5 * (Hc + np.swapaxes(Hc, -1, -2))

    def _line_search(
        self,
        objective: object,
        idx: NDArray[np.intp],
        Uc: F64,
        Jc: F64,
        gc: F64,
        Hc: F64,
        d_qp: F64,
    ) -> tuple[F64, NDArray[np.int8]]:
        """Backtracking along the QP step, then along the projected-gradient arc.

        QP step: ``s d`` is accepted when its predicted decrease ``pred(s) = -(s g'd + s^2 d'Hd / 2)``
        is positive and ``J(U + s d) <= J(U) - 1e-4 pred(s)`` (``s = 1, 1/2, ...``), a sufficient
        decrease relative to the quadratic model that also admits steps along negative curvature
        which are not descent directions at ``s -> 0`` (the global minimiser of an indefinite
        model). Gradient arc: ``U(s) = P_box(U - s g)`` with Armijo's rule
        ``J(U(s)) <= J(U) + 1e-4 g'(U(s) - U)``. Where the predicted decrease is below the
        rounding level of ``J`` (``64 eps max(1, |J|)``), a step that does not increase ``J`` by
        more than that level is accepted. The gradient arc starts from ``s_0 = 2 max(u_max - u_min) / min |g_i|``
        (over the components free to move), so that one step can carry a coordinate across the
        whole box, halving down to ``2^-60 s_0``. Returns the new plans and, per
        problem, 1 (QP step taken), 2 (gradient step) or 0 (neither decreased ``J``).
        """
        fun = objective  # (idx, U, grad) -> (J, g, Sig)
        cost, nb = self.cost, idx.size
        lb = np.broadcast_to(cost.u_min, Uc.shape[-2:])
        ub = np.broadcast_to(cost.u_max, Uc.shape[-2:])
        U_new = Uc.copy()
        took = np.zeros(nb, dtype=np.int8)

        def search(code: int, trial_of: object, pred_of: object, halvings: int, s: F64) -> None:
            pending = took == 0
            for _ in range(halvings + 1):
                sel = np.flatnonzero(pending)
                if sel.size == 0:
                    return
                trial = trial_of(sel, s[sel])  # type: ignore[operator]
                pred = pred_of(sel, s[sel], trial)  # type: ignore[operator]
                good = pred > 0.0
                pending[sel[~good]] = False  # no predicted decrease left along this path
                sel, trial, pred = sel[good], trial[good], pred[good]
                if sel.size == 0:
                    return
                Jt, _, _ = fun(idx[sel], trial, False)  # type: ignore[operator]
                # below the rounding level of J a decrease cannot be seen: there, not increasing J
                # beyond rounding suffices (otherwise the last Newton steps would all be refused)
                floor = _ROUNDING * np.maximum(1.0, np.abs(Jc[sel]))
                ok = (Jt <= Jc[sel] - _ARMIJO * pred) | ((pred <= floor) & (Jt <= Jc[sel] + floor))
                acc = sel[ok]
                U_new[acc], took[acc] = trial[ok], code
                pending[acc] = False
                s[sel[~ok]] *= 0.5

        slope = np.einsum("bkm,bkm->b", gc, d_qp)
        df = d_qp.reshape(nb, -1)
        curv = np.einsum("bi,bij,bj->b", df, Hc, df)
        search(
            1,
            lambda sel, s: Uc[sel] + s[:, None, None] * d_qp[sel],
            lambda sel, s, trial: -(s * slope[sel] + 0.5 * s * s * curv[sel]),
            _BACKTRACKS,
            np.ones(nb),
        )
        movable = ((gc < 0.0) & (Uc < ub)) | ((gc > 0.0) & (Uc > lb))
        gmin = np.min(np.where(movable, np.abs(gc), np.inf), axis=(-2, -1))
        width = float(np.max(cost.u_max - cost.u_min))
        s0 = np.where(np.isfinite(gmin), 2.0 * max(width, 1.0) / np.where(np.isfinite(gmin), gmin, 1.0), 0.0)
        search(
            2,
            lambda sel, s: np.clip(Uc[sel] - s[:, None, None] * gc[sel], lb, ub),
            lambda sel, s, trial: -np.einsum("bkm,bkm->b", gc[sel], trial - Uc[sel]),
            60,
            s0,
        )
        return U_new, took
