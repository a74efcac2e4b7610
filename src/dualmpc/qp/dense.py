"""Batched dense convex QP solver with general linear inequalities and certificates.

Solves, for a batch of problems at once,

    minimise 1/2 U' H U + f' U   subject to   lb <= U <= ub,   G U <= h,

with ``H`` positive definite (strictly convex), bounds that may be infinite and ``m >= 0`` general rows.

Algorithm: the dual active-set method of Goldfarb and Idnani (1983). Every bound and every row of ``G`` is an
inequality ``n_i' U >= b_i`` (``n = e_j, b = lb_j`` for a lower bound, ``n = -e_j, b = -ub_j`` for an upper bound,
``n = -g_i, b = -h_i`` for a row; infinite right-hand sides are left out). Starting from the unconstrained
minimiser ``-H^{-1} f`` (or from a warm-start working set), each iteration adds the most violated constraint
(violation relative to ``1 + |b_i| + max|n_i| max|U|``), moving along the primal direction ``z = J_2 J_2' n_p`` and
the dual direction ``r = R^{-1} J_1' n_p`` while keeping the multipliers non-negative (partial steps drop a
constraint), where ``J = L^{-T} Q`` and ``R`` come from the QR factorisation ``L^{-1} N_A = Q [R; 0]`` of the active
constraints in the metric of ``H = L L'``. Linearly dependent constraints (``|J_2' n_p| <= QP_DEP_TOL |J' n_p|``)
are never added: a violated one either frees its place by dropping a constraint whose multiplier reaches zero, or
proves infeasibility (no multiplier can decrease), with the Farkas certificate ``lambda_p = 1, lambda_A = -r``.
The method is finite in exact arithmetic (the dual objective increases strictly at each full step); an iteration
cap guards against rounding. When no constraint is violated the working set is polished: ``U`` and the
multipliers are recomputed from the factorisation as the solution of the equality-constrained QP on the working
set, with one step of iterative refinement; constraints whose recomputed multipliers are negative (rounding noise
on a nearly dependent working set, where clipping them would spoil stationarity) are dropped and the polish
repeated, and the search for violated constraints resumes from the polished point (at most three polishes). A warm
start is polished the same way before the first iteration.

Two implementations of the same decisions: the numpy reference (:func:`solve_qp` with ``backend="numpy"``, one
problem at a time, the QR recomputed by LAPACK at every change of the working set) and the compiled kernel
(:mod:`dualmpc._numba.dense`, Givens updates of the factorisation, threads over the batch). They agree to rounding.

Every solution is certified: an optimal one by its relative KKT residual (:func:`qp_kkt_residual` ``<= tol``), an
infeasible one by a checked Farkas certificate (:func:`farkas_residual`). Anything else is ``failed`` and, by
default, raises :class:`UncertifiedSolutionError`.

:class:`QPWorkspace` solves one problem per call with the compiled kernel and preallocated scratch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _codes as C
from dualmpc import _validate as v
from dualmpc._codes import (
    QP_DEP_TOL,
    QP_FARKAS_GAP_TOL,
    QP_PATH_DUAL,
    QP_PATH_NAMES,
    QP_VIOL_TOL,
    STATUS_FAILED,
    STATUS_INFEASIBLE,
    STATUS_NAMES,
    STATUS_OPTIMAL,
)
from dualmpc.exceptions import (
    InvalidTypeError,
    NonConvexError,
    OutOfRangeError,
    ShapeError,
    UncertifiedSolutionError,
)

__all__ = [
    "STATUS_INFEASIBLE",
    "STATUS_OPTIMAL",
    "QP_PATH_NAMES",
    "STATUS_NAMES",
    "STATUS_FAILED",
    "QPSolution",
    "QPWorkspace",
    "farkas_residual",
    "qp_kkt_residual",
    "solve_qp",
]

F64 = NDArray[np.float64]

_MAX_POLISH = 3
"""At most this many polishes of the working set (each may drop constraints and let others be added)."""
_STEP_TOL = 1e-12
"""A dual-direction entry ``r_j`` counts as positive when ``r_j > _STEP_TOL * max(1, max|r|)``."""


@dataclass(frozen=True, eq=False)
class QPSolution:
    """Solutions of a batch of QPs with general inequalities, and their certificates.

    Attributes
    ----------
    u : ndarray, shape (..., k)
        Minimisers (NaN when infeasible, and when a problem stopped at the iteration cap).
    objective : ndarray, shape (...)
        ``1/2 u' H u + f' u`` at ``u`` (NaN when infeasible).
    status : ndarray of int8, shape (...)
        :data:`STATUS_OPTIMAL`, :data:`STATUS_INFEASIBLE` or :data:`STATUS_FAILED` (:data:`STATUS_NAMES`).
    path : ndarray of int8, shape (...)
        Which algorithm produced the answer (:data:`QP_PATH_NAMES`).
    z_lb, z_ub : ndarray, shape (..., k)
        Multipliers (>= 0) of ``lb <= u`` and ``u <= ub`` (NaN when infeasible).
    y : ndarray, shape (..., m)
        Multipliers (>= 0) of ``G u <= h`` (NaN when infeasible).
    kkt : ndarray, shape (...)
        Relative KKT residual (:func:`qp_kkt_residual`); NaN when infeasible.
    iterations : ndarray of int32, shape (...)
        Dual active-set iterations (each addition or drop of a constraint counts one).
    active : ndarray of int8, shape (..., k + m)
        The final working set, a warm start for the next solve: entry ``i < k`` is -1 when the lower bound of
        ``u_i`` is in it, +1 for the upper bound, 0 for neither; entry ``k + j`` is 1 when row ``j`` of ``G``
        is in it, else 0.
    farkas_y : ndarray, shape (..., m)
        Infeasible problems: the certificate's multipliers (>= 0) of ``G u <= h``; 0 otherwise.
    farkas_zl, farkas_zu : ndarray, shape (..., k)
        Infeasible problems: the certificate's multipliers (>= 0) of the lower and upper bounds; 0 otherwise.
    farkas_res, farkas_gap : ndarray, shape (...)
        Infeasible problems: the certificate's relative residual and value (:func:`farkas_residual`); NaN otherwise.
    lower_bound : ndarray, shape (...)
        A proved lower bound on the minimum: ``objective`` for a convex problem, the branch and bound's bound for
        a non-convex one (``nonconvex="global"``; path ``bnb``); NaN when infeasible or failed.
    nodes : ndarray of int64, shape (...)
        Branch-and-bound nodes (0 for convex problems).
    """

    u: F64
    objective: F64
    status: NDArray[np.int8]
    path: NDArray[np.int8]
    z_lb: F64
    z_ub: F64
    y: F64
    kkt: F64
    iterations: NDArray[np.int32]
    active: NDArray[np.int8]
    farkas_y: F64
    farkas_zl: F64
    farkas_zu: F64
    farkas_res: F64
    farkas_gap: F64
    lower_bound: F64
    nodes: NDArray[np.int64]

    @property
    def gap(self) -> F64:
        """Relative gap ``(objective - lower_bound) / max(1, |objective|)`` (0 for convex problems)."""
        return np.asarray((self.objective - self.lower_bound) / np.maximum(1.0, np.abs(self.objective)))

    @property
    def certified(self) -> bool:
        """True when every problem of the batch is certified: optimal (KKT) or infeasible (checked Farkas)."""
        return bool(np.all(self.status != STATUS_FAILED))

    @property
    def optimal(self) -> NDArray[np.bool_]:
        """Per problem: whether a certified minimiser was found."""
        return self.status == STATUS_OPTIMAL

    @property
    def infeasible(self) -> NDArray[np.bool_]:
        """Per problem: whether infeasibility was certified."""
        return self.status == STATUS_INFEASIBLE


# ----------------------------------------------------------------------------------------------------------------------
# certificates


def _row_terms(lb: F64, ub: F64, G: F64, h: F64, u: F64) -> tuple[F64, F64]:
    """Slacks ``c - a'u`` and scales ``1 + |c| + max|a| max|u|`` of every constraint (lower bounds, upper, rows).

    Shapes (..., 2k + m); rows with an infinite right-hand side have slack +inf and scale +inf.
    """
    umax = np.max(np.abs(u), axis=-1, initial=0.0)[..., None]
    gmax = np.max(np.abs(G), axis=-1, initial=0.0)
    Gu = np.einsum("...ij,...j->...i", G, u)
    slack = np.concatenate([u - lb, ub - u, h - Gu], axis=-1)
    c = np.concatenate([np.broadcast_to(-lb, u.shape), np.broadcast_to(ub, u.shape), np.broadcast_to(h, Gu.shape)], -1)
    amax = np.concatenate([np.ones_like(u), np.ones_like(u), np.broadcast_to(gmax, Gu.shape)], axis=-1)
    with np.errstate(invalid="ignore"):
        scale = 1.0 + np.abs(c) + amax * umax
    return slack, scale


def qp_kkt_residual(H: F64, f: F64, lb: F64, ub: F64, G: F64, h: F64, u: F64, z_lb: F64, z_ub: F64, y: F64) -> F64:
    """Relative KKT residual of ``(u, z_lb, z_ub, y)`` for the QP of :func:`solve_qp`, shape (...).

    Every constraint is written ``a_i' u <= c_i`` (``a = -e_j, c = -lb_j``; ``a = e_j, c = ub_j``; ``a = g_i,
    c = h_i``) with multiplier ``lambda_i`` (``z_lb``, ``z_ub``, ``y``), slack ``s_i = c_i - a_i' u`` and row
    scale ``rho_i = 1 + |c_i| + max_j |a_ij| max_j |u_j|``. With the dual scale
    ``sigma = 1 + max|f| + max|H u| + max|G' y| + max|z_lb| + max|z_ub|`` the residual is the largest of

    * stationarity ``max|H u + f - z_lb + z_ub + G' y| / sigma``;
    * dual feasibility ``max(-lambda_i, 0) / sigma``;
    * primal feasibility ``max(-s_i, 0) / rho_i``;
    * complementarity ``min(|lambda_i| / sigma, |s_i| / rho_i)``.

    Constraints with an infinite ``c_i`` contribute only ``|lambda_i| / sigma`` (their multiplier must vanish).
    For a convex problem a residual of 0 certifies the global minimiser. NaN anywhere gives NaN.
    """
    Hu = np.einsum("...ij,...j->...i", H, u)
    Gy = np.einsum("...ji,...j->...i", G, y)
    stat = Hu + f - z_lb + z_ub + Gy
    am = lambda a: np.max(np.abs(a), axis=-1, initial=0.0)  # noqa: E731
    sigma = 1.0 + am(f) + am(Hu) + am(Gy) + am(z_lb) + am(z_ub)
    lam = np.concatenate([np.broadcast_to(z_lb, u.shape), np.broadcast_to(z_ub, u.shape), y], axis=-1)
    slack, scale = _row_terms(lb, ub, G, h, u)
    finite = np.isfinite(scale) | np.isnan(slack)  # NaN slacks stay NaN
    with np.errstate(invalid="ignore"):
        rel = np.where(finite, np.abs(slack) / np.where(finite, scale, 1.0), np.inf)
        viol = np.where(finite, np.maximum(-slack, 0.0) / np.where(finite, scale, 1.0), 0.0)
        lam_rel = np.abs(lam) / sigma[..., None]
        comp = np.minimum(lam_rel, rel)
        comp = np.where(np.isnan(lam_rel) | np.isnan(rel), np.nan, comp)
        dual = np.maximum(-lam, 0.0) / sigma[..., None]
        terms = np.concatenate([(am(stat) / sigma)[..., None], dual, viol, comp], axis=-1)
    return np.max(terms, axis=-1)


def farkas_residual(lb: F64, ub: F64, G: F64, h: F64, yG: F64, zl: F64, zu: F64) -> tuple[F64, F64]:
    """Relative residual and value of an infeasibility certificate, each of shape (...).

    Writing every constraint as ``a_i' u <= c_i`` (see :func:`qp_kkt_residual`), a certificate ``lambda >= 0``
    (``zl``, ``zu``, ``yG``) proves that no ``u`` is feasible when ``sum_i lambda_i a_i = G' yG - zl + zu = 0``
    and ``sum_i lambda_i c_i = h' yG - lb' zl + ub' zu < 0``. With ``D = sum_i lambda_i max(1, max_j |a_ij|)`` and
    ``E = sum_i lambda_i (1 + |c_i|)`` (multipliers that are 0 contribute nothing, also with an infinite
    ``c_i``; a positive multiplier on an infinite ``c_i`` makes the value +inf):

    * ``res = max(|G' yG - zl + zu|_inf, max(-lambda_i, 0) max(1, max_j|a_ij|)) / D`` (+inf when ``D = 0``);
    * ``gap = sum_i lambda_i c_i / E``.

    :func:`solve_qp` reports a problem infeasible only when ``res <= tol`` and ``gap < -QP_FARKAS_GAP_TOL``.
    """
    gmax = np.max(np.abs(G), axis=-1, initial=0.0)
    r = np.einsum("...ji,...j->...i", G, yG) - zl + zu
    lam = np.concatenate([np.broadcast_to(zl, r.shape), np.broadcast_to(zu, r.shape), yG], axis=-1)
    amax = np.concatenate([np.ones_like(r), np.ones_like(r), np.broadcast_to(np.maximum(gmax, 1.0), yG.shape)], -1)
    c = np.concatenate([np.broadcast_to(-lb, r.shape), np.broadcast_to(ub, r.shape), np.broadcast_to(h, yG.shape)], -1)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        D = np.sum(np.abs(lam) * amax, axis=-1)
        neg = np.max(np.maximum(-lam, 0.0) * amax, axis=-1, initial=0.0)
        num = np.maximum(np.max(np.abs(r), axis=-1, initial=0.0), neg)
        res = np.where(D > 0, num / np.where(D > 0, D, 1.0), np.inf)
        res = np.where(np.isnan(num), np.nan, res)
        used = lam != 0
        lc = np.where(used, lam * c, 0.0)
        E = np.sum(np.where(used, np.abs(lam) * (1.0 + np.abs(c)), 0.0), axis=-1)
        val = np.sum(lc, axis=-1)
        gap = np.where(np.isfinite(E) & (E > 0), val / np.where(E > 0, E, 1.0), np.where(val > 0, np.inf, np.nan))
        gap = np.where(np.isnan(val), np.nan, gap)
    return res, gap


# ----------------------------------------------------------------------------------------------------------------------
# validation and batching


def _batch_shape(shapes: dict[str, tuple[int, ...]]) -> tuple[int, ...]:
    """The broadcast batch shape of the arguments' leading dims, or a ShapeError naming every argument."""
    try:
        return np.broadcast_shapes(*shapes.values())
    except ValueError:
        found = ", ".join(f"{name} {shape}" for name, shape in shapes.items())
        raise ShapeError(
            f"{', '.join(shapes)}: expected batch shapes (the dims before the last) that broadcast together, "
            f"found {found}"
        ) from None


def _flat(a: F64, shape: tuple[int, ...], ntail: int) -> F64:
    full = a if a.shape == shape else np.broadcast_to(a, shape)
    nb = int(np.prod(shape[: len(shape) - ntail], dtype=np.int64))
    return full.reshape(nb, *shape[len(shape) - ntail :])


def _validated(
    H: ArrayLike, f: ArrayLike, lb: ArrayLike, ub: ArrayLike, G: ArrayLike | None, h: ArrayLike | None, check: bool
) -> tuple[F64, F64, F64, F64, F64, F64]:
    """Arrays of the arguments, checked when ``check`` (names, expectations and findings in the messages)."""
    if not check:
        Ha = np.asarray(H, dtype=float)
        k = Ha.shape[-1]
        Ga = np.zeros((0, k)) if G is None else np.asarray(G, dtype=float)
        ha = np.zeros(Ga.shape[-2:-1]) if h is None else np.asarray(h, dtype=float)
        return Ha, np.asarray(f, dtype=float), np.asarray(lb, dtype=float), np.asarray(ub, dtype=float), Ga, ha
    Ha = v.array("H", H, (None, None))
    k = Ha.shape[-1]
    if Ha.shape[-2] != k:
        raise ShapeError(f"H: expected square matrices (..., k, k), found shape {Ha.shape}")
    if k == 0:
        raise ShapeError(f"H: expected at least one decision variable (k >= 1), found shape {Ha.shape}")
    Ha = v.symmetric("H", Ha)
    fa = v.array("f", f, (k,))
    lba = v.array("lb", lb, (k,), finite=False)
    uba = v.array("ub", ub, (k,), finite=False)
    if (G is None) != (h is None):
        missing, given = ("h", "G") if h is None else ("G", "h")
        raise ShapeError(f"{missing}: expected an array when {given} is given, found None")
    if G is None:
        Ga = np.zeros((0, k))
        ha = np.zeros(0)
    else:
        Ga = v.as_float_array("G", G)
        if Ga.ndim < 2 or Ga.shape[-1] != k:
            raise ShapeError(f"G: expected shape (..., m, k) with k = {k}, found {Ga.shape}")
        v.check_finite("G", Ga)
        m = Ga.shape[-2]
        ha = v.as_float_array("h", h)  # type: ignore[arg-type]
        if ha.ndim < 1 or ha.shape[-1] != m:
            raise ShapeError(f"h: expected shape (..., m) with m = {m} (the rows of G), found {ha.shape}")
        if np.any(np.isnan(ha)):
            i = tuple(int(j) for j in np.argwhere(np.isnan(ha))[0])
            raise OutOfRangeError(f"h: expected numbers or +inf, found NaN at index {i}")
        if np.any(ha == -np.inf):
            i = tuple(int(j) for j in np.argwhere(ha == -np.inf)[0])
            raise OutOfRangeError(f"h: expected numbers or +inf (a row that no u satisfies), found -inf at index {i}")
    for name, arr in (("lb", lba), ("ub", uba)):
        if np.any(np.isnan(arr)):
            i = tuple(int(j) for j in np.argwhere(np.isnan(arr))[0])
            raise OutOfRangeError(f"{name}: expected numbers or +-inf, found NaN at index {i}")
    if np.any(lba == np.inf) or np.any(uba == -np.inf):
        raise OutOfRangeError("lb, ub: expected lb < +inf and ub > -inf, found an empty box")
    return Ha, fa, lba, uba, Ga, ha


def _check_box(lba: F64, uba: F64) -> None:
    """Refuse ``lb > ub`` (the batch shapes broadcast: checked before)."""
    lbb, ubb = np.broadcast_arrays(lba, uba)
    if np.any(lbb > ubb):
        i = np.argwhere(lbb > ubb)[0]
        raise OutOfRangeError(
            f"lb, ub: expected lb <= ub, found lb = {lbb[tuple(i)]:g} > ub = {ubb[tuple(i)]:g} at index "
            f"{tuple(int(j) for j in i)}"
        )


def _warm_active(warm_start: ArrayLike, batch: tuple[int, ...], k: int, m: int, check: bool) -> NDArray[np.int8]:
    """``warm_start`` as int8 working sets of the flat batch (nb, k + m), a C-contiguous copy."""
    ws = v.array("warm_start", warm_start, (None,))
    if ws.shape[-1:] != (k + m,):
        raise ShapeError(f"warm_start: expected shape (..., k + m) = (..., {k + m}), found {ws.shape}")
    if check:
        bad = ~np.isin(ws[..., :k], (-1.0, 0.0, 1.0))
        if np.any(bad):
            i = tuple(int(j) for j in np.argwhere(bad)[0])
            raise OutOfRangeError(
                f"warm_start: expected entries -1, 0 or +1 for the bounds (the first k), found {ws[..., :k][i]:g} "
                f"at index {i}"
            )
        bad = ~np.isin(ws[..., k:], (0.0, 1.0))
        if np.any(bad):
            i = tuple(int(j) for j in np.argwhere(bad)[0])
            raise OutOfRangeError(
                f"warm_start: expected entries 0 or 1 for the rows of G (the last m), found {ws[..., k:][i]:g} "
                f"at index {(*i[:-1], i[-1] + k)}"
            )
    _batch_shape({"warm_start": ws.shape[:-1], "H, f, lb, ub, G, h": batch})
    flat = np.broadcast_to(np.sign(ws).astype(np.int8), (*batch, k + m)).reshape(-1, k + m)
    return np.array(flat, order="C")


# ----------------------------------------------------------------------------------------------------------------------
# the numpy reference: one problem at a time


def _chol_pd(H: F64, pd_tol: float) -> F64 | None:
    """Cholesky factor of ``H``, or None when a pivot is ``<= pd_tol * max(1, max|H|)`` (not positive definite)."""
    thr = pd_tol * max(1.0, float(np.max(np.abs(H), initial=0.0)))
    try:
        L: F64 = np.asarray(np.linalg.cholesky(H), dtype=np.float64)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.diagonal(L) ** 2 > thr):
        return None
    return L


