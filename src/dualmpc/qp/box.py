"""Batched box-constrained QP solver with certificates.

Solves, for a batch of problems at once,

    minimise 1/2 u' H u + f' u   subject to   lb <= u <= ub.

Two paths, chosen per problem from the smallest eigenvalue of ``H``:

* **convex** (``lambda_min(H) > pd_tol * max(1, |lambda|_max)``): a primal-dual active-set
  (semismooth Newton) iteration, vectorised over the batch, warm-startable from an
  active set; problems that do not settle within ``max_iter`` iterations go to a
  primal active-set method with Bland's rule (finite for strictly convex QPs), and,
  if that does not certify either and the problem is small, to face enumeration.
* **non-convex** (everything else): the global minimiser over the box (finite bounds), for
  ``k <= max_enum_size`` variables (default 12) exactly, by enumerating the ``3^k`` faces of
  the box (each variable at its lower bound, its upper bound, or free). On a face whose free
  block ``H_FF`` is positive definite the face's stationary point is a candidate; faces with
  an indefinite or singular ``H_FF`` attain their minimum on their boundary, i.e. on a smaller
  face, so the candidates contain the global minimiser. Above that size (or with
  ``method="bnb"``), by branch and bound (:mod:`dualmpc._numba.bnb`, decision D-GLOBAL-BNB):
  a point and a lower bound on the global minimum, proved within ``gap_tol`` relative
  (status ``global``) or, when ``node_limit`` nodes did not suffice, the best point found with
  both bounds (status ``gap``).

Every returned solution carries its KKT residual (relative, see :func:`kkt_residual`);
a solution whose residual exceeds ``tol`` is never returned silently: by default the
solver raises :class:`UncertifiedSolutionError`.

:class:`BoxQPWorkspace` solves one problem per call with the same compiled algorithm and preallocated
scratch, for callers that solve one QP at a time in their own loop (a few microseconds per call instead of
the tens that :func:`solve_box_qp`'s broadcasting, validation and result object cost at batch size 1).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _codes as C
from dualmpc import _validate as v
from dualmpc._codes import (
    MAX_ENUM_SIZE_LIMIT,
    PATH_ACTIVE_SET,
    PATH_BNB,
    PATH_ENUMERATION,
    PATH_FALLBACK,
    PATH_NAMES,
    STATUS_FAILED,
    STATUS_GAP,
    STATUS_GLOBAL,
    STATUS_NAMES,
    STATUS_OPTIMAL,
)
from dualmpc.exceptions import (
    InvalidTypeError,
    NonConvexError,
    OutOfRangeError,
    ProblemTooLargeError,
    ShapeError,
    UncertifiedSolutionError,
)

__all__ = [
    "PATH_ACTIVE_SET",
    "PATH_BNB",
    "PATH_ENUMERATION",
    "PATH_FALLBACK",
    "PATH_NAMES",
    "STATUS_FAILED",
    "STATUS_GAP",
    "STATUS_GLOBAL",
    "STATUS_NAMES",
    "STATUS_OPTIMAL",
    "BoxQPSolution",
    "BoxQPWorkspace",
    "kkt_residual",
    "solve_box_qp",
]

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class BoxQPSolution:
    """Solutions of a batch of box QPs and their diagnostics.

    Attributes
    ----------
    u : ndarray, shape (..., k)
        Minimisers.
    objective : ndarray, shape (...)
        ``1/2 u' H u + f' u`` at ``u``.
    status : ndarray of int, shape (...)
        :data:`STATUS_OPTIMAL`, :data:`STATUS_GLOBAL`, :data:`STATUS_GAP` (branch and bound at its node limit:
        ``u`` is the best point found, ``lower_bound`` the proved bound) or :data:`STATUS_FAILED`.
    path : ndarray of int, shape (...)
        Which path produced ``u`` (:data:`PATH_NAMES`).
    kkt : ndarray, shape (...)
        Relative KKT residual, see :func:`kkt_residual`.
    lambda_min : ndarray, shape (...)
        Smallest eigenvalue of ``H``.
    iterations : ndarray of int, shape (...)
        Active-set iterations (0 for enumeration).
    active : ndarray of int8, shape (..., k)
        -1 at the lower bound, +1 at the upper bound, 0 free; a warm start for the next solve.
    lower_bound : ndarray, shape (...)
        A proved lower bound on the global minimum: ``objective`` itself where the solution is certified optimal
        (the convex path, the enumeration), the branch and bound's bound on its path. NaN for a failed problem.
    nodes : ndarray of int, shape (...)
        Nodes the branch and bound processed (0 on the other paths).
    """

    u: F64
    objective: F64
    status: NDArray[np.int8]
    path: NDArray[np.int8]
    kkt: F64
    lambda_min: F64
    iterations: NDArray[np.int32]
    active: NDArray[np.int8]
    lower_bound: F64
    nodes: NDArray[np.int64]

    @property
    def gap(self) -> F64:
        """Relative gap ``(objective - lower_bound) / max(1, |objective|)`` (0 where proved exactly)."""
        return np.asarray((self.objective - self.lower_bound) / np.maximum(1.0, np.abs(self.objective)))

    @property
    def certified(self) -> bool:
        """True when every problem of the batch has a certified solution."""
        return bool(np.all(self.status != STATUS_FAILED))

    @property
    def convex(self) -> NDArray[np.bool_]:
        """Per problem: whether ``H`` was positive definite (the convex path)."""
        return (self.path != PATH_ENUMERATION) & (self.path != PATH_BNB)


def kkt_residual(H: F64, f: F64, lb: F64, ub: F64, u: F64) -> F64:
    """Relative KKT residual of ``u`` for the box QP, shape (...).

    With ``g = H u + f`` the residual is the largest of: the bound violation
    ``max(lb - u, u - ub, 0)``; ``|g_i|`` for ``lb_i < u_i < ub_i``; ``max(-g_i, 0)`` at a
    lower bound; ``max(g_i, 0)`` at an upper bound; divided by
    ``1 + max|f| + max|H u|``. (Variables with ``lb_i = ub_i`` contribute only bound violation.)
    For a convex problem a residual of 0 certifies the global minimiser; for a non-convex
    one it certifies a KKT point.
    """
    Hu = np.einsum("...ij,...j->...i", H, u)
    g = Hu + f
    at_lb = u <= lb
    at_ub = u >= ub
    r = np.where(
        at_lb & at_ub, 0.0, np.where(at_lb, np.maximum(-g, 0.0), np.where(at_ub, np.maximum(g, 0.0), np.abs(g)))
    )
    viol = np.maximum(np.maximum(lb - u, u - ub), 0.0)
    res = np.max(np.maximum(r, viol), axis=-1, initial=0.0)
    scale = 1.0 + np.max(np.abs(f), axis=-1, initial=0.0) + np.max(np.abs(Hu), axis=-1, initial=0.0)
    return res / scale


def _flat(a: F64, shape: tuple[int, ...], ntail: int) -> F64:
    """``a`` broadcast to ``shape``, flattened over the batch (the leading dims before the last ``ntail``).

    No broadcast (hence no read-only view, which the compiled path would copy) when ``a`` already has ``shape``.
    """
    full = a if a.shape == shape else np.broadcast_to(a, shape)
    return full.reshape(-1, *shape[len(shape) - ntail :])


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


def _check_states(ws: F64) -> None:
    """Refuse an active set with entries other than -1 (at the lower bound), 0 (free) and +1 (at the upper)."""
    bad = ~np.isin(ws, (-1.0, 0.0, 1.0))
    if np.any(bad):
        i = tuple(int(j) for j in np.argwhere(bad)[0])
        raise OutOfRangeError(
            f"warm_start: expected entries -1 (lower bound), 0 (free) or +1 (upper bound), found {ws[i]:g} at index {i}"
        )


def _warm_states(warm_start: ArrayLike, batch: tuple[int, ...], k: int, *, check_values: bool) -> NDArray[np.int8]:
    """``warm_start`` as int8 states (-1, 0, +1) of the flat batch (nb, k), a C-contiguous copy."""
    ws = v.array("warm_start", warm_start, (None,))
    if ws.shape[-1:] != (k,):
        raise ShapeError(f"warm_start: expected shape (..., {k}), found {ws.shape}")
    if check_values:
        _check_states(ws)
    _batch_shape({"warm_start": ws.shape[:-1], "H, f, lb, ub": batch})
    flat = np.broadcast_to(np.sign(ws).astype(np.int8), (*batch, k)).reshape(-1, k)  # sign: unchecked input too
    return np.array(flat, order="C")


def _objective(H: F64, f: F64, u: F64) -> F64:
    return 0.5 * np.einsum("...i,...ij,...j->...", u, H, u) + np.einsum("...i,...i->...", f, u)


def _solve_face(H: F64, f: F64, lb: F64, ub: F64, state: NDArray[np.int8]) -> F64:
    """Minimise over the face given by ``state`` (free variables solved, the rest at their bound)."""
    free = state == 0
    vfix = np.where(state < 0, lb, np.where(state > 0, ub, 0.0))
    k = H.shape[-1]
    eye = np.eye(k, dtype=bool)
    both = free[..., :, None] & free[..., None, :]
    M = np.where(both, H, np.where(eye & ~free[..., :, None], 1.0, 0.0))
    rhs = np.where(free, -f - np.einsum("...ij,...j->...i", H, vfix), vfix)
    u = np.linalg.solve(M, rhs[..., None])[..., 0]
    # one step of iterative refinement
    r = rhs - np.einsum("...ij,...j->...i", M, u)
    u = u + np.linalg.solve(M, r[..., None])[..., 0]
    return np.where(free, u, vfix)


def _classify(H: F64, f: F64, lb: F64, ub: F64, u: F64) -> NDArray[np.int8]:
    """The semismooth-Newton active-set guess from ``u``: ``w = u - g / diag(H)``."""
    g = np.einsum("...ij,...j->...i", H, u) + f
    w = u - g / np.diagonal(H, axis1=-2, axis2=-1)
    return np.where(w < lb, -1, np.where(w > ub, 1, 0)).astype(np.int8)


def _pdas(
    H: F64, f: F64, lb: F64, ub: F64, state0: NDArray[np.int8], max_iter: int
) -> tuple[F64, NDArray[np.int8], NDArray[np.int32], NDArray[np.bool_]]:
    """Batched primal-dual active-set iteration (Hintermueller, Ito and Kunisch's semismooth Newton).

    Returns ``u, state, iterations, converged`` (flat batch).
    """
    nb, k = f.shape
    state = state0.copy()
    u = np.zeros((nb, k))
    iters = np.zeros(nb, dtype=np.int32)
    conv = np.zeros(nb, dtype=bool)
    todo = np.arange(nb)
    for _ in range(max_iter):
        if todo.size == 0:
            break
        us = _solve_face(H[todo], f[todo], lb[todo], ub[todo], state[todo])
        new = _classify(H[todo], f[todo], lb[todo], ub[todo], us)
        u[todo] = us
        iters[todo] += 1
        same = np.all(new == state[todo], axis=-1)
        conv[todo[same]] = True
        state[todo] = new
        todo = todo[~same]
    return u, state, iters, conv


def _active_set_single(H: F64, f: F64, lb: F64, ub: F64, u0: F64, max_iter: int) -> tuple[F64, int]:
    """Primal (feasible) active-set method for one strictly convex box QP, Bland's rule on release."""
    k = f.shape[0]
    u = np.clip(u0, lb, ub)
    state = np.where(u <= lb, -1, np.where(u >= ub, 1, 0)).astype(np.int8)
    it = 0
    for it in range(1, max_iter + 1):
        target = _solve_face(H, f, lb, ub, state)
        p = target - u
        free = state == 0
        if np.max(np.abs(p), initial=0.0) <= 1e-15 * (1.0 + np.max(np.abs(u), initial=0.0)):
            g = H @ u + f
            mult = np.where(state < 0, g, np.where(state > 0, -g, 0.0))
            neg = np.flatnonzero((mult < 0.0) & (lb < ub))
            if neg.size == 0:
                return u, it
            state[neg[0]] = 0  # Bland: release the lowest index with a wrong-signed multiplier
            continue
        steps = np.full(k, np.inf)
        dn = free & (p < 0)
        up = free & (p > 0)
        steps[dn] = (lb[dn] - u[dn]) / p[dn]
        steps[up] = (ub[up] - u[up]) / p[up]
        j = int(np.argmin(steps))
        alpha = min(1.0, float(steps[j]))
        u = u + alpha * p
        if alpha < 1.0:
            if p[j] < 0:
                u[j] = lb[j]
                state[j] = -1
            else:
                u[j] = ub[j]
                state[j] = 1
        else:
            u = target
    return u, it


_FACE_CACHE: dict[int, list[tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]]] = {}


