"""The compiled dense QP solver with general inequalities: the algorithm of :mod:`dualmpc.qp.dense`.

``minimise 1/2 U'HU + f'U  subject to  lb <= U <= ub,  G U <= h`` by the dual active-set method of Goldfarb and
Idnani, with the decisions of the numpy reference ``dualmpc.qp.dense._gi_numpy`` (the same tests, thresholds and
order of constraints); the factorisation ``J = L^{-T} Q``, ``R`` is updated by Givens rotations here where the
reference recomputes it by LAPACK, so the two agree to rounding.

Constraint ``i`` of a problem with k variables and m rows, in the form ``n_i' U >= b_i``:
``i < k``: ``U_i >= lb_i``; ``k <= i < 2k``: ``-U_{i-k} >= -ub_{i-k}``; ``i >= 2k``: ``-g_r' U >= -h_r`` with
``r = i - 2k``. Constraints with an infinite ``b_i`` are never added.

Entry points, usable from other numba code:

* :func:`dense_single` ``(H, f, lb, ub, G, h, u, zl, zu, y, active, work) -> int``: one problem, arguments checked
  (sizes against ``work``, finiteness, ``lb <= ub``, ``h`` not NaN or -inf; ``ERR_SHAPE_*`` / ``ERR_INVALID``
  with nothing solved), then :func:`dense_core`;
* :func:`dense_core` (same arguments, nothing checked): the solver. ``H`` (k, k), ``f``, ``lb``, ``ub`` (k,),
  ``G`` (m, k) and ``h`` (m,) C-contiguous float64; outputs ``u`` (k,), ``zl``, ``zu`` (k,), ``y`` (m,) float64
  and ``active`` (k + m,) int8 (the working set as ``QPSolution.active``; read as the warm start when
  ``work[QW_WARM]`` is 1, which the call resets to 0); ``work`` float64 of length :func:`work_size` ``(k, m)``,
  prepared by :func:`init_work` (options ``QW_TOL``, ``QW_PD_TOL``, ``QW_MAX_ITER``, sizes ``QW_K``, ``QW_M``).
  Results in ``work``: ``QW_STATUS`` (STATUS_OPTIMAL, STATUS_INFEASIBLE or STATUS_FAILED), ``QW_ITERS``, ``QW_KKT``,
  ``QW_OBJECTIVE``, ``QW_FARKAS_RES``, ``QW_FARKAS_GAP``, ``QW_LAM_PIVOT``. When infeasible, ``zl``, ``zu``, ``y``
  hold the Farkas certificate and ``u`` is NaN. Returns ERR_NONE, ERR_UNCERTIFIED (status failed) or
  ERR_NONCONVEX (nothing solved). One ``work`` per thread;
* :func:`dense_ws` ``(H, f, lb, ub, G, h, buf)``: :func:`dense_single` with outputs and work in one buffer
  (:class:`dualmpc.qp.dense.QPWorkspace`'s entry point: fewer arguments, less dispatch);
* :func:`dense_range`: problems ``a0 .. a1 - 1`` of a flat batch (``dualmpc.qp.dense.solve_qp``'s threads).
"""

# mypy: allow-untyped-defs

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dualmpc._codes import (
    ERR_INVALID,
    ERR_NONCONVEX,
    ERR_NONE,
    ERR_SHAPE_F,
    ERR_SHAPE_G,
    ERR_SHAPE_H,
    ERR_SHAPE_LB,
    ERR_SHAPE_OUT,
    ERR_SHAPE_RHS,
    ERR_SHAPE_UB,
    ERR_UNCERTIFIED,
    FLAG_FAILED,
    FLAG_NONCONVEX,
    QP_DEP_TOL,
    QP_FARKAS_GAP_TOL,
    QP_VIOL_TOL,
    QW_FARKAS_GAP,
    QW_FARKAS_RES,
    QW_ITERS,
    QW_K,
    QW_KKT,
    QW_LAM_PIVOT,
    QW_M,
    QW_MAX_ITER,
    QW_OBJECTIVE,
    QW_PD_TOL,
    QW_SCRATCH,
    QW_STATUS,
    QW_TOL,
    QW_WARM,
    STATUS_FAILED,
    STATUS_INFEASIBLE,
    STATUS_OPTIMAL,
)

_STEP_TOL = 1e-12  # as dualmpc.qp.dense._STEP_TOL
_MAX_POLISH = 3  # as dualmpc.qp.dense._MAX_POLISH


@njit(cache=True, nogil=True)
def work_size(k, m):  # pragma: no cover - compiled
    """Length of the work array: header, L', J', R (k x k each), G' (k x m), 12 vectors of k, 2 of m, 2 of 2k + m."""
    return QW_SCRATCH + 3 * k * k + k * m + 12 * k + 2 * m + 2 * (2 * k + m)


@njit(cache=True, nogil=True)
def init_work(work, k, m, tol, pd_tol, max_iter):  # pragma: no cover - compiled
    """Set the options and sizes of a work array (results NaN / failed until the first solve)."""
    work[QW_TOL] = tol
    work[QW_PD_TOL] = pd_tol
    work[QW_MAX_ITER] = max_iter
    work[QW_WARM] = 0.0
    work[QW_K] = k
    work[QW_M] = m
    work[QW_STATUS] = STATUS_FAILED
    work[QW_ITERS] = 0.0
    work[QW_KKT] = np.nan
    work[QW_OBJECTIVE] = np.nan
    work[QW_FARKAS_RES] = np.nan
    work[QW_FARKAS_GAP] = np.nan
    work[QW_LAM_PIVOT] = np.nan