def _gi_numpy(
    H: F64,
    f: F64,
    lb: F64,
    ub: F64,
    G: F64,
    h: F64,
    L: F64,
    warm: NDArray[np.int8] | None,
    tol: float,
    max_iter: int,
) -> dict[str, Any]:
    """Goldfarb-Idnani on one problem (the numpy reference); see the module notes."""
    from scipy.linalg import solve_triangular

    k = f.shape[0]
    m = h.shape[0]
    eye = np.eye(k)
    N = np.concatenate([eye, -eye, -G], axis=0)
    b = np.concatenate([lb, -ub, -h])
    use = np.isfinite(b)
    nmax = np.concatenate([np.ones(2 * k), np.max(np.abs(G), axis=1, initial=0.0)])
    Linv = solve_triangular(L, eye, lower=True)
    act: list[int] = []

    def factor(act: list[int]) -> tuple[F64, F64]:
        q = len(act)
        if q == 0:
            return Linv.T.copy(), np.zeros((0, 0))
        Q, R = np.linalg.qr(Linv @ N[act].T, mode="complete")
        return Linv.T @ Q, R[:q, :q]

    def eqp(J: F64, R: F64, act: list[int]) -> tuple[F64, F64]:
        """Minimiser and multipliers of the QP with the working set as equalities, refined once."""
        q = len(act)
        J1, J2 = J[:, :q], J[:, q:]
        NA = N[act].T
        bA = b[act]
        w = solve_triangular(R, bA, trans="T", lower=False) if q else np.zeros(0)
        x = -J2 @ (J2.T @ f) + J1 @ w
        uu = solve_triangular(R, w + J1.T @ f, lower=False) if q else np.zeros(0)
        rs = H @ x + f - NA @ uu
        e = NA.T @ x - bA
        w2 = solve_triangular(R, -e, trans="T", lower=False) if q else np.zeros(0)
        x = x - J2 @ (J2.T @ rs) + J1 @ w2
        if q:
            uu = uu + solve_triangular(R, w2 + J1.T @ rs, lower=False)
        return x, uu

    J, R = factor(act)
    if warm is not None:
        ids = [i for i in range(k) if warm[i] < 0] + [k + i for i in range(k) if warm[i] > 0]
        ids = sorted(ids) + [2 * k + j for j in range(m) if warm[k + j] != 0]
        for i in ids:
            if not use[i]:
                continue
            d = J.T @ N[i]
            q = len(act)
            if np.linalg.norm(d[q:]) > QP_DEP_TOL * np.linalg.norm(d):
                act.append(i)
                J, R = factor(act)

    def polish(J: F64, R: F64, act: list[int]) -> tuple[F64, F64, F64, F64, list[int]]:
        """:func:`eqp` on the working set, dropping constraints whose multipliers come out negative."""
        while act:
            x, uu = eqp(J, R, act)
            if np.all(uu >= 0.0):
                return J, R, x, uu, act
            act = [i for i, ui in zip(act, uu, strict=True) if ui >= 0.0]
            J, R = factor(act)
        return J, R, -J @ (J.T @ f), np.zeros(0), act

    J, R, x, u, act = polish(J, R, act)
    it = 0
    status = STATUS_FAILED
    lam_f = None
    polished = True  # (x, u) come from polish: exact for the working set
    npolish = 0
    while True:
        s = N @ x - b
        scale = 1.0 + np.abs(b) + nmax * np.max(np.abs(x), initial=0.0)
        cand = use & (s < -QP_VIOL_TOL * scale)
        cand[act] = False
        if not np.any(cand):
            if polished or npolish >= _MAX_POLISH:
                status = STATUS_OPTIMAL
                break
            # recompute (x, u) for the working set, without constraints whose multipliers are rounding noise
            # below zero (a nearly dependent working set), then look for violated constraints again
            J, R, x, u, act = polish(J, R, act)
            polished = True
            npolish += 1
            continue
        polished = False
        rel = np.where(cand, s / np.where(cand, scale, 1.0), np.inf)
        p = int(np.argmin(rel))
        up = 0.0
        sp = float(s[p])
        done = False
        while not done:
            if it >= max_iter:
                break
            it += 1
            q = len(act)
            d = J.T @ N[p]
            z = J[:, q:] @ d[q:]
            r = solve_triangular(R, d[:q], lower=False) if q else np.zeros(0)
            rthr = _STEP_TOL * max(1.0, float(np.max(np.abs(r), initial=0.0)))
            t1, l = np.inf, -1
            for j in range(q):
                if r[j] > rthr and u[j] / r[j] < t1:
                    t1, l = u[j] / r[j], j
            dep = np.linalg.norm(d[q:]) <= QP_DEP_TOL * np.linalg.norm(d)
            t2 = np.inf if dep else -sp / float(z @ N[p])
            if t1 == np.inf and t2 == np.inf:
                lam_f = np.zeros(2 * k + m)
                lam_f[p] = 1.0
                lam_f[act] = np.maximum(-r, 0.0)
                status = STATUS_INFEASIBLE
                break
            t = min(t1, t2)
            if t2 < np.inf:
                x = x + t * z
            u = u - t * r
            up += t
            if t2 <= t1:
                act.append(p)
                u = np.append(u, up)
                done = True
            else:
                del act[l]
                u = np.delete(u, l)
                sp = float(N[p] @ x - b[p])
            J, R = factor(act)
        if status == STATUS_INFEASIBLE or not done:
            break
    out: dict[str, Any] = {"iterations": it, "status": status, "act": act}
    if status == STATUS_INFEASIBLE:
        assert lam_f is not None
        out["farkas"] = lam_f
        return out
    lam = np.zeros(2 * k + m)
    lam[act] = np.maximum(u, 0.0)
    out["x"] = x
    out["lam"] = lam
    return out