def _face_groups(k: int) -> list[tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]]:
    """For every free set F: (free indices, fixed indices, all 0/1 bound choices of the fixed ones)."""
    if k not in _FACE_CACHE:
        groups = []
        for mask in itertools.product((False, True), repeat=k):
            free = np.flatnonzero(mask)
            fixed = np.flatnonzero(~np.array(mask, dtype=bool))
            choices = list(itertools.product((0.0, 1.0), repeat=fixed.size))
            combos = np.array(choices, dtype=float).reshape(len(choices), fixed.size)
            groups.append((free, fixed, combos))
        _FACE_CACHE[k] = groups
    return _FACE_CACHE[k]


def _enumerate(H: F64, f: F64, lb: F64, ub: F64, pd_tol: float, feas_tol: float) -> F64:
    """Exact global minimiser over the box by enumerating its faces (flat batch)."""
    nb, k = f.shape
    best_u = np.empty((nb, k))
    best_J = np.full(nb, np.inf)
    hscale = np.maximum(1.0, np.max(np.abs(H), axis=(-1, -2)))
    for free, fixed, combos in _face_groups(k):
        nc = combos.shape[0]
        # fixed values for every combo: (nb, nc, |A|)
        # pick the bounds themselves: lb + 1 * (ub - lb) can miss ub by an ulp, which kkt_residual
        # then reads as a free variable with a nonzero gradient
        uA = np.where(combos[None, :, :] > 0.5, ub[:, None, fixed], lb[:, None, fixed])
        cand = np.zeros((nb, nc, k))
        cand[:, :, fixed] = uA
        valid = np.ones((nb, nc), dtype=bool)
        if free.size:
            HFF = H[:, free[:, None], free[None, :]]
            lam = np.linalg.eigvalsh(HFF)
            pd = lam[:, 0] > pd_tol * hscale
            if not np.any(pd):
                continue
            idx = np.flatnonzero(pd)
            HFA = H[idx][:, free[:, None], fixed[None, :]]
            rhs = -(f[idx][:, None, free] + np.einsum("bij,bcj->bci", HFA, uA[idx]))
            uF = np.linalg.solve(HFF[idx][:, None, :, :], rhs[..., None])[..., 0]
            lo = lb[idx][:, None, free]
            hi = ub[idx][:, None, free]
            tol = feas_tol * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
            ok = np.all((uF >= lo - tol) & (uF <= hi + tol), axis=-1)
            full = np.zeros((nb, nc), dtype=bool)
            full[idx] = ok
            valid = full
            # advanced indices (idx, free) around a slice: the target has shape (|idx|, |F|, nc)
            cand[idx[:, None], :, free[None, :]] = np.clip(uF, lo, hi).transpose(0, 2, 1)
        J = 0.5 * np.einsum("bci,bij,bcj->bc", cand, H, cand) + np.einsum("bci,bi->bc", cand, f)
        J = np.where(valid, J, np.inf)
        j = np.argmin(J, axis=1)
        Jb = J[np.arange(nb), j]
        better = Jb < best_J
        best_J = np.where(better, Jb, best_J)
        best_u[better] = cand[np.flatnonzero(better), j[better]]
    return best_u