# ----------------------------------------------------------------------------------------------------------------------
# Performance notes. The solver is one function, :func:`_solve_block`, that loops over problems ``a0 .. a1 - 1`` of
# batch arrays and indexes them directly (``H[b, i, j]``): in numba every array argument of a call (inlined or not)
# costs an atomic reference-count increment and decrement, contended when two threads share the batch arrays, so
# nothing inside the loop over problems passes them to a function, and the iteration is written out. The scratch
# (L', J', R, G', vectors) are views of ``work`` made once per block (not per problem); they are indexed from 0,
# which matters: an index ``work[o + i]`` with a run-time offset keeps numba's negative-index wrap-around test in
# every access and the loops scalar (about 1.5x slower here). The helpers take only views of ``work`` (per thread,
# so their counting is uncontended) and serve the paths that run once or twice per problem (the warm start, the
# equality-constrained refinement and its drops). Givens rotations take ``sqrt(a^2 + b^2)`` where that cannot
# overflow or underflow (:func:`_hyp`) rather than ``math.hypot`` (a tenth of the solve): the same to rounding.
#
# fastmath is off (reproducible bits), so LLVM keeps every floating-point sum in its written order and cannot
# vectorise a dot product: a k-term dot product is a chain of k dependent additions. The loops are therefore written
# as axpy's (the outer loop over the summation index, the inner over independent results), which keeps each sum's
# order while the inner loop has no dependency chain. The basis is stored transposed, ``JT[c, :] = J[:, c]``: the
# Givens rotations and ``z = J_2 J_2' n`` then run along contiguous rows. ``GT = G'`` (copied once per solve) makes
# the products ``G x`` contiguous axpy's. The slack of the constraint chosen as violated is the one the search
# computed (the same bits as recomputing it), and the certificate reuses the search's ``G x`` of the final point.
# ----------------------------------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _hyp(a, b):  # pragma: no cover - compiled
    """``sqrt(a^2 + b^2)``: the square root of the sum where it cannot overflow or underflow, else ``math.hypot``
    (which scales, at about 10 % of the whole solve when used for every rotation)."""
    ss = a * a + b * b
    if ss > 1e-300 and ss < 1e300:
        return math.sqrt(ss)
    return math.hypot(a, b)


@njit(cache=True, nogil=True, inline="always")
def _norm(d, a, b):  # pragma: no cover - compiled
    s = 0.0
    for i in range(a, b):
        s += d[i] * d[i]
    return math.sqrt(s)


# ----------------------------------------------------------------------------------------------------------------------
# the factorisation J = L^{-T} Q, R: additions and drops by Givens rotations
@njit(cache=True, nogil=True, inline="always")
def _rot_cols(JT, k, a, b, c, s):  # pragma: no cover - compiled
    """Rotate columns a, b of J (rows a, b of JT)."""
    for i in range(k):
        ja = JT[a, i]
        jb = JT[b, i]
        JT[a, i] = c * ja + s * jb
        JT[b, i] = -s * ja + c * jb


@njit(cache=True, nogil=True, inline="always")
def _add(k, q, JT, R, d):  # pragma: no cover - compiled
    """Append the constraint with ``d = J' n`` as column q of R (zeroing ``d[q+1:]``); returns q + 1."""
    for j in range(k - 1, q, -1):
        if d[j] == 0.0:
            continue
        hyp = _hyp(d[j - 1], d[j])
        c = d[j - 1] / hyp
        s = d[j] / hyp
        d[j - 1] = hyp
        d[j] = 0.0
        _rot_cols(JT, k, j - 1, j, c, s)
    for i in range(q + 1):
        R[i, q] = d[i]
    return q + 1


@njit(cache=True, nogil=True, inline="always")
def _drop(k, q, JT, R, u, act, l):  # pragma: no cover - compiled
    """Remove position l of the working set (its column of R, multiplier and id); returns q - 1."""
    for i in range(q):
        for c in range(l, q - 1):
            R[i, c] = R[i, c + 1]
        R[i, q - 1] = 0.0
    for c in range(l, q - 1):
        u[c] = u[c + 1]
        act[c] = act[c + 1]
    for j in range(l, q - 1):
        a = R[j, j]
        b = R[j + 1, j]
        if b == 0.0:
            continue
        hyp = _hyp(a, b)
        c = a / hyp
        s = b / hyp
        for col in range(j, q - 1):
            ra = R[j, col]
            rb = R[j + 1, col]
            R[j, col] = c * ra + s * rb
            R[j + 1, col] = -s * ra + c * rb
        R[j + 1, j] = 0.0
        _rot_cols(JT, k, j, j + 1, c, s)
    return q - 1


@njit(cache=True, nogil=True, inline="always")
def _back(R, q, d, r):  # pragma: no cover - compiled
    """``r = R^{-1} d`` (R upper triangular, q x q)."""
    for i in range(q - 1, -1, -1):
        s = d[i]
        for j in range(i + 1, q):
            s -= R[i, j] * r[j]
        r[i] = s / R[i, i]


@njit(cache=True, nogil=True, inline="always")
def _fwd_t(R, q, b, w):  # pragma: no cover - compiled
    """``w = R^{-T} b``."""
    for i in range(q):
        s = b[i]
        for j in range(i):
            s -= R[j, i] * w[j]
        w[i] = s / R[i, i]


@njit(cache=True, nogil=True, inline="always")
def _jt_times(k, JT, g, t):  # pragma: no cover - compiled
    """``t = J' g`` (each entry summed over i in order)."""
    for c in range(k):
        t[c] = 0.0
    for i in range(k):
        gi = g[i]
        for c in range(k):
            t[c] += JT[c, i] * gi