def _active_of(act: list[int], k: int, m: int) -> NDArray[np.int8]:
    a = np.zeros(k + m, dtype=np.int8)
    for i in act:
        if i < k:
            a[i] = -1
        elif i < 2 * k:
            a[i - k] = 1
        else:
            a[i - k] = 1
    return a


def _solve_numpy(
    Hf: F64,
    ff: F64,
    lbf: F64,
    ubf: F64,
    Gf: F64,
    hf: F64,
    warm: NDArray[np.int8] | None,
    tol: float,
    pd_tol: float,
    max_iter: int,
    batch: tuple[int, ...],
    keep_nonconvex: bool = False,
) -> dict[str, Any]:
    nb, k = ff.shape
    m = hf.shape[1]
    R = _empty_results(nb, k, m)
    for i in range(nb):
        L = _chol_pd(Hf[i], pd_tol)
        if L is None:
            if keep_nonconvex:  # left to the caller (status failed, flagged in R["nonconvex"])
                R["nonconvex"][i] = True
                continue
            _raise_nonconvex(Hf[i], i, batch)
        assert L is not None
        o = _gi_numpy(Hf[i], ff[i], lbf[i], ubf[i], Gf[i], hf[i], L, None if warm is None else warm[i], tol, max_iter)
        R["iterations"][i] = o["iterations"]
        R["active"][i] = _active_of(o["act"], k, m)
        if o["status"] == STATUS_INFEASIBLE:
            lam = o["farkas"]
            R["farkas_zl"][i], R["farkas_zu"][i], R["farkas_y"][i] = lam[:k], lam[k : 2 * k], lam[2 * k :]
            R["status"][i] = STATUS_INFEASIBLE
        elif o["status"] == STATUS_OPTIMAL:
            lam = o["lam"]
            R["u"][i] = o["x"]
            R["z_lb"][i], R["z_ub"][i], R["y"][i] = lam[:k], lam[k : 2 * k], lam[2 * k :]
            R["status"][i] = STATUS_OPTIMAL
        # else: iteration cap, u stays NaN, status failed
    return R