def _state_from_u(u: F64, lb: F64, ub: F64) -> NDArray[np.int8]:
    return np.where(u <= lb, -1, np.where(u >= ub, 1, 0)).astype(np.int8)


def solve_box_qp(
    H: ArrayLike,
    f: ArrayLike,
    lb: ArrayLike,
    ub: ArrayLike,
    *,
    nonconvex: Literal["global", "raise"] = "global",
    method: Literal["auto", "enumerate", "bnb"] = "auto",
    warm_start: ArrayLike | None = None,
    tol: float = 1e-10,
    pd_tol: float = 1e-12,
    max_iter: int | None = None,
    max_enum_size: int = 12,
    gap_tol: float = C.BNB_GAP_TOL,
    node_limit: int = C.BNB_NODE_LIMIT,
    on_failure: Literal["raise", "flag"] = "raise",
    validate: bool = True,
    backend: Literal["auto", "numba", "numpy"] = "auto",
    compute_lambda_min: bool = True,
    threads: int | None = None,
) -> BoxQPSolution:
    """Solve a batch of box-constrained QPs ``min 1/2 u'Hu + f'u  s.t.  lb <= u <= ub``.

    Parameters
    ----------
    H : array_like, shape (..., k, k)
        Symmetric Hessians (any inertia).
    f : array_like, shape (..., k)
        Linear terms.
    lb, ub : array_like, shape (..., k)
        Bounds, ``lb <= ub``; infinite bounds are allowed on convex problems only.
    nonconvex : {"global", "raise"}
        What to do with a problem whose ``H`` is not positive definite: its global minimiser
        (default; face enumeration up to ``max_enum_size`` variables, branch and bound above), or
        raise :class:`NonConvexError`.
    method : {"auto", "enumerate", "bnb"}
        ``"enumerate"`` solves every problem by face enumeration (a brute-force reference);
        ``"bnb"`` solves every non-convex problem by branch and bound, whatever its size. Either
        with ``nonconvex="raise"`` is refused (:class:`OutOfRangeError`): they contradict.
    warm_start : array_like of int, shape (..., k), optional
        Active set to start from (-1 lower, 0 free, +1 upper), e.g. ``previous.active``.
    tol : float
        Certification threshold on the relative KKT residual (:func:`kkt_residual`).
    pd_tol : float
        ``H`` counts as positive definite when ``lambda_min > pd_tol * max(1, |lambda|_max)``.
    max_iter : int, optional
        Iterations of the batched active-set path before the fallback (default ``max(10, 2 k)``).
    max_enum_size : int
        Largest ``k`` for face enumeration (``3^k`` faces), at most 16; non-convex problems with more
        variables go to branch and bound.
    gap_tol : float
        Branch and bound stops, proved, when ``objective - lower_bound <= gap_tol * max(1, |objective|)``.
    node_limit : int
        Branch and bound stops after this many nodes per problem, returning the best point found with
        status :data:`STATUS_GAP` and its lower bound (``gap_tol`` not reached).
    on_failure : {"raise", "flag"}
        Raise :class:`UncertifiedSolutionError` if any solution fails certification (default),
        or return it with ``status == STATUS_FAILED``.
    validate : bool
        Check the inputs (shapes, finiteness, symmetry, ``lb <= ub``).
    backend : {"auto", "numba", "numpy"}
        The compiled kernel or the numpy reference path; ``"auto"`` takes the compiled kernel
        for batches of 20,000 problems or more when numba is importable and every bound is
        finite (its first compilation takes seconds; it is cached on disk afterwards). Both take
        the same decisions and agree to rounding; the compiled kernel solves the small systems
        by Cholesky and finds ``lambda_min`` in closed form (k <= 3) or by Jacobi rotations.
    compute_lambda_min : bool
        Compiled backend only: with ``False`` convexity is decided by a Cholesky factorisation
        (pivots > ``pd_tol * max(1, max|H|)``) and ``lambda_min`` is returned as NaN, which is faster
        for large ``k``.
    threads : int, optional
        Threads of the compiled backend (default: the usable cores).

    Returns
    -------
    BoxQPSolution
    """
    if nonconvex not in ("global", "raise"):
        raise OutOfRangeError(f"nonconvex: expected 'global' or 'raise', found {nonconvex!r}")
    if method not in ("auto", "enumerate", "bnb"):
        raise OutOfRangeError(f"method: expected 'auto', 'enumerate' or 'bnb', found {method!r}")
    if nonconvex == "raise" and method != "auto":
        raise OutOfRangeError(
            f"nonconvex, method: expected method='auto' with nonconvex='raise' (method={method!r} asks for "
            "non-convex problems to be solved, nonconvex='raise' for them to raise), found both"
        )
    node_limit = v.integer("node_limit", node_limit, low=1)
    gap_tol = v.scalar("gap_tol", gap_tol, low=0.0)
    if on_failure not in ("raise", "flag"):
        raise OutOfRangeError(f"on_failure: expected 'raise' or 'flag', found {on_failure!r}")
    if threads is not None:
        threads = v.integer("threads", threads, low=1)
    if max_iter is not None:
        max_iter = v.integer("max_iter", max_iter, low=1)
    if validate:
        tol = v.scalar("tol", tol, low=0.0, low_open=True)
        pd_tol = v.scalar("pd_tol", pd_tol, low=0.0)
        max_enum_size = v.integer("max_enum_size", max_enum_size, low=1, high=MAX_ENUM_SIZE_LIMIT)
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
        _batch_shape({"H": Ha.shape[:-2], "f": fa.shape[:-1], "lb": lba.shape[:-1], "ub": uba.shape[:-1]})
        for name, arr in (("lb", lba), ("ub", uba)):
            if np.any(np.isnan(arr)):
                raise OutOfRangeError(f"{name}: expected numbers or +-inf, found NaN")
        if np.any(lba > uba):
            i = np.argwhere(lba > uba)[0]
            raise OutOfRangeError(
                f"lb, ub: expected lb <= ub, found lb = {lba[tuple(i)]:g} > ub = {uba[tuple(i)]:g} at index {tuple(int(j) for j in i)}"
            )
        if np.any(lba == np.inf) or np.any(uba == -np.inf):
            raise OutOfRangeError("lb, ub: expected lb < +inf and ub > -inf, found an empty box")
    else:
        Ha = np.asarray(H, dtype=float)
        fa = np.asarray(f, dtype=float)
        lba = np.asarray(lb, dtype=float)
        uba = np.asarray(ub, dtype=float)
        k = Ha.shape[-1]
    if max_iter is None:
        max_iter = max(10, 2 * k)
    batch = _batch_shape({"H": Ha.shape[:-2], "f": fa.shape[:-1], "lb": lba.shape[:-1], "ub": uba.shape[:-1]})
    warm = None if warm_start is None else _warm_states(warm_start, batch, k, check_values=validate)
    Hf = _flat(Ha, (*batch, k, k), 2)
    ff = _flat(fa, (*batch, k), 1)
    lbf = _flat(lba, (*batch, k), 1)
    ubf = _flat(uba, (*batch, k), 1)
    nb = ff.shape[0]

    from dualmpc._runtime import resolve_backend

    if (
        resolve_backend(backend, work=nb, small=20_000) == "numba"
        and nb
        and k
        and np.all(np.isfinite(lbf))
        and np.all(np.isfinite(ubf))
    ):
        return _solve_numba(
            Hf, ff, lbf, ubf, batch, k, warm=warm, tol=tol, pd_tol=pd_tol, max_iter=max_iter,
            max_enum_size=max_enum_size, nonconvex=nonconvex, method=method, on_failure=on_failure,
            compute_lambda_min=compute_lambda_min, threads=threads, gap_tol=gap_tol, node_limit=node_limit,
        )  # fmt: skip

    lam = np.linalg.eigvalsh(Hf) if nb else np.zeros((0, k))
    lam_min = lam[:, 0] if k else np.zeros(nb)
    lam_scale = np.maximum(1.0, np.max(np.abs(lam), axis=-1, initial=0.0))
    convex = lam_min > pd_tol * lam_scale
    use_bnb = np.zeros(nb, dtype=bool)
    if method == "enumerate":
        use_enum = np.ones(nb, dtype=bool)
    elif method == "bnb" or k > max_enum_size:
        use_enum = np.zeros(nb, dtype=bool)
        use_bnb = ~convex
    else:
        use_enum = ~convex
    if np.any(~convex) and method == "auto":
        if nonconvex == "raise":
            i = int(np.flatnonzero(~convex)[0])
            raise NonConvexError(
                f"H: expected a positive definite Hessian (nonconvex='raise'), found lambda_min = {lam_min[i]:.6g} "
                f"for problem {np.unravel_index(i, batch) if batch else ()}"
            )
    if np.any(use_enum) and k > max_enum_size:
        raise ProblemTooLargeError(
            f"H: expected at most max_enum_size = {max_enum_size} variables for face enumeration "
            f"(method='enumerate', 3^k faces), found k = {k}; method='auto' or 'bnb' solves it by branch and bound"
        )
    if np.any(use_enum | use_bnb):
        glob = use_enum | use_bnb
        if np.any(~np.isfinite(lbf[glob])) or np.any(~np.isfinite(ubf[glob])):
            raise NonConvexError(
                "lb, ub: expected finite bounds for a non-convex QP (it may be unbounded), found +-inf"
            )

    u = np.zeros((nb, k))
    path = np.zeros(nb, dtype=np.int8)
    iters = np.zeros(nb, dtype=np.int32)
    status = np.full(nb, STATUS_FAILED, dtype=np.int8)
    feas_tol = 1e-9

    lower = np.full(nb, np.nan)
    nodes = np.zeros(nb, dtype=np.int64)
    cidx = np.flatnonzero(~use_enum & ~use_bnb)
    if cidx.size:
        if warm is not None:
            state0 = warm[cidx]
        else:
            state0 = np.zeros((cidx.size, k), dtype=np.int8)
        Hc, fc, lc, uc = Hf[cidx], ff[cidx], lbf[cidx], ubf[cidx]
        uc_sol, _, it, conv = _pdas(Hc, fc, lc, uc, state0, max_iter)
        res = kkt_residual(Hc, fc, lc, uc, uc_sol)
        ok = conv & (res <= tol)
        u[cidx] = uc_sol
        iters[cidx] = it
        path[cidx] = PATH_ACTIVE_SET
        status[cidx[ok]] = STATUS_OPTIMAL
        for j in np.flatnonzero(~ok):
            i = cidx[j]
            ui, itf = _active_set_single(Hf[i], ff[i], lbf[i], ubf[i], uc_sol[j], max_iter=50 * k + 50)
            r = kkt_residual(Hf[i], ff[i], lbf[i], ubf[i], ui)
            if not r <= tol and k <= max_enum_size and np.all(np.isfinite(lbf[i])) and np.all(np.isfinite(ubf[i])):
                ue = _enumerate(Hf[i : i + 1], ff[i : i + 1], lbf[i : i + 1], ubf[i : i + 1], pd_tol, feas_tol)[0]
                re = kkt_residual(Hf[i], ff[i], lbf[i], ubf[i], ue)
                if re < r:
                    ui, r, itf = ue, re, 0
            u[i] = ui
            iters[i] += itf
            path[i] = PATH_FALLBACK
            if r <= tol:
                status[i] = STATUS_OPTIMAL

    eidx = np.flatnonzero(use_enum)
    if eidx.size:
        # chunk so that the candidate arrays stay within a few million numbers
        per = max(1, int(4_000_000 // (max(1, 2**k) * max(1, k))))
        for s in range(0, eidx.size, per):
            sl = eidx[s : s + per]
            u[sl] = _enumerate(Hf[sl], ff[sl], lbf[sl], ubf[sl], pd_tol, feas_tol)
        path[eidx] = PATH_ENUMERATION
        res_e = kkt_residual(Hf[eidx], ff[eidx], lbf[eidx], ubf[eidx], u[eidx])
        # a global minimiser is a KKT point; certify it as such, to the same tol as the convex path
        good = res_e <= tol
        status[eidx[good]] = np.where(convex[eidx[good]], STATUS_OPTIMAL, STATUS_GLOBAL)

    _branch_and_bound(
        Hf, ff, lbf, ubf, np.flatnonzero(use_bnb), u, status, path, lower, nodes, gap_tol, node_limit, pd_tol, tol
    )
    kkt = kkt_residual(Hf, ff, lbf, ubf, u)
    lam_f = np.asarray(lam_min, dtype=np.float64)
    return _finish(
        Hf, ff, u, status, path, kkt, lam_f, iters, _state_from_u(u, lbf, ubf), batch, tol, on_failure,
        lower=lower, nodes=nodes,
    )  # fmt: skip


def _branch_and_bound(
    H: F64,
    f: F64,
    lb: F64,
    ub: F64,
    idx: NDArray[np.intp],
    u: F64,
    status: NDArray[np.int8],
    path: NDArray[np.int8],
    lower: F64,
    nodes: NDArray[np.int64],
    gap_tol: float,
    node_limit: int,
    pd_tol: float,
    tol: float,
) -> None:
    """Solve problems ``idx`` of a flat batch by the compiled branch and bound, writing their outputs.

    The status is the search's (global, or gap at the node limit) when its point passes the KKT certificate, else
    failed. Both backends run this one implementation (:func:`dualmpc._numba.bnb.bnb_solve`).
    """
    if not idx.size:
        return
    from dualmpc._numba import bnb as BK

    info = np.empty(BK.N_INFO)
    ui = np.empty(H.shape[-1])
    for i in idx:
        Hi, fi, li, bi = (np.ascontiguousarray(a[i], dtype=np.float64) for a in (H, f, lb, ub))
        sta = int(BK.bnb_solve(Hi, fi, li, bi, float(gap_tol), int(node_limit), float(pd_tol), float(tol), ui, info))
        u[i] = ui
        r = float(kkt_residual(Hi, fi, li, bi, ui))
        status[i] = sta if (r <= tol and sta != STATUS_FAILED) else STATUS_FAILED
        path[i] = PATH_BNB
        lower[i] = info[BK.B_LOWER]
        nodes[i] = int(info[BK.B_NODES])


def _solve_numba(
    Hf: F64,
    ff: F64,
    lbf: F64,
    ubf: F64,
    batch: tuple[int, ...],
    k: int,
    *,
    warm: NDArray[np.int8] | None,
    tol: float,
    pd_tol: float,
    max_iter: int | None,
    max_enum_size: int,
    nonconvex: str,
    method: str,
    on_failure: str,
    compute_lambda_min: bool,
    threads: int | None,
    gap_tol: float,
    node_limit: int,
) -> BoxQPSolution:
    """The compiled path of :func:`solve_box_qp` (flat batch in, shaped solution out).

    The kernel (:func:`dualmpc._numba.boxqp.boxqp_range`) writes every output, objective and active set included,
    into the arrays allocated here, one block of problems per call, and returns what occurred in its block, so
    nothing is sliced, copied or scanned here afterwards.
    """
    from dualmpc._numba import boxqp as FK
    from dualmpc._runtime import default_threads, run_split

    nb = ff.shape[0]
    use_warm = warm is not None
    if warm is None:
        warm = np.zeros((1, k), dtype=np.int8)  # not read
    if method == "enumerate" and k > max_enum_size:  # as the numpy path: never enumerate beyond the limit
        raise ProblemTooLargeError(
            f"H: expected at most max_enum_size = {max_enum_size} variables for face enumeration "
            f"(method='enumerate', 3^k faces), found k = {k}; method='auto' or 'bnb' solves it by branch and bound"
        )
    # branch and bound: the kernel flags the non-convex problems (as too large for its enumeration), solved below
    enum_limit = 0 if method == "bnb" else max_enum_size
    # writeable C-contiguous float64 (read-only broadcast views would compile a second signature)
    Hc, fc, lc, uc = (np.require(a, dtype=np.float64, requirements=("C", "W", "A")) for a in (Hf, ff, lbf, ubf))
    u = np.empty((nb, k))
    objective = np.empty(nb)
    status = np.empty(nb, dtype=np.int8)
    path = np.empty(nb, dtype=np.int8)
    kkt = np.empty(nb)
    lam = np.empty(nb)
    iters = np.empty(nb, dtype=np.int32)
    code = np.empty(nb, dtype=np.int8)
    active = np.empty((nb, k), dtype=np.int8)
    mi = max(10, 2 * k) if max_iter is None else int(max_iter)
    force_enum = method == "enumerate"
    want_lam = bool(compute_lambda_min) or force_enum
    flags: list[int] = []
    kernel = FK.boxqp_range

    def work(a: int, b: int) -> None:
        flags.append(
            kernel(
                Hc, fc, lc, uc, warm, use_warm, a, b, pd_tol, tol, mi, enum_limit, want_lam,
                nonconvex == "raise", force_enum, u, objective, status, path, kkt, lam, iters, code, active,
            )
        )  # fmt: skip

    nthreads = default_threads() if threads is None else threads
    run_split(work, nb, nthreads, block=_block_size(nb, nthreads, k))
    seen = 0
    for fl in flags:
        seen |= fl
    if seen & C.FLAG_NONCONVEX:
        i = int(np.flatnonzero(code == C.ERR_NONCONVEX)[0])
        lam_i = lam[i]
        if np.isnan(lam_i):  # convexity was decided by Cholesky: the eigenvalue for the message
            lam_i = float(np.linalg.eigvalsh(Hc[i])[0]) if np.all(np.isfinite(Hc[i])) else np.nan
        raise NonConvexError(
            f"H: expected a positive definite Hessian (nonconvex='raise'), found lambda_min = {lam_i:.6g} "
            f"for problem {np.unravel_index(i, batch) if batch else ()}"
        )
    lower = nodes = None
    if seen & C.FLAG_TOO_LARGE:
        lower = np.full(nb, np.nan)
        nodes = np.zeros(nb, dtype=np.int64)
        big = np.flatnonzero(code == C.ERR_TOO_LARGE)
        _branch_and_bound(Hc, fc, lc, uc, big, u, status, path, lower, nodes, gap_tol, node_limit, pd_tol, tol)
        kkt[big] = kkt_residual(Hc[big], fc[big], lc[big], uc[big], u[big])
        objective[big] = _objective(Hc[big], fc[big], u[big])
        active[big] = _state_from_u(u[big], lc[big], uc[big])
        code[big] = C.ERR_NONE
    return _finish(
        Hc, fc, u, status, path, kkt, lam, iters, active, batch, tol, on_failure, objective=objective,
        any_failed=None if lower is not None else bool(seen & C.FLAG_FAILED), lower=lower, nodes=nodes,
    )  # fmt: skip


def _block_size(nb: int, threads: int, k: int) -> int:
    """Problems per kernel call of :func:`_solve_numba`.

    At least ~2 ms of solves per block (a QP takes roughly 0.02 k^2 us on one core), since each block costs some
    40 us of dispatch and thread hand-off and a thread pool ~0.3 ms to start (a batch of one block runs without
    one: on a shared 2-core machine a second thread did not pay for itself below that), and about four blocks per
    thread, to balance the load. The results do not depend on it.
    """
    per_thread = -(-nb // max(1, 4 * threads))
    floor = max(16, 100_000 // max(1, k * k))
    return max(floor, min(per_thread, 65_536))


def _finish(
    H: F64,
    f: F64,
    u: F64,
    status: NDArray[np.int8],
    path: NDArray[np.int8],
    kkt: F64,
    lam: F64,
    iters: NDArray[np.int32],
    active: NDArray[np.int8],
    batch: tuple[int, ...],
    tol: float,
    on_failure: str,
    *,
    objective: F64 | None = None,
    any_failed: bool | None = None,
    lower: F64 | None = None,
    nodes: NDArray[np.int64] | None = None,
) -> BoxQPSolution:
    """Raise for an uncertified solution (unless ``on_failure="flag"``), else shape the flat results.

    ``objective`` and ``any_failed`` (whether some status is failed), when the caller has them, are not recomputed.
    ``lower`` holds the branch and bound's bounds (NaN elsewhere: there the bound is the objective) and ``nodes``
    its node counts.
    """
    k = u.shape[-1]
    if any_failed is None:
        any_failed = bool(np.any(status == STATUS_FAILED))
    if on_failure == "raise" and any_failed:
        i = int(np.flatnonzero(status == STATUS_FAILED)[0])
        raise UncertifiedSolutionError(
            f"solve_box_qp: expected a certified solution (relative KKT residual <= {tol:g}), "
            f"found residual {kkt[i]:.3g} for problem {np.unravel_index(i, batch) if batch else ()} "
            f"(lambda_min(H) = {lam[i]:.3g}, path {PATH_NAMES[int(path[i])]})"
        )
    obj = _objective(H, f, u) if objective is None else objective
    bound = obj.copy() if lower is None else np.where(np.isnan(lower), obj, np.minimum(lower, obj))
    bound[status == STATUS_FAILED] = np.nan
    return BoxQPSolution(
        u=u.reshape(*batch, k),
        objective=obj.reshape(batch),
        status=status.reshape(batch),
        path=path.reshape(batch),
        kkt=kkt.reshape(batch),
        lambda_min=np.asarray(lam, dtype=np.float64).reshape(batch),
        iterations=iters.reshape(batch),
        active=active.reshape(*batch, k),
        lower_bound=bound.reshape(batch),
        nodes=(np.zeros(obj.shape, dtype=np.int64) if nodes is None else nodes).reshape(batch),
    )


# ----------------------------------------------------------------------------------------------------------------------
# one problem per call


_SINGLE_SIGNATURE = "(float64[:, ::1], float64[::1], float64[::1], float64[::1], float64[::1], float64[::1])"
_SINGLE_KERNEL: list[Any] = []


def _single_kernel() -> Any:
    """:func:`dualmpc._numba.boxqp.boxqp_single` for C-contiguous float64 arrays, compiled (or loaded) once.

    Compiling further signatures is then disabled, so numba's dispatch, which types every argument anyway, is the
    dtype / ndim / layout check of :meth:`BoxQPWorkspace.solve`: any other argument type raises ``TypeError``
    (turned into one of our exceptions there) instead of compiling a new specialization.
    """
    if not _SINGLE_KERNEL:
        from dualmpc._numba import boxqp as FK

        fn = FK.boxqp_single
        fn.compile(_SINGLE_SIGNATURE)
        fn.disable_compile()
        _SINGLE_KERNEL.append(fn)
    return _SINGLE_KERNEL[0]


class BoxQPWorkspace:
    """Solve one box QP ``min 1/2 u'Hu + f'u  s.t.  lb <= u <= ub`` per call, with everything preallocated.

    The single-problem entry point, for a caller that solves one QP at a time in its own loop (e.g. inside a
    controller). It runs the compiled algorithm of :func:`solve_box_qp` (the same kernel code: primal-dual
    active set, the primal active-set fallback, face enumeration for non-convex problems up to
    ``max_enum_size`` variables, the same certificate ``kkt_residual <= tol`` and the same status and path codes),
    so its solutions equal ``solve_box_qp(..., backend="numba")``'s bit for bit and the numpy path's to rounding.
    What it leaves out is the per-call work of :func:`solve_box_qp`: broadcasting, batch reshapes, validation,
    the result object and numba's dispatch of a dozen arguments. Scratch space is allocated once here.

    Parameters
    ----------
    k : int
        Number of variables (>= 1).
    nonconvex : {"global", "raise"}
        A problem whose ``H`` is not positive definite: its exact global minimiser by face enumeration
        (default), or :class:`NonConvexError`.
    tol : float
        Certification threshold on the relative KKT residual (:func:`kkt_residual`).
    pd_tol : float
        Convexity threshold, as in :func:`solve_box_qp`.
    max_iter : int, optional
        Primal-dual active-set iterations before the fallback (default ``max(10, 2 k)``).
    max_enum_size : int
        Largest ``k`` for face enumeration (``3^k`` faces), at most 16; a larger non-convex problem raises
        :class:`ProblemTooLargeError`.
    on_failure : {"raise", "flag"}
        Raise :class:`UncertifiedSolutionError` when a solution fails its certificate (default), or return it
        with :attr:`status` ``== STATUS_FAILED``.
    compute_lambda_min : bool
        Decide convexity from the eigenvalues of ``H`` and report :attr:`lambda_min` (as the default of
        :func:`solve_box_qp`), or, by default here, by a Cholesky factorisation (pivots
        ``> pd_tol * max(1, max|H|)``, as ``solve_box_qp(..., compute_lambda_min=False)``) with
        :attr:`lambda_min` NaN. The eigenvalues are closed-form for ``k <= 3`` and Jacobi rotations above, which
        at ``k = 12`` cost several times the solve itself.
    check : bool
        Validate every call's arguments in Python as :func:`solve_box_qp` does: array_likes converted, and ``H``
        symmetric (then symmetrised) besides the checks that are always made (see Notes); off by default (it
        costs ~40 us per call).

    Notes
    -----
    What :meth:`solve` checks without ``check``:

    * that ``H``, ``f``, ``lb``, ``ub`` are numpy arrays of dtype float64 with shapes exactly ``(k, k)``,
      ``(k,)``, ``(k,)``, ``(k,)``, and ``out`` likewise ``(k,)`` float64 (:class:`InvalidTypeError` or
      :class:`ShapeError` naming the argument otherwise; no batch dimensions, no lists). This costs nothing on
      the fast path: numba types the arguments to dispatch anyway, and the kernel compares the sizes;
    * in the kernel, while reading the data (about ``k^2`` comparisons): ``H`` and ``f`` finite, bounds not NaN,
      ``lb <= ub``, no empty box (:class:`NonFiniteError` or :class:`OutOfRangeError`, the messages of
      :func:`solve_box_qp`). Without it NaN data could pass the KKT certificate.

    Arrays that are not C-contiguous or not writeable (transposed or ``broadcast_to`` views, read-only buffers)
    are accepted but copied, which costs about 0.1 ms per call (numba's dispatch error comes first).
    Not checked: symmetry of ``H`` (the kernel reads both triangles, so a non-symmetric ``H`` is solved as the
    operator it is, not as its symmetric part) and that ``out`` does not overlap an input.
    Infinite bounds are allowed on convex problems, as in :func:`solve_box_qp`.

    A workspace holds the state of its last solve, so one workspace serves one thread at a time.

    Examples
    --------
    >>> ws = BoxQPWorkspace(3)
    >>> u = np.empty(3)
    >>> H, f = np.diag([2.0, 2.0, 2.0]), np.array([-4.0, 0.0, 1.0])
    >>> ws.solve(H, f, -np.ones(3), np.ones(3), out=u)
    array([ 1. ,  0. , -0.5])
    >>> ws.status == STATUS_OPTIMAL, ws.iterations
    (True, 2)
    """

    __slots__ = (
        "_active", "_bnb", "_check", "_k", "_kernel", "_lower", "_nodes", "_nonconvex", "_on_failure", "_tol", "_work",
    )  # fmt: skip

    def __init__(
        self,
        k: int,
        *,
        nonconvex: Literal["global", "raise"] = "global",
        tol: float = 1e-10,
        pd_tol: float = 1e-12,
        max_iter: int | None = None,
        max_enum_size: int = 12,
        on_failure: Literal["raise", "flag"] = "raise",
        compute_lambda_min: bool = False,
        check: bool = False,
        gap_tol: float = C.BNB_GAP_TOL,
        node_limit: int = C.BNB_NODE_LIMIT,
    ) -> None:
        from dualmpc._numba import boxqp as FK

        k = v.integer("k", k, low=1)
        if nonconvex not in ("global", "raise"):
            raise OutOfRangeError(f"nonconvex: expected 'global' or 'raise', found {nonconvex!r}")
        if on_failure not in ("raise", "flag"):
            raise OutOfRangeError(f"on_failure: expected 'raise' or 'flag', found {on_failure!r}")
        for name, flag in (("compute_lambda_min", compute_lambda_min), ("check", check)):
            if not isinstance(flag, (bool, np.bool_)):
                raise InvalidTypeError(f"{name}: expected a bool, found {type(flag).__name__} {flag!r}")
        tol = v.scalar("tol", tol, low=0.0, low_open=True)
        pd_tol = v.scalar("pd_tol", pd_tol, low=0.0)
        mi = max(10, 2 * k) if max_iter is None else v.integer("max_iter", max_iter, low=1)
        max_enum_size = v.integer("max_enum_size", max_enum_size, low=1, high=MAX_ENUM_SIZE_LIMIT)
        self._bnb = (v.scalar("gap_tol", gap_tol, low=0.0), v.integer("node_limit", node_limit, low=1), pd_tol)
        self._lower = np.nan
        self._nodes = 0
        self._kernel = _single_kernel()
        self._k = k
        self._nonconvex = nonconvex
        self._on_failure = on_failure
        self._tol = tol
        self._check = bool(check)
        size, _o_int, o_byte = FK.single_layout(k)
        work = np.zeros(size)
        work[C.W_PD_TOL] = pd_tol
        work[C.W_TOL] = tol
        work[C.W_MAX_ITER] = mi
        work[C.W_MAX_ENUM] = max_enum_size
        work[C.W_WANT_LAM] = float(bool(compute_lambda_min))
        work[C.W_NONCONVEX_RAISE] = float(nonconvex == "raise")
        work[C.W_K] = k
        # before the first solve: no solution
        work[C.W_STATUS] = STATUS_FAILED
        work[C.W_PATH] = -1
        work[C.W_KKT] = work[C.W_LAM] = work[C.W_OBJECTIVE] = np.nan
        self._work = work
        self._active = work.view(np.int8)[o_byte : o_byte + k]  # the kernel's warm start and active set

    # ------------------------------------------------------------------------------------------------------------------
    def solve(
        self, H: F64, f: F64, lb: F64, ub: F64, *, out: F64 | None = None, warm_start: ArrayLike | None = None
    ) -> F64:
        """Solve one box QP; return its minimiser (``out`` when given).

        Parameters
        ----------
        H : ndarray, shape (k, k), float64
            Symmetric Hessian (any inertia; see the class notes for what is checked).
        f : ndarray, shape (k,), float64
            Linear term.
        lb, ub : ndarray, shape (k,), float64
            Bounds; infinite bounds are allowed on convex problems only.
        out : ndarray, shape (k,), float64, optional
            Where to write the minimiser (no allocation); by default a new array. Its contents are undefined
            after an exception.
        warm_start : array_like of int, shape (k,), optional
            Active set to start from (-1 lower, 0 free, +1 upper; other entries are refused), e.g. :attr:`active` of the
            previous solve: ``warm_start=ws.active`` costs nothing (the workspace's own array), another array is
            copied. Default: a cold start (every variable free), as :func:`solve_box_qp`.

        Returns
        -------
        ndarray, shape (k,)
            The minimiser; :attr:`status`, :attr:`path`, :attr:`kkt`, :attr:`objective`, :attr:`iterations`,
            :attr:`lambda_min` and :attr:`active` describe it until the next call.

        Raises
        ------
        InvalidTypeError, ShapeError
            An argument is not a float64 array of the workspace's shape.
        NonFiniteError, OutOfRangeError
            ``H`` or ``f`` not finite, a bound NaN, ``lb > ub`` or an empty box (and, with ``check=True``,
            :class:`NotSymmetricError` for a non-symmetric ``H``).
        NonConvexError
            ``H`` is not positive definite and ``nonconvex="raise"``, or it is not and a bound is infinite.
        ProblemTooLargeError
            A non-convex problem with more than ``max_enum_size`` variables.
        UncertifiedSolutionError
            The solution fails its certificate and ``on_failure="raise"``.
        """
        if out is None:
            out = np.empty(self._k)
        if warm_start is not None:
            if warm_start is not self._active:
                self._set_warm_start(warm_start)
            self._work[C.W_WARM] = 1.0  # the kernel reads and clears it
        if self._check:
            H, f, lb, ub = self._validated(H, f, lb, ub)
        try:
            code = self._kernel(H, f, lb, ub, out, self._work)
        except TypeError:  # numba found no compiled signature for these argument types
            code = self._solve_converted(H, f, lb, ub, out)
        self._nodes = 0
        self._lower = self.objective
        if code == C.ERR_TOO_LARGE:  # non-convex above the enumeration size: branch and bound
            code = self._branch_and_bound(H, f, lb, ub, out)
        if code:
            self._raise(code, H, f, lb, ub, out)
        return out

    # ------------------------------------------------------------------------------------------------------------------
    # results of the last solve
    @property
    def k(self) -> int:
        """Number of variables."""
        return self._k

    @property
    def status(self) -> int:
        """:data:`STATUS_OPTIMAL`, :data:`STATUS_GLOBAL` or :data:`STATUS_FAILED` (also before the first solve)."""
        return int(self._work[C.W_STATUS])

    @property
    def path(self) -> int:
        """Which path produced the solution (:data:`PATH_NAMES`); -1 before the first solve."""
        return int(self._work[C.W_PATH])

    @property
    def kkt(self) -> float:
        """Relative KKT residual of the solution (:func:`kkt_residual`)."""
        return float(self._work[C.W_KKT])

    @property
    def lambda_min(self) -> float:
        """Smallest eigenvalue of ``H``; NaN unless ``compute_lambda_min=True``."""
        return float(self._work[C.W_LAM])

    @property
    def iterations(self) -> int:
        """Active-set iterations (0 for enumeration)."""
        return int(self._work[C.W_ITERS])

    @property
    def objective(self) -> float:
        """``1/2 u'Hu + f'u`` at the solution."""
        return float(self._work[C.W_OBJECTIVE])

    @property
    def lower_bound(self) -> float:
        """Proved lower bound on the global minimum (:attr:`BoxQPSolution.lower_bound`)."""
        return float(self._lower)

    @property
    def nodes(self) -> int:
        """Nodes of the branch and bound (0 on the other paths)."""
        return int(self._nodes)

    @property
    def active(self) -> NDArray[np.int8]:
        """Active set of the solution, shape (k,): -1 at the lower bound, +1 at the upper, 0 free.

        The rule of :attr:`BoxQPSolution.active`. A view of the workspace, overwritten by the next solve (copy it
        to keep it); pass it back as ``warm_start`` to start the next solve from it.
        """
        return self._active

    @property
    def certified(self) -> bool:
        """Whether the last solution passed its certificate."""
        return self.status != STATUS_FAILED

    @property
    def convex(self) -> bool:
        """Whether ``H`` of the last solve counted as positive definite (the convex path)."""
        return self.path in (PATH_ACTIVE_SET, PATH_FALLBACK)

    def __repr__(self) -> str:
        return (
            f"BoxQPWorkspace(k={self._k}, nonconvex={self._nonconvex!r}, tol={self._tol:g}, "
            f"on_failure={self._on_failure!r}, check={self._check})"
        )

    def _branch_and_bound(self, H: F64, f: F64, lb: F64, ub: F64, out: F64) -> int:
        """Solve the last (non-convex) problem by branch and bound, as :func:`solve_box_qp`; return the error code."""
        gap_tol, node_limit, pd_tol = self._bnb
        Hc, fc, lc, uc = (np.ascontiguousarray(a, dtype=np.float64)[None] for a in (H, f, lb, ub))
        if not (np.all(np.isfinite(lc)) and np.all(np.isfinite(uc))):
            return C.ERR_INFINITE_BOUND
        u, status, path = np.empty((1, self._k)), np.empty(1, dtype=np.int8), np.empty(1, dtype=np.int8)
        lower, nodes = np.empty(1), np.empty(1, dtype=np.int64)
        _branch_and_bound(Hc, fc, lc, uc, np.zeros(1, dtype=np.intp), u, status, path, lower, nodes, gap_tol,
                          node_limit, pd_tol, self._tol)  # fmt: skip
        out[...] = u[0]
        w = self._work
        w[C.W_STATUS], w[C.W_PATH], w[C.W_ITERS] = status[0], path[0], 0
        w[C.W_KKT] = float(kkt_residual(Hc[0], fc[0], lc[0], uc[0], u[0]))
        w[C.W_OBJECTIVE] = float(_objective(Hc, fc, u)[0])
        self._active[:] = _state_from_u(u[0], lc[0], uc[0])
        self._lower = min(float(lower[0]), float(w[C.W_OBJECTIVE]))
        self._nodes = int(nodes[0])
        return C.ERR_UNCERTIFIED if status[0] == STATUS_FAILED else C.ERR_NONE

    # ------------------------------------------------------------------------------------------------------------------
    # slow paths: warm starts given as other arrays, validation, conversion, errors
    def _set_warm_start(self, warm_start: ArrayLike) -> None:
        ws = v.array("warm_start", warm_start, (None,), batch=False)
        if ws.shape != (self._k,):
            raise ShapeError(f"warm_start: expected shape ({self._k},), found {ws.shape}")
        _check_states(ws)
        self._active[:] = ws

    def _validated(
        self, H: ArrayLike, f: ArrayLike, lb: ArrayLike, ub: ArrayLike, *, symmetric: bool = True
    ) -> tuple[F64, F64, F64, F64]:
        """The checks of ``solve_box_qp(validate=True)``, for exactly one problem of size k."""
        k = self._k
        try:
            Ha = v.array("H", H, (k, k), batch=False)
            if symmetric:
                Ha = v.symmetric("H", Ha)
            fa = v.array("f", f, (k,), batch=False)
            lba = v.array("lb", lb, (k,), batch=False, finite=False)
            uba = v.array("ub", ub, (k,), batch=False, finite=False)
            for name, arr in (("lb", lba), ("ub", uba)):
                if np.any(np.isnan(arr)):
                    raise OutOfRangeError(f"{name}: expected numbers or +-inf, found NaN")
            if np.any(lba > uba):
                i = int(np.flatnonzero(lba > uba)[0])
                raise OutOfRangeError(
                    f"lb, ub: expected lb <= ub, found lb = {lba[i]:g} > ub = {uba[i]:g} at index {i}"
                )
            if np.any(lba == np.inf) or np.any(uba == -np.inf):
                raise OutOfRangeError("lb, ub: expected lb < +inf and ub > -inf, found an empty box")
        except Exception:
            self._work[C.W_WARM] = 0.0  # no solve: drop a pending warm start
            raise
        return Ha, fa, lba, uba

    def _solve_converted(self, H: object, f: object, lb: object, ub: object, out: object) -> int:
        """The solve after dispatch raised ``TypeError``.

        Our exception for a wrong type, dtype or number of dimensions, else (another memory layout or an
        ndarray subclass) the kernel on C-contiguous copies.
        """
        k = self._k
        args: list[F64] = []
        try:
            for name, arr in (("H", H), ("f", f), ("lb", lb), ("ub", ub), ("out", out)):
                shape = (k, k) if name == "H" else (k,)
                if not isinstance(arr, np.ndarray):
                    raise InvalidTypeError(
                        f"{name}: expected a numpy.ndarray of float64 (or check=True to convert array_likes), "
                        f"found {type(arr).__name__}"
                    )
                if arr.shape != shape:
                    raise ShapeError(f"{name}: expected shape {shape}, found {arr.shape}")
                if arr.dtype != np.float64:
                    raise InvalidTypeError(f"{name}: expected dtype float64, found {arr.dtype}")
                args.append(arr)
        except Exception:
            self._work[C.W_WARM] = 0.0  # no solve: drop a pending warm start
            raise
        Hc, fc, lbc, ubc = (np.array(a, dtype=np.float64, order="C") for a in args[:4])  # writeable copies
        u = np.empty(k)
        code = int(self._kernel(Hc, fc, lbc, ubc, u, self._work))
        args[4][...] = u
        return code

    def _raise(self, code: int, H: Any, f: Any, lb: Any, ub: Any, out: Any) -> None:
        """Raise the exception for a nonzero kernel return code (none for a flagged uncertified solution)."""
        k = self._k
        if code == C.ERR_UNCERTIFIED:
            if self._on_failure == "flag":
                return
            raise UncertifiedSolutionError(
                f"BoxQPWorkspace.solve: expected a certified solution (relative KKT residual <= {self._tol:g}), "
                f"found residual {self.kkt:.3g} (lambda_min(H) = {self.lambda_min:.3g}, "
                f"path {PATH_NAMES[self.path]})"
            )
        if code == C.ERR_NONCONVEX:
            lam = self.lambda_min
            if np.isnan(lam):  # convexity was decided by Cholesky: the eigenvalue for the message
                lam = float(np.linalg.eigvalsh(np.asarray(H, dtype=np.float64))[0])  # finite: the kernel checked
            raise NonConvexError(
                f"H: expected a positive definite Hessian (nonconvex='raise'), found lambda_min = {lam:.6g}"
            )
        if code == C.ERR_TOO_LARGE:
            raise ProblemTooLargeError(
                f"H: expected at most max_enum_size = {int(self._work[C.W_MAX_ENUM])} variables for the exact "
                f"non-convex path (3^k faces), found k = {k}"
            )
        if code == C.ERR_INVALID:  # the kernel's checks found bad data: the message of the full validation
            self._validated(H, f, lb, ub, symmetric=False)
            raise OutOfRangeError("H, f, lb, ub: expected finite H and f and lb <= ub, found otherwise")
        if code == C.ERR_INFINITE_BOUND:
            raise NonConvexError(
                "lb, ub: expected finite bounds for a non-convex QP (it may be unbounded), found +-inf"
            )
        bad = {C.ERR_SHAPE_H: ("H", H), C.ERR_SHAPE_F: ("f", f), C.ERR_SHAPE_LB: ("lb", lb), C.ERR_SHAPE_UB: ("ub", ub)}
        name, arr = bad.get(code, ("out", out))
        shape = (k, k) if name == "H" else (k,)
        raise ShapeError(f"{name}: expected shape {shape}, found {getattr(arr, 'shape', None)}")