@njit(cache=True, nogil=True, inline="always")
def _eqp_step(k, q, JT, R, g, e, x, uu, add, t1, t2, t5):  # pragma: no cover - compiled
    """``x (+)= -J_2 J_2' g + J_1 R^{-T} e`` and ``uu (+)= R^{-1}(R^{-T} e + J_1' g)`` (``add``: increments)."""
    _jt_times(k, JT, g, t1)  # J' g
    _fwd_t(R, q, e, t2)  # w
    for i in range(k):
        t5[i] = 0.0
    for c in range(q, k):
        w = t1[c]
        for i in range(k):
            t5[i] -= JT[c, i] * w
    for c in range(q):
        w = t2[c]
        for i in range(k):
            t5[i] += JT[c, i] * w
    for i in range(k):
        x[i] = x[i] + t5[i] if add else t5[i]
    for c in range(q):
        t2[c] += t1[c]
    _back(R, q, t2, t1)
    for c in range(q):
        uu[c] = uu[c] + t1[c] if add else t1[c]


# ----------------------------------------------------------------------------------------------------------------------
# the solver
@njit(cache=True, nogil=True)
def _solve_block(
    H, f, lb, ub, G, h, warm, use_warm, a0, a1, u, zl, zu, y, active,
    fzl, fzu, fy, objective, kkt, fres, fgap, status, iters, code, work, batch,
):  # fmt: skip  # pragma: no cover - compiled
    """Solve problems ``a0 .. a1 - 1`` of batch arrays (``H`` (nb, k, k), ``f`` (nb, k), ...) with one ``work``.

    Each problem as :func:`dense_core` describes it (outputs in rows of ``u``, ``zl``, ``zu``, ``y``, ``active``,
    the scalars in ``work``). ``use_warm``: copy ``warm[b]`` into ``active[b]`` and start from it, else the flag
    ``work[QW_WARM]``. ``batch``: also store the results into ``fzl`` ... ``code`` as :func:`dense_range`
    describes and return the FLAG_* bits; else (one problem, the other outputs unused) return its code.
    """
    k = f.shape[1]
    m = h.shape[1]
    nc = 2 * k + m
    tol = work[QW_TOL]
    pd_tol = work[QW_PD_TOL]
    max_iter = int(work[QW_MAX_ITER])
    kk = k * k
    o = QW_SCRATCH  # the views of work, made once per block (each view costs reference counting)
    LT = work[o : o + kk].reshape((k, k))  # L' (upper triangular)
    JT = work[o + kk : o + 2 * kk].reshape((k, k))  # J' (row c: column c of J)
    R = work[o + 2 * kk : o + 3 * kk].reshape((k, k))
    o += 3 * kk
    GT = work[o : o + k * m].reshape((k, m))
    o += k * m
    x = work[o : o + k]
    d = work[o + k : o + 2 * k]
    z = work[o + 2 * k : o + 3 * k]
    r = work[o + 3 * k : o + 4 * k]
    uu = work[o + 4 * k : o + 5 * k]
    act = work[o + 5 * k : o + 6 * k]  # ids of the working set (as floats)
    t1 = work[o + 6 * k : o + 7 * k]
    t2 = work[o + 7 * k : o + 8 * k]
    t3 = work[o + 8 * k : o + 9 * k]
    t4 = work[o + 9 * k : o + 10 * k]
    t5 = work[o + 10 * k : o + 11 * k]
    t6 = work[o + 11 * k : o + 12 * k]  # f (the helpers' g), then H x
    o += 12 * k
    gmax = work[o : o + m]  # row maxima of |G|
    gx = work[o + m : o + 2 * m]  # G x
    isact = work[o + 2 * m : o + 2 * m + nc]  # 1.0: in the working set
    flags = 0
    ret = ERR_NONE
    for b in range(a0, a1):
        if use_warm:
            for i in range(k + m):
                active[b, i] = warm[b, i]
            is_warm = True
        else:
            is_warm = work[QW_WARM] != 0.0
        work[QW_WARM] = 0.0
        work[QW_STATUS] = STATUS_FAILED
        work[QW_ITERS] = 0.0
        work[QW_KKT] = np.nan
        work[QW_OBJECTIVE] = np.nan
        work[QW_FARKAS_RES] = np.nan
        work[QW_FARKAS_GAP] = np.nan
        # Cholesky H = L L' with the pivot test of the convexity decision (L' stored; column j of L from its rows;
        # the lower triangle of L' is never read)
        hmax = 0.0
        for i in range(k):
            for j in range(k):
                hmax = max(hmax, abs(H[b, i, j]))
        thr = pd_tol * max(1.0, hmax)
        pmin = np.inf
        convex = True
        for j in range(k):
            for i in range(j, k):
                t1[i] = H[b, i, j]
            for c in range(j):
                ljc = LT[c, j]
                for i in range(j, k):
                    t1[i] -= LT[c, i] * ljc
            s = t1[j]
            pmin = min(pmin, s)
            if not s > thr:
                work[QW_LAM_PIVOT] = s / max(1.0, hmax)
                convex = False
                break
            ljj = math.sqrt(s)
            LT[j, j] = ljj
            for i in range(j + 1, k):
                LT[j, i] = t1[i] / ljj
        if not convex:
            c_b = ERR_NONCONVEX
        else:
            work[QW_LAM_PIVOT] = pmin / max(1.0, hmax)
            # J = L^{-T} (upper triangular): L' J = I, row by row from the last (row i of J is column i of JT)
            for i in range(k - 1, -1, -1):
                for c in range(i, k):
                    t1[c] = 0.0
                t1[i] = 1.0
                for j in range(i + 1, k):
                    lji = LT[i, j]
                    for c in range(i, k):
                        t1[c] -= lji * JT[c, j]
                lii = LT[i, i]
                for c in range(i):
                    JT[c, i] = 0.0
                for c in range(i, k):
                    JT[c, i] = t1[c] / lii
            for i in range(k):
                for j in range(k):
                    R[i, j] = 0.0
            for i in range(nc):
                isact[i] = 0.0
            for rr in range(m):
                am = 0.0
                for j in range(k):
                    g = G[b, rr, j]
                    GT[j, rr] = g
                    am = max(am, abs(g))
                gmax[rr] = am
            for i in range(k):
                t6[i] = f[b, i]
            q = 0
            if is_warm:
                for pas in range(3):  # lower bounds, upper bounds, rows: the order of the reference
                    for i in range(k if pas < 2 else m):
                        if pas == 0:
                            want = active[b, i] < 0
                            cid = i
                            bi = lb[b, i]
                        elif pas == 1:
                            want = active[b, i] > 0
                            cid = k + i
                            bi = -ub[b, i]
                        else:
                            want = active[b, k + i] != 0
                            cid = 2 * k + i
                            bi = -h[b, i]
                        if not want or not math.isfinite(bi) or q >= k:
                            continue
                        # d = J' n_cid
                        if cid < k:
                            for c in range(k):
                                d[c] = JT[c, cid]
                        elif cid < 2 * k:
                            for c in range(k):
                                d[c] = -JT[c, cid - k]
                        else:
                            for c in range(k):
                                d[c] = 0.0
                            for j in range(k):
                                g = G[b, i, j]
                                if g != 0.0:
                                    for c in range(k):
                                        d[c] -= g * JT[c, j]
                        if _norm(d, q, k) > QP_DEP_TOL * _norm(d, 0, k):
                            act[q] = cid
                            q = _add(k, q, JT, R, d)
            for c in range(q):
                isact[int(act[c])] = 1.0
            it = 0
            st = STATUS_FAILED
            polished = False
            do_polish = True  # the first: the working set's equality QP (not counted in npolish)
            npolish = 0
            p = -1
            while True:
                if do_polish:
                    # the minimiser of the working set as equalities, refined once; drop negative multipliers
                    # (last first) and repeat; none left: the unconstrained minimiser -J J' f
                    do_polish = False
                    polished = True
                    while q > 0:
                        for c in range(q):
                            i = int(act[c])
                            if i < k:
                                t3[c] = lb[b, i]
                            elif i < 2 * k:
                                t3[c] = -ub[b, i - k]
                            else:
                                t3[c] = -h[b, i - 2 * k]
                        _eqp_step(k, q, JT, R, t6, t3, x, uu, False, t1, t2, t5)
                        # residuals: t4 = H x + f - N_A uu, t3 = -(N_A' x - b_A)
                        for i in range(k):
                            t4[i] = f[b, i]
                        for j in range(k):
                            xj = x[j]
                            for i in range(k):
                                t4[i] += H[b, i, j] * xj
                        for c in range(q):
                            i = int(act[c])
                            w = uu[c]
                            if i < k:
                                t4[i] -= w
                                nx = x[i]
                                bv = lb[b, i]
                            elif i < 2 * k:
                                t4[i - k] += w
                                nx = -x[i - k]
                                bv = -ub[b, i - k]
                            else:
                                rw = i - 2 * k
                                nx = 0.0
                                for j in range(k):
                                    g = G[b, rw, j]
                                    t4[j] += w * g
                                    nx -= g * x[j]
                                bv = -h[b, rw]
                            t3[c] = -(nx - bv)
                        _eqp_step(k, q, JT, R, t4, t3, x, uu, True, t1, t2, t5)
                        neg = False
                        for c in range(q):
                            if not uu[c] >= 0.0:
                                neg = True
                        if not neg:
                            break
                        for c in range(q - 1, -1, -1):
                            if not uu[c] >= 0.0:
                                isact[int(act[c])] = 0.0
                                q = _drop(k, q, JT, R, uu, act, c)
                    if q == 0:
                        for c in range(k):
                            t1[c] = 0.0
                        for i in range(k):
                            fi = f[b, i]
                            for c in range(k):
                                t1[c] += JT[c, i] * fi
                        for i in range(k):
                            x[i] = 0.0
                        for c in range(k):
                            w = t1[c]
                            for i in range(k):
                                x[i] -= JT[c, i] * w
                # the most violated constraint (relative), not in the working set
                xmax = 0.0
                for i in range(k):
                    xmax = max(xmax, abs(x[i]))
                for rr in range(m):
                    gx[rr] = 0.0
                for j in range(k):
                    xj = x[j]
                    for rr in range(m):
                        gx[rr] += GT[j, rr] * xj  # G x, each sum in the order of n_i' x
                p = -1
                best = np.inf
                sp = 0.0
                # three loops (lower bounds, upper bounds, rows: the order of the constraint ids, so the same
                # choice on ties) without a branch on the kind; a constraint is scaled and tested only when its
                # slack is negative (scale >= 1, so no violated one is skipped; an infinite bound's slack is +inf
                # or NaN, never negative, and the isfinite test stays as in the reference). The same choices and
                # bits as one loop over the ids, ~6 % less time per solve
                thr_v = QP_VIOL_TOL
                for i in range(k):
                    if isact[i] != 0.0:
                        continue
                    bi = lb[b, i]
                    si = x[i] - bi
                    if si < 0.0:
                        scale = 1.0 + abs(bi) + xmax
                        if si < -thr_v * scale and math.isfinite(bi):
                            rel = si / scale
                            if rel < best:
                                best = rel
                                p = i
                                sp = si
                for i in range(k):
                    if isact[k + i] != 0.0:
                        continue
                    bi = -ub[b, i]
                    si = -x[i] - bi
                    if si < 0.0:
                        scale = 1.0 + abs(bi) + xmax
                        if si < -thr_v * scale and math.isfinite(bi):
                            rel = si / scale
                            if rel < best:
                                best = rel
                                p = k + i
                                sp = si
                for rr in range(m):
                    if isact[2 * k + rr] != 0.0:
                        continue
                    hb = h[b, rr]
                    si = hb - gx[rr]
                    if si < 0.0:
                        bi = -hb
                        scale = 1.0 + abs(bi) + gmax[rr] * xmax
                        if si < -thr_v * scale and math.isfinite(bi):
                            rel = si / scale
                            if rel < best:
                                best = rel
                                p = 2 * k + rr
                                sp = si
                if p < 0:
                    if polished or npolish >= _MAX_POLISH:
                        st = STATUS_OPTIMAL
                        break
                    do_polish = True
                    npolish += 1
                    continue
                polished = False
                up = 0.0
                done = False
                infeasible = False
                pr = p - 2 * k  # the row of p (when p >= 2k)
                while not done:
                    if it >= max_iter:
                        break
                    it += 1
                    # d = J' n_p (a bound's: a row of J, no products)
                    if p < k:
                        for c in range(k):
                            d[c] = JT[c, p]
                    elif p < 2 * k:
                        for c in range(k):
                            d[c] = -JT[c, p - k]
                    else:
                        for c in range(k):
                            d[c] = 0.0
                        for j in range(k):
                            g = G[b, pr, j]
                            if g != 0.0:
                                for c in range(k):
                                    d[c] -= g * JT[c, j]
                    # r = R^{-1} d_1 and the step length of the multipliers
                    for i in range(q - 1, -1, -1):
                        s = d[i]
                        for j in range(i + 1, q):
                            s -= R[i, j] * r[j]
                        r[i] = s / R[i, i]
                    rm = 0.0
                    for c in range(q):
                        rm = max(rm, abs(r[c]))
                    rthr = _STEP_TOL * max(1.0, rm)
                    tp = np.inf
                    l = -1
                    for c in range(q):
                        rv = r[c]
                        if rv > rthr and uu[c] / rv < tp:
                            tp = uu[c] / rv
                            l = c
                    s2 = 0.0
                    for i in range(q, k):
                        s2 += d[i] * d[i]
                    s1 = 0.0
                    for i in range(k):
                        s1 += d[i] * d[i]
                    dep = math.sqrt(s2) <= QP_DEP_TOL * math.sqrt(s1)
                    tf = np.inf
                    if not dep:
                        # z = J_2 d_2, the primal step, and its step length
                        for i in range(k):
                            z[i] = 0.0
                        for c in range(q, k):
                            w = d[c]
                            for i in range(k):
                                z[i] += JT[c, i] * w
                        if p < k:
                            nz = z[p]
                        elif p < 2 * k:
                            nz = -z[p - k]
                        else:
                            nz = 0.0
                            for j in range(k):
                                nz -= G[b, pr, j] * z[j]
                        tf = -sp / nz
                    if tp == np.inf and tf == np.inf:
                        infeasible = True
                        break
                    t = min(tp, tf)
                    if tf < np.inf:
                        for i in range(k):
                            x[i] += t * z[i]
                    for c in range(q):
                        uu[c] -= t * r[c]
                    up += t
                    if tf <= tp:
                        # add p: rotate d_2 onto its first entry (d = J' n_p still: J unchanged since)
                        act[q] = p
                        uu[q] = up
                        isact[p] = 1.0
                        for j in range(k - 1, q, -1):
                            dj = d[j]
                            if dj == 0.0:
                                continue
                            dp = d[j - 1]
                            hyp = _hyp(dp, dj)
                            cs = dp / hyp
                            sn = dj / hyp
                            d[j - 1] = hyp
                            d[j] = 0.0
                            for i in range(k):
                                ja = JT[j - 1, i]
                                jb = JT[j, i]
                                JT[j - 1, i] = cs * ja + sn * jb
                                JT[j, i] = -sn * ja + cs * jb
                        for i in range(q + 1):
                            R[i, q] = d[i]
                        q += 1
                        done = True
                    else:
                        # drop position l: shift R's columns, multipliers and ids left, restore the triangle
                        isact[int(act[l])] = 0.0
                        for i in range(q):
                            for c in range(l, q - 1):
                                R[i, c] = R[i, c + 1]
                            R[i, q - 1] = 0.0
                        for c in range(l, q - 1):
                            uu[c] = uu[c + 1]
                            act[c] = act[c + 1]
                        for j in range(l, q - 1):
                            x1 = R[j, j]
                            x2 = R[j + 1, j]
                            if x2 == 0.0:
                                continue
                            hyp = _hyp(x1, x2)
                            cs = x1 / hyp
                            sn = x2 / hyp
                            for col in range(j, q - 1):
                                x1 = R[j, col]
                                x2 = R[j + 1, col]
                                R[j, col] = cs * x1 + sn * x2
                                R[j + 1, col] = -sn * x1 + cs * x2
                            R[j + 1, j] = 0.0
                            for i in range(k):
                                ja = JT[j, i]
                                jb = JT[j + 1, i]
                                JT[j, i] = cs * ja + sn * jb
                                JT[j + 1, i] = -sn * ja + cs * jb
                        q -= 1
                        if p < k:
                            sp = x[p] - lb[b, p]
                        elif p < 2 * k:
                            sp = -x[p - k] - (-ub[b, p - k])
                        else:
                            s = 0.0
                            for j in range(k):
                                s -= G[b, pr, j] * x[j]
                            sp = s - (-h[b, pr])
                if infeasible:
                    st = STATUS_INFEASIBLE
                    break
                if not done:
                    break
            work[QW_ITERS] = it
            # outputs: the working set, multipliers or certificate
            for i in range(k + m):
                active[b, i] = 0
            for c in range(q):
                i = int(act[c])
                if i < k:
                    active[b, i] = -1
                else:
                    active[b, i - k] = 1
            for i in range(k):
                zl[b, i] = 0.0
                zu[b, i] = 0.0
            for j in range(m):
                y[b, j] = 0.0
            if st == STATUS_INFEASIBLE:
                for c in range(q + 1):
                    i = p if c == q else int(act[c])
                    lam = 1.0 if c == q else max(-r[c], 0.0)
                    if i < k:
                        zl[b, i] = lam
                    elif i < 2 * k:
                        zu[b, i - k] = lam
                    else:
                        y[b, i - 2 * k] = lam
                for i in range(k):
                    u[b, i] = np.nan
                fr, fg = farkas_residual(lb[b], ub[b], G[b], h[b], y[b], zl[b], zu[b], t1)
                work[QW_FARKAS_RES] = fr
                work[QW_FARKAS_GAP] = fg
                if fr <= tol and fg < -QP_FARKAS_GAP_TOL:
                    work[QW_STATUS] = STATUS_INFEASIBLE
                    c_b = ERR_NONE
                else:
                    c_b = ERR_UNCERTIFIED
            elif st != STATUS_OPTIMAL:  # the iteration cap
                for i in range(k):
                    u[b, i] = zl[b, i] = zu[b, i] = np.nan
                for j in range(m):
                    y[b, j] = np.nan
                c_b = ERR_UNCERTIFIED
            else:
                for c in range(q):
                    i = int(act[c])
                    lam = max(uu[c], 0.0)
                    if i < k:
                        zl[b, i] = lam
                    elif i < 2 * k:
                        zu[b, i - k] = lam
                    else:
                        y[b, i - 2 * k] = lam
                for i in range(k):
                    t6[i] = 0.0
                for j in range(k):
                    xj = x[j]
                    for i in range(k):
                        t6[i] += H[b, i, j] * xj  # H x
                J0 = 0.0
                for i in range(k):
                    xi = x[i]
                    u[b, i] = xi
                    J0 += xi * (0.5 * t6[i] + f[b, i])
                # the relative KKT residual (kkt_residual's operations in its order, so its bits), with H x and
                # G x (the search's, of this x) at hand
                for i in range(k):
                    t2[i] = 0.0
                for rr in range(m):
                    yr = y[b, rr]
                    for i in range(k):
                        t2[i] += G[b, rr, i] * yr  # G' y
                fmax = humax = gymax = zlmax = zumax = 0.0
                for i in range(k):
                    s = t6[i]
                    g = t2[i]
                    humax = max(humax, abs(s))
                    gymax = max(gymax, abs(g))
                    fmax = max(fmax, abs(f[b, i]))
                    zlmax = max(zlmax, abs(zl[b, i]))
                    zumax = max(zumax, abs(zu[b, i]))
                    t1[i] = s + f[b, i] - zl[b, i] + zu[b, i] + g
                sigma = 1.0 + fmax + humax + gymax + zlmax + zumax
                res = 0.0
                for i in range(k):
                    t = abs(t1[i]) / sigma
                    if not t <= res:
                        res = t  # NaN kept
                    if res != res:
                        break
                if res == res:
                    for i in range(nc):
                        if i < k:
                            lam = zl[b, i]
                            cc = -lb[b, i]
                            slack = x[i] - lb[b, i]
                            am = 1.0
                        elif i < 2 * k:
                            lam = zu[b, i - k]
                            cc = ub[b, i - k]
                            slack = ub[b, i - k] - x[i - k]
                            am = 1.0
                        else:
                            rr = i - 2 * k
                            lam = y[b, rr]
                            cc = h[b, rr]
                            am = gmax[rr]
                            slack = cc - gx[rr]
                        lr = abs(lam) / sigma
                        t = max(-lam, 0.0) / sigma
                        if lam != lam:
                            res = np.nan
                            break
                        if math.isinf(cc):
                            t = max(t, lr)
                        else:
                            scale = 1.0 + abs(cc) + am * xmax
                            if slack != slack:
                                res = np.nan
                                break
                            t = max(t, max(-slack, 0.0) / scale)
                            t = max(t, min(lr, abs(slack) / scale))
                        if t > res:
                            res = t
                work[QW_KKT] = res
                work[QW_OBJECTIVE] = J0
                if res <= tol:
                    work[QW_STATUS] = STATUS_OPTIMAL
                    c_b = ERR_NONE
                else:
                    c_b = ERR_UNCERTIFIED
        ret = c_b
        if batch:
            code[b] = c_b
            sb = int(work[QW_STATUS])
            status[b] = sb
            iters[b] = int(work[QW_ITERS])
            objective[b] = work[QW_OBJECTIVE]
            kkt[b] = work[QW_KKT]
            fres[b] = work[QW_FARKAS_RES]
            fgap[b] = work[QW_FARKAS_GAP]
            if c_b == ERR_NONCONVEX:
                flags |= FLAG_NONCONVEX
                for i in range(k):
                    u[b, i] = zl[b, i] = zu[b, i] = np.nan
                for j in range(m):
                    y[b, j] = np.nan
            if sb == STATUS_FAILED:
                flags |= FLAG_FAILED
            if fres[b] == fres[b]:  # infeasibility detected (certified or not): the certificate
                for i in range(k):
                    fzl[b, i] = zl[b, i]
                    fzu[b, i] = zu[b, i]
                    zl[b, i] = zu[b, i] = np.nan
                for j in range(m):
                    fy[b, j] = y[b, j]
                    y[b, j] = np.nan
            else:
                for i in range(k):
                    fzl[b, i] = fzu[b, i] = 0.0
                for j in range(m):
                    fy[b, j] = 0.0
    return flags if batch else ret