def _empty_results(nb: int, k: int, m: int) -> dict[str, Any]:
    nan = np.nan
    return {
        "u": np.full((nb, k), nan),
        "z_lb": np.full((nb, k), nan),
        "z_ub": np.full((nb, k), nan),
        "y": np.full((nb, m), nan),
        "status": np.full(nb, STATUS_FAILED, dtype=np.int8),
        "iterations": np.zeros(nb, dtype=np.int32),
        "active": np.zeros((nb, k + m), dtype=np.int8),
        "farkas_y": np.zeros((nb, m)),
        "farkas_zl": np.zeros((nb, k)),
        "farkas_zu": np.zeros((nb, k)),
        "nonconvex": np.zeros(nb, dtype=bool),
    }


def _raise_nonconvex(H: F64, i: int, batch: tuple[int, ...]) -> None:
    lam = float(np.linalg.eigvalsh(H)[0]) if np.all(np.isfinite(H)) else np.nan
    raise NonConvexError(
        f"H: expected a positive definite Hessian (nonconvex='raise'), found lambda_min = {lam:.6g} "
        f"for problem {np.unravel_index(i, batch) if batch else ()}"
    )


def _certify(
    R: dict[str, Any], Hf: F64, ff: F64, lbf: F64, ubf: F64, Gf: F64, hf: F64, tol: float
) -> tuple[F64, F64, F64, F64]:
    """Check every answer: KKT of the optimal ones, the Farkas certificate of the infeasible ones.

    Returns ``objective, kkt, farkas_res, farkas_gap``; downgrades the status of answers that fail to failed.
    """
    nb = ff.shape[0]
    status = R["status"]
    kkt = np.full(nb, np.nan)
    objective = np.full(nb, np.nan)
    fres = np.full(nb, np.nan)
    fgap = np.full(nb, np.nan)
    opt = np.flatnonzero(status == STATUS_OPTIMAL)
    if opt.size:
        u = R["u"][opt]
        kkt[opt] = qp_kkt_residual(
            Hf[opt], ff[opt], lbf[opt], ubf[opt], Gf[opt], hf[opt], u, R["z_lb"][opt], R["z_ub"][opt], R["y"][opt]
        )
        objective[opt] = 0.5 * np.einsum("bi,bij,bj->b", u, Hf[opt], u) + np.einsum("bi,bi->b", ff[opt], u)
        bad = opt[~(kkt[opt] <= tol)]
        status[bad] = STATUS_FAILED
    inf = np.flatnonzero(status == STATUS_INFEASIBLE)
    if inf.size:
        res, gap = farkas_residual(
            lbf[inf], ubf[inf], Gf[inf], hf[inf], R["farkas_y"][inf], R["farkas_zl"][inf], R["farkas_zu"][inf]
        )
        fres[inf], fgap[inf] = res, gap
        bad = inf[~((res <= tol) & (gap < -QP_FARKAS_GAP_TOL))]
        status[bad] = STATUS_FAILED
    return objective, kkt, fres, fgap


# ----------------------------------------------------------------------------------------------------------------------
# the public batch solver