@njit(cache=True, nogil=True)
def dense_core(H, f, lb, ub, G, h, u, zl, zu, y, active, work):  # pragma: no cover - compiled
    """Solve one QP (nothing checked); see the module notes for the arguments and results."""
    k = f.shape[0]
    m = h.shape[0]
    a2 = active.reshape((1, k + m))
    u2 = u.reshape((1, k))
    return _solve_block(
        H.reshape((1, k, k)), f.reshape((1, k)), lb.reshape((1, k)), ub.reshape((1, k)), G.reshape((1, m, k)),
        h.reshape((1, m)), a2, False, 0, 1, u2, zl.reshape((1, k)), zu.reshape((1, k)),
        y.reshape((1, m)), a2, u2, u2, u2, work, work, work, work, active, active, active, work, False,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------------
# certificates (the definitions of dualmpc.qp.dense.qp_kkt_residual and farkas_residual)
@njit(cache=True, nogil=True)
def kkt_residual(H, f, lb, ub, G, h, x, zl, zu, y, tmp):  # pragma: no cover - compiled
    """Relative KKT residual of one problem (``tmp``: k scratch), as ``qp_kkt_residual``."""
    k = f.shape[0]
    m = h.shape[0]
    fmax = humax = gymax = zlmax = zumax = xmax = 0.0
    for i in range(k):
        s = 0.0
        for j in range(k):
            s += H[i, j] * x[j]
        g = 0.0
        for r in range(m):
            g += G[r, i] * y[r]
        humax = max(humax, abs(s))
        gymax = max(gymax, abs(g))
        fmax = max(fmax, abs(f[i]))
        zlmax = max(zlmax, abs(zl[i]))
        zumax = max(zumax, abs(zu[i]))
        xmax = max(xmax, abs(x[i]))
        tmp[i] = s + f[i] - zl[i] + zu[i] + g
    sigma = 1.0 + fmax + humax + gymax + zlmax + zumax
    res = 0.0
    for i in range(k):
        t = abs(tmp[i]) / sigma
        if not t <= res:
            res = t  # NaN kept
        if res != res:
            return np.nan
    for i in range(2 * k + m):
        if i < k:
            lam = zl[i]
            c = -lb[i]
            slack = x[i] - lb[i]
            am = 1.0
        elif i < 2 * k:
            lam = zu[i - k]
            c = ub[i - k]
            slack = ub[i - k] - x[i - k]
            am = 1.0
        else:
            r = i - 2 * k
            lam = y[r]
            c = h[r]
            s = 0.0
            am = 0.0
            for j in range(k):
                s += G[r, j] * x[j]
                am = max(am, abs(G[r, j]))
            slack = c - s
        lr = abs(lam) / sigma
        t = max(-lam, 0.0) / sigma
        if lam != lam:
            return np.nan
        if math.isinf(c):
            t = max(t, lr)
        else:
            scale = 1.0 + abs(c) + am * xmax
            if slack != slack:
                return np.nan
            t = max(t, max(-slack, 0.0) / scale)
            t = max(t, min(lr, abs(slack) / scale))
        if t > res:
            res = t
    return res


@njit(cache=True, nogil=True)
def farkas_residual(lb, ub, G, h, y, zl, zu, tmp):  # pragma: no cover - compiled
    """(residual, value) of an infeasibility certificate of one problem, as ``dualmpc.qp.dense.farkas_residual``."""
    k = lb.shape[0]
    m = h.shape[0]
    D = 0.0
    E = 0.0
    val = 0.0
    num = 0.0
    for i in range(k):
        g = 0.0
        for r in range(m):
            g += G[r, i] * y[r]
        tmp[i] = g - zl[i] + zu[i]
    for i in range(k):
        num = max(num, abs(tmp[i])) if tmp[i] == tmp[i] else np.nan
    for i in range(2 * k + m):
        if i < k:
            lam = zl[i]
            c = -lb[i]
            am = 1.0
        elif i < 2 * k:
            lam = zu[i - k]
            c = ub[i - k]
            am = 1.0
        else:
            r = i - 2 * k
            lam = y[r]
            c = h[r]
            am = 1.0
            for j in range(k):
                am = max(am, abs(G[r, j]))
        D += abs(lam) * am
        if lam != lam:
            num = np.nan
        elif lam < 0.0:
            num = max(num, -lam * am)
        if lam != 0.0:
            val += lam * c
            E += abs(lam) * (1.0 + abs(c))
    res = num / D if D > 0.0 else (np.nan if num != num else np.inf)
    if val != val:
        gap = np.nan
    elif math.isfinite(E) and E > 0.0:
        gap = val / E
    else:
        gap = np.inf if val > 0.0 else np.nan
    return res, gap


@njit(cache=True, nogil=True, inline="always")
def _checked(H, f, lb, ub, G, h, u, zl, zu, y, active, work):  # pragma: no cover - compiled
    """The checks of :func:`dense_single`: ERR_NONE or the code (``work[QW_WARM]`` reset on invalid data)."""
    k = int(work[QW_K])
    m = int(work[QW_M])
    if H.shape[0] != k or H.shape[1] != k:
        return ERR_SHAPE_H
    if f.shape[0] != k:
        return ERR_SHAPE_F
    if lb.shape[0] != k:
        return ERR_SHAPE_LB
    if ub.shape[0] != k:
        return ERR_SHAPE_UB
    if G.shape[0] != m or G.shape[1] != k:
        return ERR_SHAPE_G
    if h.shape[0] != m:
        return ERR_SHAPE_RHS
    if u.shape[0] != k or zl.shape[0] != k or zu.shape[0] != k or y.shape[0] != m or active.shape[0] != k + m:
        return ERR_SHAPE_OUT
    for i in range(k):
        lo = lb[i]
        hi = ub[i]
        if not (math.isfinite(f[i]) and lo <= hi and lo < np.inf and hi > -np.inf):
            work[QW_WARM] = 0.0
            return ERR_INVALID
        for j in range(k):
            if not math.isfinite(H[i, j]):
                work[QW_WARM] = 0.0
                return ERR_INVALID
    for r in range(m):
        if not h[r] > -np.inf:  # NaN too
            work[QW_WARM] = 0.0
            return ERR_INVALID
        for j in range(k):
            if not math.isfinite(G[r, j]):
                work[QW_WARM] = 0.0
                return ERR_INVALID
    return ERR_NONE


@njit(cache=True, nogil=True)
def dense_single(H, f, lb, ub, G, h, u, zl, zu, y, active, work):  # pragma: no cover - compiled
    """:func:`dense_core` after checking the arguments against ``work`` (sizes) and the data.

    Returns ERR_SHAPE_H, ERR_SHAPE_F, ERR_SHAPE_LB, ERR_SHAPE_UB, ERR_SHAPE_G, ERR_SHAPE_RHS (h),
    ERR_SHAPE_OUT (u, zl, zu, y, active), ERR_INVALID (H, f or G not finite, a bound NaN, ``lb > ub``, an empty box, h NaN or -inf),
    each with nothing solved, else what :func:`dense_core` returns.
    """
    c = _checked(H, f, lb, ub, G, h, u, zl, zu, y, active, work)
    if c != ERR_NONE:
        return c
    return dense_core(H, f, lb, ub, G, h, u, zl, zu, y, active, work)


@njit(cache=True, nogil=True)
def ws_size(k, m):  # pragma: no cover - compiled
    """Length of the buffer of :func:`dense_ws`: the work array, then u, zl, zu, y and the int8 working set."""
    return work_size(k, m) + 3 * k + m + (k + m + 7) // 8


@njit(cache=True, nogil=True)
def dense_ws(H, f, lb, ub, G, h, buf):  # pragma: no cover - compiled
    """:func:`dense_single` with its outputs and work array in one buffer (:func:`ws_size`).

    The work array comes first (prepared by :func:`init_work`), then u, zl, zu, y and the int8 working set: one
    array argument instead of six, which is what numba's dispatch costs (~0.1 us per array) for
    :class:`dualmpc.qp.dense.QPWorkspace`.
    """
    k = int(buf[QW_K])
    m = int(buf[QW_M])
    n = work_size(k, m)
    u = buf[n : n + k]
    zl = buf[n + k : n + 2 * k]
    zu = buf[n + 2 * k : n + 3 * k]
    y = buf[n + 3 * k : n + 3 * k + m]
    active = buf[n + 3 * k + m :].view(np.int8)[: k + m]
    work = buf[:n]
    c = _checked(H, f, lb, ub, G, h, u, zl, zu, y, active, work)
    if c != ERR_NONE:
        return c
    a2 = active.reshape((1, k + m))
    u2 = u.reshape((1, k))
    return _solve_block(
        H.reshape((1, k, k)), f.reshape((1, k)), lb.reshape((1, k)), ub.reshape((1, k)), G.reshape((1, m, k)),
        h.reshape((1, m)), a2, False, 0, 1, u2, zl.reshape((1, k)), zu.reshape((1, k)), y.reshape((1, m)), a2,
        u2, u2, u2, work, work, work, work, active, active, active, work, False,
    )  # fmt: skip


@njit(cache=True, nogil=True)
def dense_range(
    H, f, lb, ub, G, h, warm, use_warm, a0, a1, tol, pd_tol, max_iter,
    u, zl, zu, y, active, fzl, fzu, fy, objective, kkt, fres, fgap, status, iters, code,
):  # fmt: skip  # pragma: no cover - compiled
    """Solve problems ``a0 .. a1 - 1`` of the flat batch into rows ``a0 .. a1 - 1`` of the outputs.

    ``warm`` (nb, k + m) int8 is read when ``use_warm``. Infeasible problems get their certificate in ``fzl``,
    ``fzu``, ``fy`` and NaN in ``u``, ``zl``, ``zu``, ``y``; the others 0 in ``fzl``, ``fzu``, ``fy``. ``code``:
    ERR_NONE, ERR_UNCERTIFIED or ERR_NONCONVEX. Returns the FLAG_* bits of what occurred.
    """
    k = f.shape[1]
    m = h.shape[1]
    work = np.empty(work_size(k, m))
    init_work(work, k, m, tol, pd_tol, max_iter)
    return _solve_block(
        H, f, lb, ub, G, h, warm, use_warm, a0, a1, u, zl, zu, y, active,
        fzl, fzu, fy, objective, kkt, fres, fgap, status, iters, code, work, True,
    )  # fmt: skip