def solve_qp(
    H: ArrayLike,
    f: ArrayLike,
    lb: ArrayLike,
    ub: ArrayLike,
    G: ArrayLike | None = None,
    h: ArrayLike | None = None,
    *,
    warm_start: ArrayLike | None = None,
    tol: float = 1e-10,
    pd_tol: float = 1e-12,
    max_iter: int | None = None,
    nonconvex: Literal["global", "raise"] = "global",
    on_failure: Literal["raise", "flag"] = "raise",
    validate: bool = True,
    backend: Literal["auto", "numba", "numpy"] = "auto",
    threads: int | None = None,
    gap_tol: float = C.BNB_GAP_TOL,
    node_limit: int = C.BNB_NODE_LIMIT,
) -> QPSolution:
    """Solve a batch of QPs ``min 1/2 U'HU + f'U  s.t.  lb <= U <= ub,  G U <= h``.

    Parameters
    ----------
    H : array_like, shape (..., k, k)
        Symmetric Hessians (positive definite: the convex path; else see ``nonconvex``).
    f : array_like, shape (..., k)
        Linear terms.
    lb, ub : array_like, shape (..., k)
        Bounds, ``lb <= ub``; entries may be ``-inf`` / ``+inf`` (no bound) on convex problems.
    G : array_like, shape (..., m, k), optional
        Rows of the general inequalities (``m`` may be 0); None: none (then ``h`` must be None).
    h : array_like, shape (..., m), optional
        Right-hand sides; ``+inf`` leaves its row out, NaN and ``-inf`` are refused (``-inf`` would be a row no
        ``U`` satisfies; pass a finite negative value with a zero row to state an infeasible problem).
    warm_start : array_like of int, shape (..., k + m), optional
        Working set to start from, e.g. ``previous.active`` (see :attr:`QPSolution.active`). Constraints of it
        that are linearly dependent on earlier ones (in the order lower bounds, upper bounds, rows) or whose
        multipliers come out negative are left out.
    tol : float
        Certification threshold on the relative KKT residual (:func:`qp_kkt_residual`) and on the relative
        residual of an infeasibility certificate (:func:`farkas_residual`).
    pd_tol : float
        ``H`` counts as positive definite when every Cholesky pivot exceeds ``pd_tol * max(1, max|H|)``.
    max_iter : int, optional
        Iteration cap of the dual active-set method (default ``3 (2k + m) + 50``); a problem that reaches it
        is failed.
    nonconvex : {"global", "raise"}
        A problem whose ``H`` is not positive definite: its global minimiser by branch and bound (default;
        decision D-GLOBAL-BNB: finite bounds needed; feasibility is decided first on the convex path, so an
        infeasible one gets its checked certificate; without ``G`` the search of :func:`~dualmpc.qp.box.solve_box_qp`,
        with ``G`` the one on the concave eigen-directions), or raise :class:`NonConvexError` naming
        ``lambda_min``.
    gap_tol, node_limit : float, int
        Branch and bound: proved when ``objective - lower_bound <= gap_tol * max(1, |objective|)`` (status
        global); after ``node_limit`` nodes, the best point with status gap and its lower bound.
    on_failure : {"raise", "flag"}
        Raise :class:`UncertifiedSolutionError` if any answer fails its certificate (default), or return it
        with ``status == STATUS_FAILED``.
    validate : bool
        Check the inputs (shapes, finiteness, symmetry, ``lb <= ub``, ``h`` not NaN or -inf).
    backend : {"auto", "numba", "numpy"}
        The compiled kernel or the numpy reference; ``"auto"`` takes the compiled kernel for batches of 500
        problems or more when numba is importable. Both take the same decisions and agree to rounding.
    threads : int, optional
        Threads of the compiled backend (default: the usable cores).

    Returns
    -------
    QPSolution
        Infeasible problems are answers, not errors: ``status == STATUS_INFEASIBLE`` with a checked certificate.

    Raises
    ------
    ShapeError, NonFiniteError, NotSymmetricError, OutOfRangeError, InvalidTypeError
        Invalid arguments (the message names the argument, the expectation and the finding).
    NonConvexError
        ``H`` not positive definite with ``nonconvex="raise"``, or with an infinite bound.
    UncertifiedSolutionError
        An answer failed its certificate and ``on_failure="raise"``.
    """
    if on_failure not in ("raise", "flag"):
        raise OutOfRangeError(f"on_failure: expected 'raise' or 'flag', found {on_failure!r}")
    if nonconvex not in ("global", "raise"):
        raise OutOfRangeError(f"nonconvex: expected 'global' or 'raise', found {nonconvex!r}")
    node_limit = v.integer("node_limit", node_limit, low=1)
    gap_tol = v.scalar("gap_tol", gap_tol, low=0.0)
    if threads is not None:
        threads = v.integer("threads", threads, low=1)
    if max_iter is not None:
        max_iter = v.integer("max_iter", max_iter, low=1)
    if validate:
        tol = v.scalar("tol", tol, low=0.0, low_open=True)
        pd_tol = v.scalar("pd_tol", pd_tol, low=0.0)
    Ha, fa, lba, uba, Ga, ha = _validated(H, f, lb, ub, G, h, validate)
    k = Ha.shape[-1]
    m = Ga.shape[-2]
    batch = _batch_shape(
        {"H": Ha.shape[:-2], "f": fa.shape[:-1], "lb": lba.shape[:-1], "ub": uba.shape[:-1], "G": Ga.shape[:-2],
         "h": ha.shape[:-1]}
    )  # fmt: skip
    if validate:
        _check_box(lba, uba)
    warm = None if warm_start is None else _warm_active(warm_start, batch, k, m, validate)
    mi = 3 * (2 * k + m) + 50 if max_iter is None else max_iter
    Hf = _flat(Ha, (*batch, k, k), 2)
    ff = _flat(fa, (*batch, k), 1)
    lbf = _flat(lba, (*batch, k), 1)
    ubf = _flat(uba, (*batch, k), 1)
    Gf = _flat(Ga, (*batch, m, k), 2)
    hf = _flat(ha, (*batch, m), 1)
    nb = ff.shape[0]

    from dualmpc._runtime import resolve_backend

    # the non-convex problems (nonconvex="global"): feasibility on the convex path, then branch and bound
    # the convex path decides convexity (its Cholesky test); with nonconvex="global" the problems it finds
    # non-convex are left to branch and bound (feasibility first, then the search)
    keep = nonconvex == "global"
    if resolve_backend(backend, work=nb, small=500) == "numba" and nb:
        R = _solve_numba(Hf, ff, lbf, ubf, Gf, hf, warm, tol, pd_tol, mi, batch, threads, keep_nonconvex=keep)
    else:
        R = _solve_numpy(Hf, ff, lbf, ubf, Gf, hf, warm, tol, pd_tol, mi, batch, keep_nonconvex=keep)
    if "computed" in R:  # the compiled kernel certified its answers itself (the same definitions)
        objective, kkt, fres, fgap = R["computed"]
    else:
        objective, kkt, fres, fgap = _certify(R, Hf, ff, lbf, ubf, Gf, hf, tol)
    glob = R["nonconvex"]
    for arr in (objective, kkt, fres, fgap):
        arr[glob] = np.nan
    path = np.full(nb, QP_PATH_DUAL, dtype=np.int8)
    lower = objective.copy()
    nodes = np.zeros(nb, dtype=np.int64)
    if glob.any():
        _solve_global(
            Hf, ff, lbf, ubf, Gf, hf, np.flatnonzero(glob), R, objective, kkt, fres, fgap, path, lower, nodes,
            tol=tol, pd_tol=pd_tol, max_iter=mi, gap_tol=gap_tol, node_limit=node_limit, backend=backend,
            threads=threads,
        )  # fmt: skip
    status = R["status"]
    if on_failure == "raise" and np.any(status == STATUS_FAILED):
        i = int(np.flatnonzero(status == STATUS_FAILED)[0])
        raise UncertifiedSolutionError(
            f"solve_qp: expected a certified answer (relative KKT residual <= {tol:g}, or a checked infeasibility "
            f"certificate), found KKT residual {kkt[i]:.3g}, certificate residual {fres[i]:.3g} and value "
            f"{fgap[i]:.3g} after {int(R['iterations'][i])} iterations for problem "
            f"{np.unravel_index(i, batch) if batch else ()}"
        )
    infeas = status == STATUS_INFEASIBLE
    for key in ("u", "z_lb", "z_ub", "y"):
        R[key][infeas] = np.nan
    return QPSolution(
        u=R["u"].reshape(*batch, k),
        objective=objective.reshape(batch),
        status=status.reshape(batch),
        path=path.reshape(batch),
        z_lb=R["z_lb"].reshape(*batch, k),
        z_ub=R["z_ub"].reshape(*batch, k),
        y=R["y"].reshape(*batch, m),
        kkt=kkt.reshape(batch),
        iterations=R["iterations"].reshape(batch),
        active=R["active"].reshape(*batch, k + m),
        farkas_y=R["farkas_y"].reshape(*batch, m),
        farkas_zl=R["farkas_zl"].reshape(*batch, k),
        farkas_zu=R["farkas_zu"].reshape(*batch, k),
        farkas_res=fres.reshape(batch),
        farkas_gap=fgap.reshape(batch),
        lower_bound=np.where(status == STATUS_FAILED, np.nan, np.minimum(lower, objective)).reshape(batch),
        nodes=nodes.reshape(batch),
    )


def _face_polish(H: F64, f: F64, A: F64, c: F64, u: F64) -> F64:
    """Primal active-set steps of ``q`` from a feasible ``u``, on the face of the constraints active at it.

    ``A u <= c`` (rows with ``c = inf`` ignored); each step moves toward the face's minimiser as far as feasibility
    allows, until the minimiser is reached or the face's reduced Hessian is not positive definite. Never raises
    ``q`` or leaves the feasible set.
    """
    from scipy.linalg import null_space

    finite = np.isfinite(c)
    A, c = A[finite], c[finite]
    q0 = float(0.5 * u @ H @ u + f @ u)
    for _ in range(2 * A.shape[0] + 2):
        slack = c - A @ u
        scale = 1.0 + np.abs(c) + np.max(np.abs(A), axis=1) * max(1.0, float(np.max(np.abs(u))))
        act = slack <= 1e-9 * scale
        N = null_space(A[act]) if act.any() else np.eye(u.size)
        if N.shape[1] == 0:
            break
        Hn = N.T @ H @ N
        if np.linalg.eigvalsh(Hn)[0] <= 0.0:
            break
        d = N @ np.linalg.solve(Hn, -(N.T @ (H @ u + f)))
        Ad = A @ d
        block = ~act & (Ad > 0.0)
        t = min(1.0, float(np.min(np.maximum(slack[block], 0.0) / Ad[block]))) if block.any() else 1.0
        w = u + t * d
        qw = float(0.5 * w @ H @ w + f @ w)
        if not (qw <= q0 and np.all(A @ w <= c + 1e-12 * scale)):
            break
        u, q0 = w, qw
        if t >= 1.0:
            break
    return u


def _solve_global(
    Hf: F64,
    ff: F64,
    lbf: F64,
    ubf: F64,
    Gf: F64,
    hf: F64,
    idx: NDArray[np.intp],
    R: dict[str, Any],
    objective: F64,
    kkt: F64,
    fres: F64,
    fgap: F64,
    path: NDArray[np.int8],
    lower: F64,
    nodes: NDArray[np.int64],
    *,
    tol: float,
    pd_tol: float,
    max_iter: int,
    gap_tol: float,
    node_limit: int,
    backend: Literal["auto", "numba", "numpy"] = "auto",
    threads: int | None = None,
) -> None:
    """The non-convex problems ``idx`` of a flat batch by branch and bound (decision D-GLOBAL-BNB), in place.

    Feasibility first: the convex QPs ``min 1/2 |U|^2`` over the same constraints, all in one batch on the
    convex path of ``backend``; an infeasible problem keeps that solve's checked Farkas certificate. Then :func:`dualmpc._numba.bnb.bnb_solve` (no rows) or
    :func:`dualmpc._numba.bnb_rows.bnb_rows_solve` (rows; those with ``h = +inf`` left out: the direction search
    or the variable search by the number of concave directions, each handing over to the other at its node
    limit). The point is certified as a KKT point with multipliers fitted by non-negative least squares on the
    constraints active at it (the status is failed if that residual exceeds ``tol``), and the gap certifies
    global optimality. The searches run on ``threads`` threads, one problem per task (compiled, they release the
    GIL; each problem's answer is independent of the others and of the thread count); the polish and the
    certificate run after them in the calling thread.
    """
    from scipy.optimize import nnls

    from dualmpc._numba import bnb as BK
    from dualmpc._numba import bnb_rows as BR
    from dualmpc._runtime import default_threads, resolve_backend, run_split

    k = ff.shape[1]
    m = hf.shape[1]
    for i in idx:
        if not (np.all(np.isfinite(lbf[i])) and np.all(np.isfinite(ubf[i]))):
            raise NonConvexError(
                f"lb, ub: expected finite bounds for a non-convex QP (it may be unbounded), found +-inf in "
                f"problem {int(i)} (lambda_min(H) = {float(np.linalg.eigvalsh(Hf[i])[0]):.6g})"
            )
    # feasibility of all of them at once: the convex QP min 1/2 |U|^2 over the same constraints
    nf = idx.size
    one = (np.broadcast_to(np.eye(k), (nf, k, k)), np.zeros((nf, k)), lbf[idx], ubf[idx], Gf[idx], hf[idx])
    if resolve_backend(backend, work=nf, small=1) == "numba":
        Hn, fn, ln, un, Gn, hn = (np.ascontiguousarray(a) for a in one)
        feas = _solve_numba(Hn, fn, ln, un, Gn, hn, None, tol, pd_tol, max_iter, (nf,), threads)
        _, _, fr, fg = feas["computed"]
    else:
        feas = _solve_numpy(*one, None, tol, pd_tol, max_iter, (nf,))
        _, _, fr, fg = _certify(feas, *one, tol)
    path[idx] = C.PATH_BNB
    todo = []
    for j, i in enumerate(idx):
        if feas["status"][j] == STATUS_INFEASIBLE:
            R["status"][i] = STATUS_INFEASIBLE
            for key in ("farkas_y", "farkas_zl", "farkas_zu"):
                R[key][i] = feas[key][j]
            fres[i], fgap[i] = fr[j], fg[j]
        elif feas["status"][j] != STATUS_OPTIMAL:
            R["status"][i] = STATUS_FAILED
        else:
            todo.append(int(i))

    found = np.empty((len(todo), k))
    infos = np.empty((len(todo), BK.N_INFO))
    codes = np.empty(len(todo), dtype=np.int64)

    def search(j: int) -> None:
        """The branch and bound of problem ``todo[j]``: compiled, it releases the GIL and touches only its own row."""
        i = todo[j]
        H, f, lb, ub, G, h = (np.ascontiguousarray(a[i], dtype=np.float64) for a in (Hf, ff, lbf, ubf, Gf, hf))
        keep = np.isfinite(h)
        u, info = found[j], infos[j]
        if keep.any():
            Gk, hk = np.ascontiguousarray(G[keep]), np.ascontiguousarray(h[keep])
            codes[j] = BR.bnb_rows_solve(H, f, lb, ub, Gk, hk, gap_tol, node_limit, pd_tol, tol, u, info)
        else:
            codes[j] = BK.bnb_solve(H, f, lb, ub, gap_tol, node_limit, pd_tol, tol, u, info)

    def block(a: int, b: int) -> None:
        for j in range(a, b):
            search(j)

    # the searches on threads, one problem per task (each independent: the thread count changes no number); the
    # polish and the certificate after them, in this thread
    nthreads = default_threads() if threads is None else threads
    run_split(block, len(todo), nthreads, block=1)
    for j, i in enumerate(todo):
        H, f, lb, ub, G, h = (np.ascontiguousarray(a[i], dtype=np.float64) for a in (Hf, ff, lbf, ubf, Gf, hf))
        keep = np.isfinite(h)
        u, info, sta = found[j].copy(), infos[j], int(codes[j])
        nodes[i] = int(info[BK.B_NODES])
        if sta not in (C.STATUS_GLOBAL, C.STATUS_GAP) or not np.all(np.isfinite(u)):
            R["status"][i] = STATUS_FAILED
            continue
        A = np.vstack([-np.eye(k), np.eye(k), G])
        c = np.concatenate([-lb, ub, h])
        if keep.any():  # the search's point is a relaxation's minimiser: polish it on its face
            u = _face_polish(H, f, A, c, u)
        # multipliers at u: NNLS on the active constraints a'u = c (-e_j for lb, +e_j for ub, rows of G)
        g = H @ u + f
        scale = 1.0 + np.abs(np.where(np.isfinite(c), c, 0.0)) + np.max(np.abs(A), axis=1) * np.max(np.abs(u))
        act = np.isfinite(c) & (c - A @ u <= 1e-9 * scale)
        lam = np.zeros(2 * k + m)
        if act.any():
            lam[act] = nnls(A[act].T, -g)[0]
        zl, zu, y = lam[:k], lam[k : 2 * k], lam[2 * k :]
        r = float(qp_kkt_residual(H, f, lb, ub, G, h, u, zl, zu, y))
        R["u"][i], R["z_lb"][i], R["z_ub"][i], R["y"][i] = u, zl, zu, y
        kkt[i] = r
        objective[i] = float(0.5 * u @ H @ u + f @ u)
        lower[i] = float(info[BK.B_LOWER])
        R["status"][i] = sta if r <= tol else STATUS_FAILED


def _solve_numba(
    Hf: F64,
    ff: F64,
    lbf: F64,
    ubf: F64,
    Gf: F64,
    hf: F64,
    warm: NDArray[np.int8] | None,
    tol: float,
    pd_tol: float,
    max_iter: int,
    batch: tuple[int, ...],
    threads: int | None,
    keep_nonconvex: bool = False,
) -> dict[str, Any]:
    """The compiled path of :func:`solve_qp` (:func:`dualmpc._numba.dense.dense_range` on blocks of the batch).

    A non-convex problem raises, or with ``keep_nonconvex`` is flagged in ``R["nonconvex"]`` (status failed).
    """
    from dualmpc._numba import dense as DK
    from dualmpc._runtime import default_threads, run_split

    nb, k = ff.shape
    m = hf.shape[1]
    use_warm = warm is not None
    if warm is None:
        warm = np.zeros((1, k + m), dtype=np.int8)  # not read
    Hc, fc, lc, uc, Gc, hc = (
        np.require(a, dtype=np.float64, requirements=("C", "W", "A")) for a in (Hf, ff, lbf, ubf, Gf, hf)
    )
    R = _empty_results(nb, k, m)
    objective = np.empty(nb)
    kkt = np.empty(nb)
    fres = np.empty(nb)
    fgap = np.empty(nb)
    code = np.empty(nb, dtype=np.int8)
    flags: list[int] = []

    def work(a: int, b: int) -> None:
        flags.append(
            DK.dense_range(
                Hc, fc, lc, uc, Gc, hc, warm, use_warm, a, b, tol, pd_tol, max_iter, R["u"], R["z_lb"], R["z_ub"],
                R["y"], R["active"], R["farkas_zl"], R["farkas_zu"], R["farkas_y"], objective, kkt, fres, fgap,
                R["status"], R["iterations"], code,
            )
        )  # fmt: skip

    nthreads = default_threads() if threads is None else threads
    run_split(work, nb, nthreads, block=_block_size(nb, nthreads, k, m))
    seen = 0
    for fl in flags:
        seen |= fl
    R["nonconvex"] = code == C.ERR_NONCONVEX
    if seen & C.FLAG_NONCONVEX and not keep_nonconvex:
        i = int(np.flatnonzero(R["nonconvex"])[0])
        _raise_nonconvex(Hc[i], i, batch)
    R["computed"] = (objective, kkt, fres, fgap)
    return R


def _block_size(nb: int, threads: int, k: int, m: int) -> int:
    """Problems per kernel call of :func:`_solve_numba`: a whole number of blocks per thread.

    A QP takes roughly ``0.03 k (k + m) + 1`` us on one core. Below ~2 ms of solves the batch is one block (no
    thread pool, which costs ~0.3 ms to start); above, up to four blocks per thread of at least ~2 ms each, and
    always a multiple of ``threads`` blocks, so that the threads finish together (5 blocks on 2 threads would leave
    one thread idle for a fifth of the time). The results do not depend on it.
    """
    total = nb * (0.03 * k * (k + m) + 1.0)
    if threads <= 1 or total < 2000.0:
        return max(1, nb)
    per = int(min(4.0, max(1.0, total // (threads * 2000.0))))
    return max(1, -(-nb // (threads * per)))


# ----------------------------------------------------------------------------------------------------------------------
# one problem per call

_SINGLE_SIGNATURE = (
    "(float64[:, ::1], float64[::1], float64[::1], float64[::1], float64[:, ::1], float64[::1], float64[::1])"
)
_SINGLE_KERNEL: list[Any] = []


def _single_kernel() -> Any:
    """:func:`dualmpc._numba.dense.dense_ws` for C-contiguous float64 arrays, compiled (or loaded) once.

    ``dense_ws`` is :func:`~dualmpc._numba.dense.dense_single` with the outputs and the work array in one buffer.
    Further signatures are then disabled, so numba's dispatch is the type check of :meth:`QPWorkspace.solve`.
    """
    if not _SINGLE_KERNEL:
        from dualmpc._numba import dense as DK

        fn = DK.dense_ws
        fn.compile(_SINGLE_SIGNATURE)
        fn.disable_compile()
        _SINGLE_KERNEL.append(fn)
    return _SINGLE_KERNEL[0]


class QPWorkspace:
    """Solve one QP ``min 1/2 u'Hu + f'u  s.t.  lb <= u <= ub,  G u <= h`` per call, everything preallocated.

    The compiled kernel of :func:`solve_qp` (:func:`dualmpc._numba.dense.dense_core`, the same code as
    ``solve_qp(..., backend="numba")``, so the answers are equal bit for bit; the numpy reference agrees to
    rounding), without broadcasting, validation in Python or a result object: a few microseconds of overhead.
    Results of the last solve are in :attr:`u`, :attr:`z_lb`, :attr:`z_ub`, :attr:`y` (the Farkas certificate
    when infeasible), :attr:`active` (arrays owned by the workspace, overwritten by the next solve) and the scalar
    properties.

    Parameters
    ----------
    k : int
        Number of variables (>= 1).
    m : int
        Number of rows of ``G`` (>= 0).
    tol, pd_tol, max_iter, on_failure
        As :func:`solve_qp`.

    Notes
    -----
    :meth:`solve` takes float64 numpy arrays of exactly the workspace's shapes (``InvalidTypeError`` or
    ``ShapeError`` naming the argument otherwise; non-contiguous arrays are copied) and checks in the kernel that
    ``H``, ``f``, ``G`` are finite, the bounds not NaN, ``lb <= ub`` without an empty box and ``h`` neither NaN nor
    -inf (``OutOfRangeError`` / ``NonFiniteError`` with the messages of :func:`solve_qp`). Not checked: the symmetry
    of ``H`` (the kernel's Cholesky reads its lower triangle). Infeasible problems return with
    :attr:`status` ``== STATUS_INFEASIBLE``; an uncertified answer raises :class:`UncertifiedSolutionError` unless
    ``on_failure="flag"``. One workspace serves one thread at a time.

    Examples
    --------
    >>> ws = QPWorkspace(2, 1)
    >>> H, f = np.eye(2), np.array([-1.0, -1.0])
    >>> ws.solve(H, f, np.full(2, -np.inf), np.full(2, np.inf), np.array([[1.0, 1.0]]), np.array([1.0]))
    array([0.5, 0.5])
    >>> ws.status == STATUS_OPTIMAL, ws.y
    (True, array([0.5]))
    """

    __slots__ = ("_active", "_buf", "_k", "_kernel", "_m", "_on_failure", "_tol", "_u", "_work", "_y", "_zl", "_zu")

    def __init__(
        self,
        k: int,
        m: int,
        *,
        tol: float = 1e-10,
        pd_tol: float = 1e-12,
        max_iter: int | None = None,
        on_failure: Literal["raise", "flag"] = "raise",
    ) -> None:
        from dualmpc._numba import dense as DK

        k = v.integer("k", k, low=1)
        m = v.integer("m", m, low=0)
        if on_failure not in ("raise", "flag"):
            raise OutOfRangeError(f"on_failure: expected 'raise' or 'flag', found {on_failure!r}")
        tol = v.scalar("tol", tol, low=0.0, low_open=True)
        pd_tol = v.scalar("pd_tol", pd_tol, low=0.0)
        mi = 3 * (2 * k + m) + 50 if max_iter is None else v.integer("max_iter", max_iter, low=1)
        self._kernel = _single_kernel()
        self._k, self._m = k, m
        self._tol = tol
        self._on_failure = on_failure
        # one buffer (dense_ws): the work array, then u, z_lb, z_ub, y and the int8 working set, as views
        n = DK.work_size(k, m)
        self._buf = np.zeros(DK.ws_size(k, m))
        self._work = self._buf[:n]
        DK.init_work(self._work, k, m, tol, pd_tol, mi)
        self._u = self._buf[n : n + k]
        self._zl = self._buf[n + k : n + 2 * k]
        self._zu = self._buf[n + 2 * k : n + 3 * k]
        self._y = self._buf[n + 3 * k : n + 3 * k + m]
        self._buf[n : n + 3 * k + m] = np.nan
        self._active = self._buf[n + 3 * k + m :].view(np.int8)[: k + m]

    def solve(self, H: F64, f: F64, lb: F64, ub: F64, G: F64, h: F64, *, warm_start: ArrayLike | None = None) -> F64:
        """Solve one QP; return the minimiser (the workspace's array :attr:`u`, NaN when infeasible).

        Parameters
        ----------
        H : ndarray, shape (k, k), float64
            Symmetric positive definite Hessian.
        f, lb, ub : ndarray, shape (k,), float64
            Linear term and bounds (bounds may be infinite).
        G : ndarray, shape (m, k), float64
            Rows of the inequalities.
        h : ndarray, shape (m,), float64
            Right-hand sides (``+inf``: row left out).
        warm_start : array_like of int, shape (k + m,), optional
            Working set to start from (:attr:`QPSolution.active`'s rule); ``warm_start=ws.active`` costs nothing.

        Returns
        -------
        ndarray, shape (k,)
            The minimiser; :attr:`status` and the other properties describe it until the next call.

        Raises
        ------
        InvalidTypeError, ShapeError, NonFiniteError, OutOfRangeError
            Arguments of the wrong type or shape, or data :func:`solve_qp` refuses.
        NonConvexError
            ``H`` not positive definite.
        UncertifiedSolutionError
            The answer failed its certificate and ``on_failure="raise"``.
        """
        if warm_start is not None:
            if warm_start is not self._active:
                ws = _warm_active(warm_start, (), self._k, self._m, True)[0]
                self._active[:] = ws
            self._work[C.QW_WARM] = 1.0
        try:
            code = self._kernel(H, f, lb, ub, G, h, self._buf)
        except TypeError:
            code = self._solve_converted(H, f, lb, ub, G, h)
        if code:
            self._raise(int(code), H, f, lb, ub, G, h)
        return self._u

    # results of the last solve
    @property
    def u(self) -> F64:
        """Minimiser of the last solve (NaN when infeasible); the workspace's array."""
        return self._u

    @property
    def z_lb(self) -> F64:
        """Multipliers of the lower bounds (the certificate's when infeasible)."""
        return self._zl

    @property
    def z_ub(self) -> F64:
        """Multipliers of the upper bounds (the certificate's when infeasible)."""
        return self._zu

    @property
    def y(self) -> F64:
        """Multipliers of ``G u <= h`` (the certificate's when infeasible)."""
        return self._y

    @property
    def active(self) -> NDArray[np.int8]:
        """Working set of the last solve (:attr:`QPSolution.active`'s rule); pass it as ``warm_start``."""
        return self._active

    @property
    def status(self) -> int:
        """:data:`STATUS_OPTIMAL`, :data:`STATUS_INFEASIBLE` or :data:`STATUS_FAILED` (also before the first solve)."""
        return int(self._work[C.QW_STATUS])

    @property
    def iterations(self) -> int:
        """Dual active-set iterations of the last solve."""
        return int(self._work[C.QW_ITERS])

    @property
    def kkt(self) -> float:
        """Relative KKT residual (:func:`qp_kkt_residual`, computed in the kernel); NaN when infeasible."""
        return float(self._work[C.QW_KKT])

    @property
    def objective(self) -> float:
        """``1/2 u'Hu + f'u`` at the solution; NaN when infeasible."""
        return float(self._work[C.QW_OBJECTIVE])

    @property
    def farkas_res(self) -> float:
        """Relative residual of the infeasibility certificate (:func:`farkas_residual`); NaN unless infeasible."""
        return float(self._work[C.QW_FARKAS_RES])

    @property
    def farkas_gap(self) -> float:
        """Value of the infeasibility certificate (:func:`farkas_residual`), negative; NaN unless infeasible."""
        return float(self._work[C.QW_FARKAS_GAP])

    @property
    def certified(self) -> bool:
        """Whether the last answer passed its certificate (optimal or infeasible)."""
        return self.status != STATUS_FAILED

    def __repr__(self) -> str:
        return f"QPWorkspace(k={self._k}, m={self._m}, tol={self._tol:g}, on_failure={self._on_failure!r})"

    def _solve_converted(self, *arrays: object) -> int:
        """After numba's dispatch raised ``TypeError``: our exception, or the kernel on C-contiguous copies."""
        k, m = self._k, self._m
        shapes = {"H": (k, k), "f": (k,), "lb": (k,), "ub": (k,), "G": (m, k), "h": (m,)}
        conv = []
        try:
            for (name, shape), arr in zip(shapes.items(), arrays, strict=True):
                if not isinstance(arr, np.ndarray):
                    raise InvalidTypeError(f"{name}: expected a numpy.ndarray of float64, found {type(arr).__name__}")
                if arr.shape != shape:
                    raise ShapeError(f"{name}: expected shape {shape}, found {arr.shape}")
                if arr.dtype != np.float64:
                    raise InvalidTypeError(f"{name}: expected dtype float64, found {arr.dtype}")
                conv.append(np.array(arr, dtype=np.float64, order="C"))
        except Exception:
            self._work[C.QW_WARM] = 0.0
            raise
        return int(self._kernel(*conv, self._buf))

    def _raise(self, code: int, *arrays: Any) -> None:
        k, m = self._k, self._m
        if code == C.ERR_UNCERTIFIED:
            if self._on_failure == "flag":
                return
            raise UncertifiedSolutionError(
                f"QPWorkspace.solve: expected a certified answer (relative KKT residual <= {self._tol:g}, or a "
                f"checked infeasibility certificate), found KKT residual {self.kkt:.3g}, certificate residual "
                f"{self.farkas_res:.3g} and value {self.farkas_gap:.3g} after {self.iterations} iterations"
            )
        if code == C.ERR_NONCONVEX:
            _raise_nonconvex(np.asarray(arrays[0], dtype=np.float64), 0, ())
        if code == C.ERR_INVALID:
            a = _validated(arrays[0], arrays[1], arrays[2], arrays[3], arrays[4], arrays[5], True)
            _check_box(a[2], a[3])
            raise OutOfRangeError("H, f, lb, ub, G, h: expected data solve_qp accepts, found otherwise")
        names = {C.ERR_SHAPE_H: 0, C.ERR_SHAPE_F: 1, C.ERR_SHAPE_LB: 2, C.ERR_SHAPE_UB: 3, C.ERR_SHAPE_G: 4}
        names[C.ERR_SHAPE_RHS] = 5
        shapes = [(k, k), (k,), (k,), (k,), (m, k), (m,)]
        j = names.get(code, -1)
        if j < 0:
            raise ShapeError(f"u, z_lb, z_ub, y, active: expected the workspace's arrays, found code {code}")
        name = ("H", "f", "lb", "ub", "G", "h")[j]
        raise ShapeError(f"{name}: expected shape {shapes[j]}, found {getattr(arrays[j], 'shape', None)}")
