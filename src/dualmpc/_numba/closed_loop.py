"""Compiled (numba) kernels: the batched box-QP solver and the fused closed loop of Algorithm 1.

These mirror the numpy reference implementation (:mod:`dualmpc.qp.box`, :mod:`dualmpc.qp.condense`,
:mod:`dualmpc.model.belief`, :mod:`dualmpc.study.closed_loop`) operation by operation, but run one problem
(or one (method, episode) pair) per iteration of a parallel loop with no temporary arrays, which is
where the speed comes from. Results agree with the reference path to rounding (tests check 1e-10);
they are not bit-identical to it because small linear systems are solved by Cholesky here and by
LU in numpy.

Every kernel works on one problem or pair at a time, so the result for a problem does not depend
on the batch it is solved in, on the chunking, or on the number of threads.
"""

from __future__ import annotations

import math
import types

import numpy as np
from numba import njit

_FIXED_SIZE_KERNELS = ("learn_kernel_fixed", "post_kernel_fixed")


def _into_fixed_size(expr, caller_ir, callee_ir):  # pragma: no cover - called by numba while compiling
    """numba inline cost model: inline a small helper into the fixed-size closed-loop kernels only.

    There the sizes are compile-time constants (see :func:`learn_kernel`), so the inlined loops
    unroll; everywhere else, the generic kernels included, the helper stays a call (inlining
    there doubles the compile time for no gain).
    """
    return caller_ir.func_id.func_name in _FIXED_SIZE_KERNELS


def _renamed(fn, name):
    """The Python function ``fn`` under another name, for a second numba dispatcher of the same code.

    numba keys its on-disk cache and the inline cost model above on the function's name, so
    the copy is cached on its own and gets the helpers inlined.
    """
    code = fn.__code__.replace(co_name=name, co_qualname=name)
    out = types.FunctionType(code, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    out.__qualname__ = name
    out.__doc__ = fn.__doc__
    return out


# status and path codes, as in dualmpc.qp.box
_OPTIMAL = 0
_GLOBAL = 1
_FAILED = -1
_P_ACTIVE = 0
_P_FALLBACK = 1
_P_ENUM = 2

# per-step scalar outputs of the closed-loop kernel (column of `scal`)
I_S = 0
I_G = 1
I_EPAR = 2
I_MORC = 3
I_STAGE = 4
I_INFO = 5
I_INFO_APX = 6
I_LAM_L = 7
I_LAM_H = 8
I_LAM_HE = 9
I_KKT = 10
I_PATH_DU = 11
I_PATH_DE = 12
I_ALPHA = 13
N_SCAL = 14

# error flags of the closed-loop kernel
ERR_NONE = 0
ERR_NONCONVEX = 1  # nonconvex = "raise" met a non-convex dual QP
ERR_UNCERTIFIED = 2  # a QP failed its certificate
ERR_TOO_LARGE = 3  # a non-convex QP above the enumeration size limit
ERR_BELIEF = 4  # the innovation covariance was not positive definite


# ----------------------------------------------------------------------------------------------
# small dense linear algebra
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _chol(A, k, L, tol):  # pragma: no cover - compiled
    """Lower Cholesky factor of A[:k, :k] into L; False if a pivot is <= tol."""
    for j in range(k):
        s = A[j, j]
        for q in range(j):
            s -= L[j, q] * L[j, q]
        if not s > tol:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, k):
            s2 = A[i, j]
            for q in range(j):
                s2 -= L[i, q] * L[j, q]
            L[i, j] = s2 / d
    return True


@njit(cache=True, inline=_into_fixed_size)
def _chol_solve(L, k, b, out):  # pragma: no cover - compiled
    """Solve (L L') out = b for the first k entries."""
    for i in range(k):
        s = b[i]
        for q in range(i):
            s -= L[i, q] * out[q]
        out[i] = s / L[i, i]
    for i in range(k - 1, -1, -1):
        s = out[i]
        for q in range(i + 1, k):
            s -= L[q, i] * out[q]
        out[i] = s / L[i, i]


@njit(cache=True)
def _eig3(A):  # pragma: no cover - compiled
    """Smallest and largest eigenvalue of a symmetric 3 x 3 matrix (trigonometric closed form).

    Accurate to a few ulps of ||A||, like a Jacobi or LAPACK solver, except where two eigenvalues nearly
    coincide (``|r| -> 1``): there ``acos`` amplifies rounding by ``1 / sqrt(1 - r^2)`` (half the digits lost
    at a double eigenvalue, e.g. a rank-1 PSD matrix), so it returns NaN for ``|r| > 0.999`` (amplification
    <= ~22) and the caller uses Jacobi rotations instead.
    """
    p1 = A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + A[1, 2] * A[1, 2]
    if p1 == 0.0:
        lo = min(A[0, 0], min(A[1, 1], A[2, 2]))
        hi = max(A[0, 0], max(A[1, 1], A[2, 2]))
        return lo, hi
    q = (A[0, 0] + A[1, 1] + A[2, 2]) / 3.0
    d0 = A[0, 0] - q
    d1 = A[1, 1] - q
    d2 = A[2, 2] - q
    p = math.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0)
    b00 = d0 / p
    b11 = d1 / p
    b22 = d2 / p
    b01 = A[0, 1] / p
    b02 = A[0, 2] / p
    b12 = A[1, 2] / p
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    r = min(1.0, max(-1.0, 0.5 * det))
    if abs(r) > 0.999:
        return np.nan, np.nan
    phi = math.acos(r) / 3.0
    hi = q + 2.0 * p * math.cos(phi)
    lo = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    return lo, hi


@njit(cache=True)
def _eig_min_max(A, k, W):  # pragma: no cover - compiled
    """Smallest and largest eigenvalue of the symmetric A[:k, :k] by cyclic Jacobi rotations (W: scratch)."""
    if k == 1:
        return A[0, 0], A[0, 0]
    if k == 2:
        h = 0.5 * (A[0, 0] + A[1, 1])
        r = math.sqrt((0.5 * (A[0, 0] - A[1, 1])) ** 2 + A[0, 1] * A[1, 0])
        return h - r, h + r
    if k == 3:
        lo, hi = _eig3(A)
        if not math.isnan(lo):
            return lo, hi
        # near-repeated eigenvalues: Jacobi below
    for i in range(k):
        for j in range(k):
            W[i, j] = A[i, j]
    for _sweep in range(60):
        off = 0.0
        tot = 0.0
        for i in range(k):
            for j in range(k):
                if i != j:
                    off += W[i, j] * W[i, j]
                tot += W[i, j] * W[i, j]
        if off <= 1e-30 * tot or off == 0.0:
            break
        for p in range(k - 1):
            for q in range(p + 1, k):
                apq = W[p, q]
                if apq == 0.0:
                    continue
                theta = (W[q, q] - W[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for r in range(k):
                    wrp = W[r, p]
                    wrq = W[r, q]
                    W[r, p] = c * wrp - s * wrq
                    W[r, q] = s * wrp + c * wrq
                for r in range(k):
                    wpr = W[p, r]
                    wqr = W[q, r]
                    W[p, r] = c * wpr - s * wqr
                    W[q, r] = s * wpr + c * wqr
    lo = W[0, 0]
    hi = W[0, 0]
    for i in range(1, k):
        lo = min(lo, W[i, i])
        hi = max(hi, W[i, i])
    return lo, hi


# ----------------------------------------------------------------------------------------------
# box QP
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _kkt(H, f, lb, ub, u, k):  # pragma: no cover - compiled
    """Relative KKT residual (see dualmpc.qp.box.kkt_residual)."""
    res = 0.0
    fmax = 0.0
    humax = 0.0
    for i in range(k):
        hu = 0.0
        for j in range(k):
            hu += H[i, j] * u[j]
        g = hu + f[i]
        if g != g or u[i] != u[i] or lb[i] != lb[i] or ub[i] != ub[i]:
            return np.nan  # NaN data or solution: never certified (max() below would drop a NaN)
        humax = max(humax, abs(hu))
        fmax = max(fmax, abs(f[i]))
        at_lb = u[i] <= lb[i]
        at_ub = u[i] >= ub[i]
        if at_lb and at_ub:
            r = 0.0
        elif at_lb:
            r = max(-g, 0.0)
        elif at_ub:
            r = max(g, 0.0)
        else:
            r = abs(g)
        viol = max(max(lb[i] - u[i], u[i] - ub[i]), 0.0)
        res = max(res, max(r, viol))
    return res / (1.0 + fmax + humax)


@njit(cache=True)
def _solve_face(H, f, lb, ub, state, k, u, M, Lw, rhs, sol, fidx):  # pragma: no cover - compiled
    """Minimise over the face `state` (free variables by Cholesky of H_FF); False if H_FF is not PD."""
    nf = 0
    for i in range(k):
        if state[i] < 0:
            u[i] = lb[i]
        elif state[i] > 0:
            u[i] = ub[i]
        else:
            fidx[nf] = i
            nf += 1
    if nf == 0:
        return True
    for a in range(nf):
        i = fidx[a]
        r = -f[i]
        for j in range(k):
            if state[j] != 0:
                r -= H[i, j] * u[j]
        rhs[a] = r
        for b in range(nf):
            M[a, b] = H[i, fidx[b]]
    if not _chol(M, nf, Lw, 0.0):
        return False
    _chol_solve(Lw, nf, rhs, sol)
    # one step of iterative refinement
    for a in range(nf):
        r = rhs[a]
        for b in range(nf):
            r -= M[a, b] * sol[b]
        rhs[a] = r
    _chol_solve(Lw, nf, rhs, rhs)  # in place: forward and back substitution read each entry before writing it
    for a in range(nf):
        u[fidx[a]] = sol[a] + rhs[a]
    return True


@njit(cache=True)
def _pdas(H, f, lb, ub, state, k, max_iter, u, new, M, Lw, rhs, sol, fidx):  # pragma: no cover - compiled
    """Primal-dual active-set iteration from `state`; returns (iterations, converged).

    The face solve (Cholesky of H_FF, one step of iterative refinement) is written out here
    rather than called: in numba, passing arrays to a helper per iteration costs more than the
    arithmetic of a small problem.
    """
    for it in range(max_iter):
        nf = 0
        for i in range(k):
            if state[i] < 0:
                u[i] = lb[i]
            elif state[i] > 0:
                u[i] = ub[i]
            else:
                fidx[nf] = i
                nf += 1
        for a in range(nf):
            i = fidx[a]
            r = -f[i]
            for j in range(k):
                if state[j] != 0:
                    r -= H[i, j] * u[j]
            rhs[a] = r
            for b in range(nf):
                M[a, b] = H[i, fidx[b]]
        for jj in range(nf):
            sd = M[jj, jj]
            for q in range(jj):
                sd -= Lw[jj, q] * Lw[jj, q]
            if not sd > 0.0:
                return it + 1, False
            dg = math.sqrt(sd)
            Lw[jj, jj] = dg
            for i in range(jj + 1, nf):
                s2 = M[i, jj]
                for q in range(jj):
                    s2 -= Lw[i, q] * Lw[jj, q]
                Lw[i, jj] = s2 / dg
        # solve, then one step of iterative refinement
        for i in range(nf):
            sv = rhs[i]
            for q in range(i):
                sv -= Lw[i, q] * sol[q]
            sol[i] = sv / Lw[i, i]
        for i in range(nf - 1, -1, -1):
            sv = sol[i]
            for q in range(i + 1, nf):
                sv -= Lw[q, i] * sol[q]
            sol[i] = sv / Lw[i, i]
        # residual of the reduced system, then its correction (stored in rhs)
        for a in range(nf):
            r = rhs[a]
            for b in range(nf):
                r -= M[a, b] * sol[b]
            rhs[a] = r
        for i in range(nf):
            sv = rhs[i]
            for q in range(i):
                sv -= Lw[i, q] * rhs[q]
            rhs[i] = sv / Lw[i, i]
        for i in range(nf - 1, -1, -1):
            sv = rhs[i]
            for q in range(i + 1, nf):
                sv -= Lw[q, i] * rhs[q]
            rhs[i] = sv / Lw[i, i]
        for a in range(nf):
            u[fidx[a]] = sol[a] + rhs[a]
        same = True
        for i in range(k):
            g = f[i]
            for j in range(k):
                g += H[i, j] * u[j]
            w = u[i] - g / H[i, i]
            sc = 0
            if w < lb[i]:
                sc = -1
            elif w > ub[i]:
                sc = 1
            new[i] = sc
            if sc != state[i]:
                same = False
        for i in range(k):
            state[i] = new[i]
        if same:
            return it + 1, True
    return max_iter, False


@njit(cache=True)
def _active_set(H, f, lb, ub, k, u, state, max_iter, target, M, Lw, rhs, sol, fidx):  # pragma: no cover
    """Primal active-set method from the feasible point u (Bland's rule on release); returns iterations."""
    for i in range(k):
        u[i] = min(max(u[i], lb[i]), ub[i])
        state[i] = -1 if u[i] <= lb[i] else (1 if u[i] >= ub[i] else 0)
    for it in range(1, max_iter + 1):
        _solve_face(H, f, lb, ub, state, k, target, M, Lw, rhs, sol, fidx)
        pmax = 0.0
        umax = 0.0
        for i in range(k):
            pmax = max(pmax, abs(target[i] - u[i]))
            umax = max(umax, abs(u[i]))
        if pmax <= 1e-15 * (1.0 + umax):
            release = -1
            for i in range(k):
                if state[i] != 0 and lb[i] < ub[i]:
                    g = f[i]
                    for j in range(k):
                        g += H[i, j] * u[j]
                    mult = g if state[i] < 0 else -g
                    if mult < 0.0:
                        release = i
                        break
            if release < 0:
                return it
            state[release] = 0
            continue
        step = np.inf
        jblk = -1
        for i in range(k):
            if state[i] == 0:
                p = target[i] - u[i]
                if p < 0:
                    s = (lb[i] - u[i]) / p
                elif p > 0:
                    s = (ub[i] - u[i]) / p
                else:
                    continue
                if s < step:
                    step = s
                    jblk = i
        alpha = min(1.0, step)
        if alpha < 1.0:
            downward = target[jblk] < u[jblk]
            for i in range(k):
                u[i] = u[i] + alpha * (target[i] - u[i])
            if downward:
                u[jblk] = lb[jblk]
                state[jblk] = -1
            else:
                u[jblk] = ub[jblk]
                state[jblk] = 1
        else:
            for i in range(k):
                u[i] = target[i]
    return max_iter


@njit(cache=True)
def _enumerate(H, f, lb, ub, k, pd_tol, feas_tol, best, cand, state, M, Lw, rhs, sol, fidx):  # pragma: no cover
    """Exact global minimiser over the box by enumerating its faces (same order as the numpy path)."""
    hscale = 1.0
    for i in range(k):
        for j in range(k):
            hscale = max(hscale, abs(H[i, j]))
    best_J = np.inf
    nmask = 1 << k
    for mask in range(nmask):
        # variable i is free when bit (k - 1 - i) of mask is set (itertools.product order)
        nfree = 0
        nfix = 0
        for i in range(k):
            if (mask >> (k - 1 - i)) & 1:
                fidx[nfree] = i
                nfree += 1
        if nfree:
            # PD check of H_FF with the pivot threshold pd_tol * max(1, max|H|), once per free set
            for a in range(nfree):
                for b in range(nfree):
                    M[a, b] = H[fidx[a], fidx[b]]
            if not _chol(M, nfree, Lw, pd_tol * hscale):
                continue
        nfix = k - nfree
        # fixed variables take every lower/upper combination, first fixed variable most significant
        for combo in range(1 << nfix):
            pos = 0
            for i in range(k):
                if not (mask >> (k - 1 - i)) & 1:
                    bit = (combo >> (nfix - 1 - pos)) & 1
                    cand[i] = ub[i] if bit else lb[i]
                    pos += 1
            if nfree:
                for a in range(nfree):
                    i = fidx[a]
                    r = -f[i]
                    for j in range(k):
                        if not (mask >> (k - 1 - j)) & 1:
                            r -= H[i, j] * cand[j]
                    rhs[a] = r
                # solve and one step of iterative refinement, written out (see _pdas)
                for i2 in range(nfree):
                    sv = rhs[i2]
                    for q in range(i2):
                        sv -= Lw[i2, q] * sol[q]
                    sol[i2] = sv / Lw[i2, i2]
                for i2 in range(nfree - 1, -1, -1):
                    sv = sol[i2]
                    for q in range(i2 + 1, nfree):
                        sv -= Lw[q, i2] * sol[q]
                    sol[i2] = sv / Lw[i2, i2]
                for a in range(nfree):
                    r = rhs[a]
                    for b in range(nfree):
                        r -= M[a, b] * sol[b]
                    rhs[a] = r
                for i2 in range(nfree):
                    sv = rhs[i2]
                    for q in range(i2):
                        sv -= Lw[i2, q] * rhs[q]
                    rhs[i2] = sv / Lw[i2, i2]
                for i2 in range(nfree - 1, -1, -1):
                    sv = rhs[i2]
                    for q in range(i2 + 1, nfree):
                        sv -= Lw[q, i2] * rhs[q]
                    rhs[i2] = sv / Lw[i2, i2]
                ok = True
                for a in range(nfree):
                    i = fidx[a]
                    val = sol[a] + rhs[a]
                    tol = feas_tol * (1.0 + max(abs(lb[i]), abs(ub[i])))
                    if val < lb[i] - tol or val > ub[i] + tol:
                        ok = False
                        break
                    cand[i] = min(max(val, lb[i]), ub[i])
                if not ok:
                    continue
            J = 0.0
            for i in range(k):
                hi = 0.0
                for j in range(k):
                    hi += H[i, j] * cand[j]
                J += cand[i] * (0.5 * hi + f[i])
            if J < best_J:
                best_J = J
                for i in range(k):
                    best[i] = cand[i]
    return best_J


@njit(cache=True)
def _boxqp_one(H, f, lb, ub, k, state, u, pd_tol, tol, max_iter, max_enum, want_lam, nonconvex_raise, S):
    """Solve one box QP. ``S`` is a scratch tuple. Returns (status, path, kkt, lambda_min, iterations, code).

    code: 0 fine, 1 non-convex with nonconvex_raise, 3 too large for enumeration.
    """  # pragma: no cover - compiled
    M, Lw, W, rhs, sol, fidx, new, target, cand = S
    lam = np.nan
    if want_lam:
        lo, hi = _eig_min_max(H, k, W)
        lam = lo
        scale = max(1.0, max(abs(lo), abs(hi)))
        convex = lo > pd_tol * scale
    else:
        hmax = 1.0
        for i in range(k):
            for j in range(k):
                hmax = max(hmax, abs(H[i, j]))
        for i in range(k):
            for j in range(k):
                M[i, j] = H[i, j]
        convex = _chol(M, k, Lw, pd_tol * hmax)
    if convex:
        iters, conv = _pdas(H, f, lb, ub, state, k, max_iter, u, new, M, Lw, rhs, sol, fidx)
        res = _kkt(H, f, lb, ub, u, k)
        if conv and res <= tol:
            return _OPTIMAL, _P_ACTIVE, res, lam, iters, 0
        it2 = _active_set(H, f, lb, ub, k, u, state, 50 * k + 50, target, M, Lw, rhs, sol, fidx)
        res = _kkt(H, f, lb, ub, u, k)
        for i in range(k):
            state[i] = -1 if u[i] <= lb[i] else (1 if u[i] >= ub[i] else 0)
        if res <= tol:
            return _OPTIMAL, _P_FALLBACK, res, lam, iters + it2, 0
        if k <= max_enum:
            _enumerate(H, f, lb, ub, k, pd_tol, 1e-9, target, cand, new, M, Lw, rhs, sol, fidx)
            re = _kkt(H, f, lb, ub, target, k)
            if re < res:
                for i in range(k):
                    u[i] = target[i]
                res = re
        for i in range(k):
            state[i] = -1 if u[i] <= lb[i] else (1 if u[i] >= ub[i] else 0)
        return (_OPTIMAL if res <= tol else _FAILED), _P_FALLBACK, res, lam, iters + it2, 0
    if nonconvex_raise:
        return _FAILED, _P_ENUM, np.nan, lam, 0, 1
    if k > max_enum:
        return _FAILED, _P_ENUM, np.nan, lam, 0, 3
    _enumerate(H, f, lb, ub, k, pd_tol, 1e-9, u, cand, new, M, Lw, rhs, sol, fidx)
    res = _kkt(H, f, lb, ub, u, k)
    for i in range(k):
        state[i] = -1 if u[i] <= lb[i] else (1 if u[i] >= ub[i] else 0)
    return (_GLOBAL if res <= tol else _FAILED), _P_ENUM, res, lam, 0, 0


@njit(cache=True)
def _scratch(k):  # pragma: no cover - compiled
    return (
        np.empty((k, k)),
        np.empty((k, k)),
        np.empty((k, k)),
        np.empty(k),
        np.empty(k),
        np.empty(k, dtype=np.int64),
        np.empty(k, dtype=np.int8),
        np.empty(k),
        np.empty(k),
    )


@njit(nogil=True, cache=True)
def boxqp_batch(H, f, lb, ub, state, pd_tol, tol, max_iter, max_enum, want_lam, nonconvex_raise, force_enum):
    """Solve a flat batch of box QPs in parallel. ``state`` (nb, k) int8 is the warm start and is overwritten.

    Returns u, status, path, kkt, lambda_min, iterations, code (per problem).
    """  # pragma: no cover - compiled
    nb, k = f.shape
    u = np.zeros((nb, k))
    status = np.empty(nb, dtype=np.int8)
    path = np.empty(nb, dtype=np.int8)
    kkt = np.empty(nb)
    lam = np.empty(nb)
    iters = np.empty(nb, dtype=np.int32)
    code = np.zeros(nb, dtype=np.int8)
    S = _scratch(k)
    for b in range(nb):
        if force_enum:
            M, Lw, W, rhs, sol, fidx, new, target, cand = S
            lv = np.nan
            convex = False
            if want_lam:
                lv, hi = _eig_min_max(H[b], k, W)
                # the convexity test of _boxqp_one (and of the numpy path): lambda_min > pd_tol * max(1, |lambda|_max)
                convex = lv > pd_tol * max(1.0, max(abs(lv), abs(hi)))
            _enumerate(H[b], f[b], lb[b], ub[b], k, pd_tol, 1e-9, u[b], cand, new, M, Lw, rhs, sol, fidx)
            r = _kkt(H[b], f[b], lb[b], ub[b], u[b], k)
            for i in range(k):
                state[b, i] = -1 if u[b, i] <= lb[b, i] else (1 if u[b, i] >= ub[b, i] else 0)
            status[b] = (_OPTIMAL if convex else _GLOBAL) if r <= tol else _FAILED
            path[b] = _P_ENUM
            kkt[b] = r
            lam[b] = lv
            iters[b] = 0
            continue
        st, pa, r, lv, it, c = _boxqp_one(
            H[b], f[b], lb[b], ub[b], k, state[b], u[b], pd_tol, tol, max_iter, max_enum, want_lam, nonconvex_raise, S
        )
        status[b] = st
        path[b] = pa
        kkt[b] = r
        lam[b] = lv
        iters[b] = it
        code[b] = c
    return u, status, path, kkt, lam, iters, code


# ----------------------------------------------------------------------------------------------
# k = 3 (the paper's QP) in the closed loop: straight-line scalar code
# ----------------------------------------------------------------------------------------------
# Copies of dualmpc._numba.boxqp's scalar helpers (same operations): numba's on-disk cache does not
# notice a change to a function in another file, so the kernels of one file call only their own.
@njit(cache=True, nogil=True)
def _q3_nmax(a, b):  # pragma: no cover - compiled
    """max(a, b), NaN if either is NaN (numba's max drops a NaN second argument)."""
    if a >= b:
        return a
    if a < b:
        return b
    return np.nan


@njit(cache=True, nogil=True)
def _q3_kkt_term(xi, lo, hi, hui, fi):  # pragma: no cover - compiled
    """One variable's term of the KKT residual: its bound violation or wrong-signed / nonzero gradient."""
    g = hui + fi
    at_lb = xi <= lo
    at_ub = xi >= hi
    if at_lb and at_ub:
        r = 0.0
    elif at_lb:
        r = _q3_nmax(-g, 0.0)
    elif at_ub:
        r = _q3_nmax(g, 0.0)
    else:
        r = abs(g)
    return _q3_nmax(r, _q3_nmax(_q3_nmax(lo - xi, xi - hi), 0.0))


@njit(cache=True, nogil=True)
def _q3_scaled(res, fmax, humax):  # pragma: no cover - compiled
    """res / (1 + max|f| + max|H u|); NaN when that scale is not finite."""
    scale = 1.0 + fmax + humax
    if not scale < np.inf:  # infinite or NaN
        return np.nan
    return res / scale


@njit(cache=True, nogil=True)
def _q3_eig3(a00, a11, a22, a01, a02, a12):  # pragma: no cover - compiled
    """Smallest and largest eigenvalue of a symmetric 3 x 3 matrix in closed form (``_kernels._eig3``): NaN where
    two eigenvalues nearly coincide (``acos`` would lose half the digits), for the caller to use Jacobi instead."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    if p1 == 0.0:
        lo = min(a00, min(a11, a22))
        hi = max(a00, max(a11, a22))
        return lo, hi
    q = (a00 + a11 + a22) / 3.0
    d0 = a00 - q
    d1 = a11 - q
    d2 = a22 - q
    p = math.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0)
    b00 = d0 / p
    b11 = d1 / p
    b22 = d2 / p
    b01 = a01 / p
    b02 = a02 / p
    b12 = a12 / p
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    r = min(1.0, max(-1.0, 0.5 * det))
    if abs(r) > 0.999:
        return np.nan, np.nan
    phi = math.acos(r) / 3.0
    hi = q + 2.0 * p * math.cos(phi)
    lo = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    return lo, hi


@njit(cache=True, nogil=True)
def _q3_pdas(hh, ff, lo, hi, s0, s1, s2, max_iter, factored, fac):  # pragma: no cover - compiled
    """``_pdas`` for k = 3 from face (s0, s1, s2) and x = 0, in straight-line code on scalars, bit for bit.

    ``hh`` = H row by row, ``ff``, ``lo``, ``hi`` = f, lb, ub (tuples: no arrays, hence no reference counting per
    call). The same operations in the same order as ``_pdas`` (and ``_kernels._pdas``), with one branch on the
    number of free variables per iteration instead of a dozen loops whose trip counts change with the face, and
    everything in registers. ``factored``: ``fac`` = (d0, d1, d2, l10, l20, l21) is the Cholesky factor of the
    whole H (the convexity test's) and the face is all free. Returns (iterations, converged, x0, x1, x2, hu0, hu1,
    hu2), hu = H x of the last classification (meaningful when converged).
    """
    h00, h01, h02, h10, h11, h12, h20, h21, h22 = hh
    f0, f1, f2 = ff
    lo0, lo1, lo2 = lo
    hi0, hi1, hi2 = hi
    d0, d1, d2, l10, l20, l21 = fac
    x0 = 0.0
    x1 = 0.0
    x2 = 0.0
    u0 = 0.0
    u1 = 0.0
    u2 = 0.0
    conv = False
    it = 0
    while it < max_iter:
        it += 1
        x0 = lo0 if s0 < 0 else (hi0 if s0 > 0 else x0)
        x1 = lo1 if s1 < 0 else (hi1 if s1 > 0 else x1)
        x2 = lo2 if s2 < 0 else (hi2 if s2 > 0 else x2)
        nf = (1 if s0 == 0 else 0) + (1 if s1 == 0 else 0) + (1 if s2 == 0 else 0)
        if nf == 3:
            r0 = -f0
            r1 = -f1
            r2 = -f2
            if not (factored and it == 1):
                d0 = h00
                if not d0 > 0.0:
                    break
                d0 = math.sqrt(d0)
                l10 = h10 / d0
                l20 = h20 / d0
                d1 = h11 - l10 * l10
                if not d1 > 0.0:
                    break
                d1 = math.sqrt(d1)
                l21 = (h21 - l20 * l10) / d1
                d2 = h22 - l20 * l20 - l21 * l21
                if not d2 > 0.0:
                    break
                d2 = math.sqrt(d2)
            # solve; residual of the reduced system; its correction (forward, then back substitution each)
            y0 = r0 / d0
            y1 = (r1 - l10 * y0) / d1
            y2 = (r2 - l20 * y0 - l21 * y1) / d2
            y2 = y2 / d2
            y1 = (y1 - l21 * y2) / d1
            y0 = (y0 - l10 * y1 - l20 * y2) / d0
            e0 = r0 - h00 * y0 - h01 * y1 - h02 * y2
            e1 = r1 - h10 * y0 - h11 * y1 - h12 * y2
            e2 = r2 - h20 * y0 - h21 * y1 - h22 * y2
            e0 = e0 / d0
            e1 = (e1 - l10 * e0) / d1
            e2 = (e2 - l20 * e0 - l21 * e1) / d2
            e2 = e2 / d2
            e1 = (e1 - l21 * e2) / d1
            e0 = (e0 - l10 * e1 - l20 * e2) / d0
            x0 = y0 + e0
            x1 = y1 + e1
            x2 = y2 + e2
        elif nf == 2:
            # the free pair (p, q), p < q: its block and right-hand side (the one fixed variable moved over)
            if s0 != 0:
                hpp, hpq, hqp, hqq = h11, h12, h21, h22
                r0 = -f1 - h10 * x0
                r1 = -f2 - h20 * x0
            elif s1 != 0:
                hpp, hpq, hqp, hqq = h00, h02, h20, h22
                r0 = -f0 - h01 * x1
                r1 = -f2 - h21 * x1
            else:
                hpp, hpq, hqp, hqq = h00, h01, h10, h11
                r0 = -f0 - h02 * x2
                r1 = -f1 - h12 * x2
            c0 = hpp
            if not c0 > 0.0:
                break
            c0 = math.sqrt(c0)
            m10 = hqp / c0
            c1 = hqq - m10 * m10
            if not c1 > 0.0:
                break
            c1 = math.sqrt(c1)
            y0 = r0 / c0
            y1 = (r1 - m10 * y0) / c1
            y1 = y1 / c1
            y0 = (y0 - m10 * y1) / c0
            e0 = r0 - hpp * y0 - hpq * y1
            e1 = r1 - hqp * y0 - hqq * y1
            e0 = e0 / c0
            e1 = (e1 - m10 * e0) / c1
            e1 = e1 / c1
            e0 = (e0 - m10 * e1) / c0
            y0 = y0 + e0
            y1 = y1 + e1
            if s0 != 0:
                x1 = y0
                x2 = y1
            elif s1 != 0:
                x0 = y0
                x2 = y1
            else:
                x0 = y0
                x1 = y1
        elif nf == 1:
            if s0 == 0:
                hpp = h00
                r0 = -f0 - h01 * x1 - h02 * x2
            elif s1 == 0:
                hpp = h11
                r0 = -f1 - h10 * x0 - h12 * x2
            else:
                hpp = h22
                r0 = -f2 - h20 * x0 - h21 * x1
            c0 = hpp
            if not c0 > 0.0:
                break
            c0 = math.sqrt(c0)
            y0 = r0 / c0
            y0 = y0 / c0
            e0 = r0 - hpp * y0
            e0 = e0 / c0
            e0 = e0 / c0
            y0 = y0 + e0
            if s0 == 0:
                x0 = y0
            elif s1 == 0:
                x1 = y0
            else:
                x2 = y0
        # classify: g summed from f, hu from 0 (as _pdas)
        p00 = h00 * x0
        p01 = h01 * x1
        p02 = h02 * x2
        p10 = h10 * x0
        p11 = h11 * x1
        p12 = h12 * x2
        p20 = h20 * x0
        p21 = h21 * x1
        p22 = h22 * x2
        u0 = 0.0 + p00 + p01 + p02
        u1 = 0.0 + p10 + p11 + p12
        u2 = 0.0 + p20 + p21 + p22
        w0 = x0 - (f0 + p00 + p01 + p02) / h00
        w1 = x1 - (f1 + p10 + p11 + p12) / h11
        w2 = x2 - (f2 + p20 + p21 + p22) / h22
        n0 = -1 if w0 < lo0 else (1 if w0 > hi0 else 0)
        n1 = -1 if w1 < lo1 else (1 if w1 > hi1 else 0)
        n2 = -1 if w2 < lo2 else (1 if w2 > hi2 else 0)
        same = n0 == s0 and n1 == s1 and n2 == s2
        s0 = n0
        s1 = n1
        s2 = n2
        if same:
            conv = True
            break
    return it, conv, x0, x1, x2, u0, u1, u2


@njit(cache=True, nogil=True, inline="always")
def _qp3(H, f, lb, ub, st, u, pd_tol, tol, max_iter, want_lam, W):  # pragma: no cover - compiled
    """The closed loop's k = 3 QP on scalars: (handled, path-free status, residual, lambda_min, iterations).

    A convex problem that the primal-dual iteration certifies is solved here as ``_boxqp_one`` solves
    it (the same convexity test, iteration and certificate, in the straight-line scalar code of
    ``_boxqp_fast``); ``u`` and the warm start ``st`` (the active set of the answer) are then
    written and ``handled`` is True. Otherwise nothing is written and the caller runs
    ``_boxqp_one`` (non-convex problems, the fallback paths). Inlined, so the arrays cost no
    reference counting per call.
    """
    h00 = H[0, 0]
    h01 = H[0, 1]
    h02 = H[0, 2]
    h10 = H[1, 0]
    h11 = H[1, 1]
    h12 = H[1, 2]
    h20 = H[2, 0]
    h21 = H[2, 1]
    h22 = H[2, 2]
    lv = np.nan
    d0 = d1 = d2 = l10 = l20 = l21 = 1.0
    factored = False
    if want_lam:
        lo, hi = _q3_eig3(h00, h11, h22, h01, h02, h12)
        if math.isnan(lo):  # near-repeated eigenvalues: Jacobi rotations
            lo, hi = _eig_min_max(H, 3, W)
        lv = lo
        ok = lo > pd_tol * max(1.0, max(abs(lo), abs(hi)))
    else:
        hmax = max(
            max(max(max(1.0, abs(h00)), abs(h01)), abs(h02)),
            max(max(max(abs(h10), abs(h11)), abs(h12)), max(max(abs(h20), abs(h21)), abs(h22))),
        )
        thr = pd_tol * hmax
        d0 = h00
        ok = d0 > thr
        if ok:
            d0 = math.sqrt(d0)
            l10 = h10 / d0
            l20 = h20 / d0
            d1 = h11 - l10 * l10
            ok = d1 > thr
            if ok:
                d1 = math.sqrt(d1)
                l21 = (h21 - l20 * l10) / d1
                d2 = h22 - l20 * l20 - l21 * l21
                ok = d2 > thr
                if ok:
                    d2 = math.sqrt(d2)
        factored = ok
    if not ok:
        return False, 0.0, lv, 0
    s0 = st[0]
    s1 = st[1]
    s2 = st[2]
    factored = factored and s0 == 0 and s1 == 0 and s2 == 0
    f0 = f[0]
    f1 = f[1]
    f2 = f[2]
    lo0 = lb[0]
    lo1 = lb[1]
    lo2 = lb[2]
    hi0 = ub[0]
    hi1 = ub[1]
    hi2 = ub[2]
    it, conv, x0, x1, x2, u0, u1, u2 = _q3_pdas(
        (h00, h01, h02, h10, h11, h12, h20, h21, h22), (f0, f1, f2), (lo0, lo1, lo2), (hi0, hi1, hi2),
        s0, s1, s2, max_iter, factored, (d0, d1, d2, l10, l20, l21),
    )  # fmt: skip
    if not conv:
        return False, 0.0, lv, 0
    humax = _q3_nmax(_q3_nmax(_q3_nmax(0.0, abs(u0)), abs(u1)), abs(u2))
    fmax = _q3_nmax(_q3_nmax(_q3_nmax(0.0, abs(f0)), abs(f1)), abs(f2))
    res = _q3_nmax(0.0, _q3_kkt_term(x0, lo0, hi0, u0, f0))
    res = _q3_nmax(res, _q3_kkt_term(x1, lo1, hi1, u1, f1))
    res = _q3_nmax(res, _q3_kkt_term(x2, lo2, hi2, u2, f2))
    r = _q3_scaled(res, fmax, humax)
    if not r <= tol:
        return False, 0.0, lv, 0
    u[0] = x0
    u[1] = x1
    u[2] = x2
    st[0] = -1 if x0 <= lo0 else (1 if x0 >= hi0 else 0)
    st[1] = -1 if x1 <= lo1 else (1 if x1 >= hi1 else 0)
    st[2] = -1 if x2 <= lo2 else (1 if x2 >= hi2 else 0)
    return True, r, lv, it


# ----------------------------------------------------------------------------------------------
# condensing and the closed loop
# ----------------------------------------------------------------------------------------------
@njit(cache=True, inline=_into_fixed_size)
def _prediction(A, B, n, m, N, Om, Ga):  # pragma: no cover - compiled
    """Om[k] = A^k (k = 0..N), Ga[k] (n, N m): block j = A^{k-1-j} B for j < k."""
    for i in range(n):
        for j in range(n):
            Om[0, i, j] = 1.0 if i == j else 0.0
    for kk in range(1, N + 1):
        for i in range(n):
            for j in range(n):
                s = 0.0
                for q in range(n):
                    s += A[i, q] * Om[kk - 1, q, j]
                Om[kk, i, j] = s
    Ga[:] = 0.0
    for kk in range(1, N + 1):
        for j in range(kk):
            # A^{kk-1-j} B
            for i in range(n):
                for c in range(m):
                    s = 0.0
                    for q in range(n):
                        s += Om[kk - 1 - j, i, q] * B[q, c]
                    Ga[kk, i, j * m + c] = s


@njit(cache=True, inline=_into_fixed_size)
def _condense_full(Om, Ga, x0, L, P, n, m, N, H, f, with_terminal, Ox, T1, Y):  # pragma: no cover - compiled
    """H (symmetric), f of sum_{k<N} z_k' L z_k (+ x_N' P x_N) with X = Om x0 + Ga U (see dualmpc.qp.condense).

    ``Ox`` (N+1, n), ``T1`` (k, k) and ``Y`` (n + 1, k) are scratch.
    """
    k = N * m
    for i in range(k):
        f[i] = 0.0
        for j in range(k):
            T1[i, j] = 0.0
    for kk in range(N + 1):
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += Om[kk, i, j] * x0[j]
            Ox[kk, i] = s
    for kk in range(N + 1):
        if kk == N and not with_terminal:
            break
        # Y[:n] = Wk Ga[kk], Y[n, :n] = Wk Ox[kk], with Wk = Lxx (kk < N) or P (kk = N)
        for i in range(n):
            for b in range(k):
                s = 0.0
                if kk < N:
                    for j in range(n):
                        s += L[i, j] * Ga[kk, j, b]
                else:
                    for j in range(n):
                        s += P[i, j] * Ga[kk, j, b]
                Y[i, b] = s
            s = 0.0
            if kk < N:
                for j in range(n):
                    s += L[i, j] * Ox[kk, j]
            else:
                for j in range(n):
                    s += P[i, j] * Ox[kk, j]
            Y[n, i] = s
        for a in range(k):
            for b in range(k):
                s = 0.0
                for i in range(n):
                    s += Ga[kk, i, a] * Y[i, b]
                T1[a, b] += 2.0 * s
            s = 0.0
            for i in range(n):
                s += Ga[kk, i, a] * Y[n, i]
            f[a] += 2.0 * s
    for kk in range(N):
        for a in range(k):
            for c in range(m):
                col = kk * m + c
                s = 0.0
                for i in range(n):
                    s += Ga[kk, i, a] * L[i, n + c]
                T1[a, col] += 2.0 * s
                T1[col, a] += 2.0 * s
        for c in range(m):
            col = kk * m + c
            s = 0.0
            for i in range(n):
                s += Ox[kk, i] * L[i, n + c]
            f[col] += 2.0 * s
            for c2 in range(m):
                T1[col, kk * m + c2] += 2.0 * L[n + c, n + c2]
    for a in range(k):
        for b in range(k):
            H[a, b] = 0.5 * (T1[a, b] + T1[b, a])


@njit(cache=True)
def _condense_hf(Om, Ga, L, P, n, m, N, H, F, T1, Y, Z):  # pragma: no cover - compiled
    """H (symmetric) and F (k, n) with f = F x0 for a model whose condensed QP is reused over many x0.

    The same sums as :func:`_condense_full` with the terminal cost, with ``x0`` left out, for the
    oracle (true model) and the frozen post-learning models: their H and F are computed once per
    pair instead of once per step. ``T1`` (k, k), ``Y`` (n, k) and ``Z`` (n, n) are scratch.
    """
    k = N * m
    for a in range(k):
        for b in range(k):
            T1[a, b] = 0.0
        for b in range(n):
            F[a, b] = 0.0
    for kk in range(N + 1):
        # Y = Wk Ga[kk], Z = Wk Om[kk], with Wk = Lxx (kk < N) or P (kk = N)
        for i in range(n):
            for b in range(k):
                s = 0.0
                for j in range(n):
                    s += (L[i, j] if kk < N else P[i, j]) * Ga[kk, j, b]
                Y[i, b] = s
            for b in range(n):
                s = 0.0
                for j in range(n):
                    s += (L[i, j] if kk < N else P[i, j]) * Om[kk, j, b]
                Z[i, b] = s
        for a in range(k):
            for b in range(k):
                s = 0.0
                for i in range(n):
                    s += Ga[kk, i, a] * Y[i, b]
                T1[a, b] += 2.0 * s
            for b in range(n):
                s = 0.0
                for i in range(n):
                    s += Ga[kk, i, a] * Z[i, b]
                F[a, b] += 2.0 * s
    for kk in range(N):
        for a in range(k):
            for c in range(m):
                col = kk * m + c
                s = 0.0
                for i in range(n):
                    s += Ga[kk, i, a] * L[i, n + c]
                T1[a, col] += 2.0 * s
                T1[col, a] += 2.0 * s
        for c in range(m):
            col = kk * m + c
            for b in range(n):
                s = 0.0
                for i in range(n):
                    s += Om[kk, i, b] * L[i, n + c]
                F[col, b] += 2.0 * s
            for c2 in range(m):
                T1[col, kk * m + c2] += 2.0 * L[n + c, n + c2]
    for a in range(k):
        for b in range(k):
            H[a, b] = 0.5 * (T1[a, b] + T1[b, a])


@njit(cache=True, inline=_into_fixed_size)
def _apply_f(F, x, k, n, f):  # pragma: no cover - compiled
    """f = F x."""
    for a in range(k):
        s = 0.0
        for b in range(n):
            s += F[a, b] * x[b]
        f[a] = s


@njit(nogil=True, cache=True)
def learn_kernel(
    lo,
    hi,
    method_code,
    episode_idx,
    noise,
    A_true,
    B_true,
    Q,
    R,
    P,
    N,
    tag_n,
    tag_m,
    tag_N,
    umin,
    umax,
    s2,
    alpha,
    eps,
    theta0,
    Sigma0,
    x0,
    joseph,
    nonconvex_code,
    clip_fraction,
    store_belief,
    excite,
    exc_std,
    tsamp,
    xs,
    us,
    uce,
    udu,
    ude,
    uor,
    ths,
    Sigs,
    trS,
    scal,
    final_epar,
    final_theta,
    err,
):  # pragma: no cover - compiled
    """Algorithm 1 for the (method, episode) pairs ``lo .. hi-1`` of a flat batch, one after another.

    Disjoint pair ranges can run on different threads (nogil); every per-pair array is indexed
    by the pair, ``scal`` (N_SCAL, pairs, T) by the scalar's column first (each one contiguous).

    method_code: 0 dual, 1 CE, 2 oracle (which shadow input is applied), 3 CE + excitation
    (``clip(u_ce + exc_std[t] excite[e, t])``), 4 Thompson sampling (CE MPC with the model
    ``theta + chol(Sigma) tsamp[e, t]``). ``excite`` (E, T, m) and ``tsamp`` (E, T, p) are only
    read for methods 3 and 4 (pass any 3-d arrays otherwise).
    nonconvex_code: 0 global (face enumeration), 1 raise (err flag), 2 clip alpha.
    ``tag_n, tag_m, tag_N``: empty tuples (sizes read from the arrays and ``N``: one compiled
    version for every size) or tuples of lengths n, m and N, which make the sizes compile-time
    constants. Pass those to :data:`learn_kernel_fixed` (this function under another name, with
    the small helpers inlined): numba compiles it once per size, and its small loops unroll
    (1.6-1.7x faster, the same numbers bit for bit; see dualmpc.study.closed_loop.SPECIALIZE_WORK).
    Writes every output array in place; ``err[pair]`` holds an ERR_* code.
    """
    T = noise.shape[1]
    # sizes: compile-time constants when the tags are non-empty tuples (their lengths), else read here
    n = len(tag_n) if len(tag_n) > 0 else A_true.shape[0]
    m = len(tag_m) if len(tag_m) > 0 else B_true.shape[1]
    N = len(tag_N) if len(tag_N) > 0 else N
    d = n + m
    p = n * d
    k = N * m
    pd_tol = 1e-12
    tol = 1e-10
    max_iter = max(10, 2 * k)
    max_enum = 12
    lb = np.empty(k)
    ub = np.empty(k)
    for kk in range(N):
        for c in range(m):
            lb[kk * m + c] = umin[c]
            ub[kk * m + c] = umax[c]
    theta_star = np.empty(p)
    for j in range(d):
        for i in range(n):
            theta_star[j * n + i] = A_true[i, j] if j < n else B_true[i, j - n]
    Mst = np.zeros((d, d))
    for i in range(n):
        for j in range(n):
            Mst[i, j] = Q[i, j]
    for i in range(m):
        for j in range(m):
            Mst[n + i, n + j] = R[i, j]
    for pr in range(lo, hi):
        e = episode_idx[pr]
        meth = method_code[pr]
        S = _scratch(k)
        x = x0.copy()
        th = theta0.copy()
        Sig = Sigma0.copy()
        A = np.empty((n, n))
        B = np.empty((n, m))
        Om = np.empty((N + 1, n, n))
        Ga = np.empty((N + 1, n, k))
        Om_o = np.empty((N + 1, n, n))
        Ga_o = np.empty((N + 1, n, k))
        Ox = np.empty((N + 1, n))
        Hce = np.empty((k, k))
        fce = np.empty(k)
        Hw = np.empty((k, k))
        fw = np.empty(k)
        Hq = np.empty((k, k))
        fq = np.empty(k)
        T1 = np.empty((k, k))
        Yc = np.empty((n + 1, max(k, n)))
        Wm = np.empty((d, d))
        Lm = np.empty((d, d))
        Wd = np.empty((d, d))
        Zp = np.zeros((n, n))
        u_ce = np.empty(k)
        u_du = np.empty(k)
        u_de = np.empty(k)
        u_or = np.empty(k)
        st_ce = np.zeros(k, dtype=np.int8)
        st_du = np.zeros(k, dtype=np.int8)
        st_de = np.zeros(k, dtype=np.int8)
        st_or = np.zeros(k, dtype=np.int8)
        z = np.empty(d)
        SPt = np.empty((p, n))
        Nm = np.empty((n, n))
        Ln = np.empty((n, n))
        K = np.empty((p, n))
        col = np.empty(n)
        sol = np.empty(n)
        innov = np.empty(n)
        IKP = np.empty((p, p))
        Tmp = np.empty((p, p))
        Wp = np.empty((k, k))
        Cc = np.empty((k, k))
        # Thompson sampling (method 4): the sampled model and its QP
        Cs = np.empty((p, p))
        ths_ = np.empty(p)
        A_s = np.empty((n, n))
        B_s = np.empty((n, m))
        Om_s = np.empty((N + 1, n, n))
        Ga_s = np.empty((N + 1, n, k))
        H_ts = np.empty((k, k))
        f_ts = np.empty(k)
        u_ts = np.empty(k)
        st_ts = np.zeros(k, dtype=np.int8)
        _prediction(A_true, B_true, n, m, N, Om_o, Ga_o)
        # the oracle's QP (true model): H once per pair, f = F_or x per step
        H_or = np.empty((k, k))
        F_or = np.empty((k, n))
        _condense_hf(Om_o, Ga_o, Mst, P, n, m, N, H_or, F_or, T1, np.empty((n, k)), np.empty((n, n)))
        f_or = np.empty(k)
        err[pr] = ERR_NONE
        for t in range(T):
            for i in range(n):
                xs[pr, t, i] = x[i]
            if store_belief:
                for i in range(p):
                    ths[pr, t, i] = th[i]
                    for j in range(p):
                        Sigs[pr, t, i, j] = Sig[i, j]
            tr = 0.0
            for i in range(p):
                tr += Sig[i, i]
            trS[pr, t] = tr
            # model estimate mat(theta)
            for j in range(d):
                for i in range(n):
                    if j < n:
                        A[i, j] = th[j * n + i]
                    else:
                        B[i, j - n] = th[j * n + i]
            _prediction(A, B, n, m, N, Om, Ga)
            # W(Sigma) (eq:W)
            for a in range(d):
                for b in range(d):
                    s = 0.0
                    for i in range(n):
                        s += Sig[a * n + i, b * n + i]
                    Wm[a, b] = s / s2
            _condense_full(Om, Ga, x, Mst, P, n, m, N, Hce, fce, True, Ox, T1, Yc)
            _condense_full(Om, Ga, x, Wm, Zp, n, m, N, Hw, fw, False, Ox, T1, Yc)
            a_eff = alpha
            a_eps = alpha  # the (clipped) alpha of the policy at (1 + eps) Sigma
            if nonconvex_code == 2 and alpha > 0.0:
                # largest alpha with H_ce - alpha H_w > 0: 1 / lambda_max(C^-1 H_w C^-T), H_ce = C C'
                _chol(Hce, k, Cc, 0.0)
                for c2 in range(k):
                    # columns of C^-1 H_w
                    for i in range(k):
                        s = Hw[i, c2]
                        for q in range(i):
                            s -= Cc[i, q] * T1[q, c2]
                        T1[i, c2] = s / Cc[i, i]
                for r in range(k):
                    for i in range(k):
                        s = T1[r, i]
                        for q in range(i):
                            s -= Cc[i, q] * Wp[r, q]
                        Wp[r, i] = s / Cc[i, i]
                for i in range(k):
                    for j in range(k):
                        T1[i, j] = 0.5 * (Wp[i, j] + Wp[j, i])
                _lo, lmax = _eig_min_max(T1, k, Wp)
                if lmax > 0.0:
                    a_eff = min(alpha, clip_fraction / lmax)
                    # the dual policy at (1 + eps) Sigma clips again: its H_w is (1 + eps) H_w
                    a_eps = min(alpha, clip_fraction / ((1.0 + eps) * lmax))
            scal[I_ALPHA, pr, t] = a_eff
            for a in range(d):
                for b in range(d):
                    Lm[a, b] = Mst[a, b] - a_eff * Wm[a, b]
            lamL, _hi = _eig_min_max(Lm, d, Wd)
            scal[I_LAM_L, pr, t] = lamL
            nraise = nonconvex_code == 1
            # CE shadow
            ok3 = False
            if k == 3:  # the straight-line path; anything it does not certify goes to _boxqp_one
                ok3, r1, lv, it = _qp3(Hce, fce, lb, ub, st_ce, u_ce, pd_tol, tol, max_iter, False, S[2])
                st, pa, c = _OPTIMAL, _P_ACTIVE, 0
            if not ok3:
                st, pa, r1, lv, it, c = _boxqp_one(
                    Hce, fce, lb, ub, k, st_ce, u_ce, pd_tol, tol, max_iter, max_enum, False, False, S
                )
            kmax = r1
            if st == _FAILED:
                err[pr] = ERR_UNCERTIFIED
            # dual shadow at Sigma
            for i in range(k):
                fq[i] = fce[i] - a_eff * fw[i]
                for j in range(k):
                    Hq[i, j] = Hce[i, j] - a_eff * Hw[i, j]
            ok3 = False
            if k == 3:  # the straight-line path; anything it does not certify goes to _boxqp_one
                ok3, r2, lv, it = _qp3(Hq, fq, lb, ub, st_du, u_du, pd_tol, tol, max_iter, True, S[2])
                st, pa, c = _OPTIMAL, _P_ACTIVE, 0
            if not ok3:
                st, pa, r2, lv, it, c = _boxqp_one(
                    Hq, fq, lb, ub, k, st_du, u_du, pd_tol, tol, max_iter, max_enum, True, nraise, S
                )
            scal[I_LAM_H, pr, t] = lv
            scal[I_PATH_DU, pr, t] = pa
            kmax = max(kmax, r2)
            if c == 1:
                err[pr] = ERR_NONCONVEX
            elif c == 3:
                err[pr] = ERR_TOO_LARGE
            elif st == _FAILED:
                err[pr] = ERR_UNCERTIFIED
            # dual at (1 + eps) Sigma: W scales linearly
            ae = a_eps * (1.0 + eps)
            for i in range(k):
                fq[i] = fce[i] - ae * fw[i]
                for j in range(k):
                    Hq[i, j] = Hce[i, j] - ae * Hw[i, j]
            ok3 = False
            if k == 3:  # the straight-line path; anything it does not certify goes to _boxqp_one
                ok3, r3, lv, it = _qp3(Hq, fq, lb, ub, st_de, u_de, pd_tol, tol, max_iter, True, S[2])
                st, pa, c = _OPTIMAL, _P_ACTIVE, 0
            if not ok3:
                st, pa, r3, lv, it, c = _boxqp_one(
                    Hq, fq, lb, ub, k, st_de, u_de, pd_tol, tol, max_iter, max_enum, True, nraise, S
                )
            scal[I_LAM_HE, pr, t] = lv
            scal[I_PATH_DE, pr, t] = pa
            kmax = max(kmax, r3)
            if c == 1:
                err[pr] = ERR_NONCONVEX
            elif c == 3:
                err[pr] = ERR_TOO_LARGE
            elif st == _FAILED:
                err[pr] = ERR_UNCERTIFIED
            # oracle
            _apply_f(F_or, x, k, n, f_or)
            ok3 = False
            if k == 3:  # the straight-line path; anything it does not certify goes to _boxqp_one
                ok3, r4, lv, it = _qp3(H_or, f_or, lb, ub, st_or, u_or, pd_tol, tol, max_iter, False, S[2])
                st, pa, c = _OPTIMAL, _P_ACTIVE, 0
            if not ok3:
                st, pa, r4, lv, it, c = _boxqp_one(
                    H_or, f_or, lb, ub, k, st_or, u_or, pd_tol, tol, max_iter, max_enum, False, False, S
                )
            kmax = max(kmax, r4)
            if st == _FAILED:
                err[pr] = ERR_UNCERTIFIED
            if meth == 4:
                # a model drawn from the posterior: theta + C xi with Sigma = C C'
                if not _chol(Sig, p, Cs, 0.0):
                    err[pr] = ERR_BELIEF
                    break
                for i in range(p):
                    sv = th[i]
                    for q in range(i + 1):
                        sv += Cs[i, q] * tsamp[e, t, q]
                    ths_[i] = sv
                for j in range(d):
                    for i in range(n):
                        if j < n:
                            A_s[i, j] = ths_[j * n + i]
                        else:
                            B_s[i, j - n] = ths_[j * n + i]
                _prediction(A_s, B_s, n, m, N, Om_s, Ga_s)
                _condense_full(Om_s, Ga_s, x, Mst, P, n, m, N, H_ts, f_ts, True, Ox, T1, Yc)
                ok3 = False
                if k == 3:  # the straight-line path; anything it does not certify goes to _boxqp_one
                    ok3, r5, lv, it = _qp3(H_ts, f_ts, lb, ub, st_ts, u_ts, pd_tol, tol, max_iter, False, S[2])
                    st, pa, c = _OPTIMAL, _P_ACTIVE, 0
                if not ok3:
                    st, pa, r5, lv, it, c = _boxqp_one(
                        H_ts, f_ts, lb, ub, k, st_ts, u_ts, pd_tol, tol, max_iter, max_enum, False, False, S
                    )
                kmax = max(kmax, r5)
                if st == _FAILED:
                    err[pr] = ERR_UNCERTIFIED
            scal[I_KKT, pr, t] = kmax
            # record shadow inputs and metrics
            sS = 0.0
            sG = 0.0
            sM = 0.0
            for c2 in range(m):
                uce[pr, t, c2] = u_ce[c2]
                udu[pr, t, c2] = u_du[c2]
                ude[pr, t, c2] = u_de[c2]
                uor[pr, t, c2] = u_or[c2]
                if meth == 0:
                    ua = u_du[c2]
                elif meth == 1:
                    ua = u_ce[c2]
                elif meth == 2:
                    ua = u_or[c2]
                elif meth == 3:
                    ua = min(max(u_ce[c2] + exc_std[t] * excite[e, t, c2], umin[c2]), umax[c2])
                else:
                    ua = u_ts[c2]
                us[pr, t, c2] = ua
                z[n + c2] = ua
                sS += (u_du[c2] - u_ce[c2]) ** 2
                sG += (u_de[c2] - u_du[c2]) ** 2
                sM += (ua - u_or[c2]) ** 2
            for i in range(n):
                z[i] = x[i]
            fro = 0.0
            for i in range(p):
                for j in range(p):
                    fro += Sig[i, j] * Sig[i, j]
            scal[I_S, pr, t] = math.sqrt(sS)
            scal[I_G, pr, t] = math.sqrt(sG) / (eps * math.sqrt(fro))
            scal[I_MORC, pr, t] = math.sqrt(sM)
            ep = 0.0
            for i in range(p):
                ep += (th[i] - theta_star[i]) ** 2
            scal[I_EPAR, pr, t] = math.sqrt(ep)
            stg = 0.0
            for i in range(n):
                for j in range(n):
                    stg += x[i] * Q[i, j] * x[j]
            for i in range(m):
                for j in range(m):
                    stg += z[n + i] * R[i, j] * z[n + j]
            scal[I_STAGE, pr, t] = stg
            apx = 0.0
            for a in range(d):
                for b in range(d):
                    apx += z[a] * Wm[a, b] * z[b]
            scal[I_INFO_APX, pr, t] = apx
            # belief update (eq:S .. eq:Sigma_update): SPt = Sigma Phi', N = s2 I + Phi SPt
            for a in range(p):
                for kk in range(n):
                    s = 0.0
                    for j in range(d):
                        s += Sig[a, j * n + kk] * z[j]
                    SPt[a, kk] = s
            for i in range(n):
                for kk in range(n):
                    s = 0.0
                    for j in range(d):
                        s += z[j] * SPt[j * n + i, kk]
                    Nm[i, kk] = s
            for i in range(n):
                for kk in range(n):
                    Tmp[i, kk] = 0.5 * (Nm[i, kk] + Nm[kk, i]) + (s2 if i == kk else 0.0)
            for i in range(n):
                for kk in range(n):
                    Nm[i, kk] = Tmp[i, kk]
            if not _chol(Nm, n, Ln, 0.0):
                err[pr] = ERR_BELIEF
                break
            logdet = 0.0
            for i in range(n):
                logdet += 2.0 * math.log(Ln[i, i])
            scal[I_INFO, pr, t] = logdet - n * math.log(s2)
            # K = SPt N^{-1}: solve N K' = SPt' row by row
            for a in range(p):
                for kk in range(n):
                    col[kk] = SPt[a, kk]
                _chol_solve(Ln, n, col, sol)
                for kk in range(n):
                    K[a, kk] = sol[kk]
            # next state
            for i in range(n):
                s = noise[e, t, i]
                for j in range(n):
                    s += A_true[i, j] * x[j]
                for j in range(m):
                    s += B_true[i, j] * z[n + j]
                innov[i] = s
            for i in range(n):
                x[i] = innov[i]
            # innovation x_{t+1} - Phi theta = x_{t+1} - Theta z
            for i in range(n):
                s = x[i]
                for j in range(d):
                    s -= th[j * n + i] * z[j]
                innov[i] = s
            for a in range(p):
                s = 0.0
                for kk in range(n):
                    s += K[a, kk] * innov[kk]
                th[a] += s
            if not joseph:
                for a in range(p):
                    for b in range(p):
                        s = 0.0
                        for kk in range(n):
                            s += K[a, kk] * SPt[b, kk]
                        Tmp[a, b] = Sig[a, b] - s
            else:
                # (I - K Phi) Sigma (I - K Phi)' + s2 K K', with (K Phi)[a, j n + i] = K[a, i] z_j
                for a in range(p):
                    for j in range(d):
                        for i in range(n):
                            IKP[a, j * n + i] = (1.0 if a == j * n + i else 0.0) - K[a, i] * z[j]
                for a in range(p):
                    for b in range(p):
                        s = 0.0
                        for q in range(p):
                            s += IKP[a, q] * Sig[q, b]
                        Tmp[a, b] = s
                for a in range(p):
                    for b in range(p):
                        s = 0.0
                        for q in range(p):
                            s += Tmp[a, q] * IKP[b, q]
                        for kk in range(n):
                            s += s2 * K[a, kk] * K[b, kk]
                        Sig[a, b] = s
                for a in range(p):
                    for b in range(p):
                        Tmp[a, b] = Sig[a, b]
            for a in range(p):
                for b in range(p):
                    Sig[a, b] = 0.5 * (Tmp[a, b] + Tmp[b, a])
        for i in range(n):
            xs[pr, T, i] = x[i]
        tr = 0.0
        for i in range(p):
            tr += Sig[i, i]
        trS[pr, T] = tr
        if store_belief:
            for i in range(p):
                ths[pr, T, i] = th[i]
                for j in range(p):
                    Sigs[pr, T, i, j] = Sig[i, j]
        ep = 0.0
        for i in range(p):
            ep += (th[i] - theta_star[i]) ** 2
            final_theta[pr, i] = th[i]
        final_epar[pr] = math.sqrt(ep)


learn_kernel_fixed = njit(nogil=True, cache=True)(_renamed(learn_kernel.py_func, "learn_kernel_fixed"))
""":func:`learn_kernel` with the small helpers inlined, for size tags that are non-empty tuples."""


@njit(nogil=True, cache=True)
def post_kernel(
    lo,
    hi,
    A_models,
    B_models,
    episode_idx,
    noise,
    A_true,
    B_true,
    Q,
    R,
    P,
    N,
    tag_n,
    tag_m,
    tag_N,
    umin,
    umax,
    xs,
    us,
    stage,
    err,
):  # pragma: no cover - compiled
    """Post-learning closed loop: CE MPC with frozen models, (model, episode) pairs ``lo .. hi-1``.

    ``tag_n, tag_m, tag_N`` as in :func:`learn_kernel` (:data:`post_kernel_fixed` for fixed sizes).
    """
    T = noise.shape[1]
    n = len(tag_n) if len(tag_n) > 0 else A_true.shape[0]
    m = len(tag_m) if len(tag_m) > 0 else B_true.shape[1]
    N = len(tag_N) if len(tag_N) > 0 else N
    d = n + m
    k = N * m
    lb = np.empty(k)
    ub = np.empty(k)
    for kk in range(N):
        for c in range(m):
            lb[kk * m + c] = umin[c]
            ub[kk * m + c] = umax[c]
    Mst = np.zeros((d, d))
    for i in range(n):
        for j in range(n):
            Mst[i, j] = Q[i, j]
    for i in range(m):
        for j in range(m):
            Mst[n + i, n + j] = R[i, j]
    for pr in range(lo, hi):
        e = episode_idx[pr]
        S = _scratch(k)
        Om = np.empty((N + 1, n, n))
        Ga = np.empty((N + 1, n, k))
        H = np.empty((k, k))
        F = np.empty((k, n))
        f = np.empty(k)
        u = np.empty(k)
        st = np.zeros(k, dtype=np.int8)
        x = np.empty(n)
        xn = np.empty(n)
        _prediction(A_models[pr], B_models[pr], n, m, N, Om, Ga)
        # the model is frozen: H once per pair, f = F x per step
        _condense_hf(Om, Ga, Mst, P, n, m, N, H, F, np.empty((k, k)), np.empty((n, k)), np.empty((n, n)))
        for i in range(n):
            x[i] = xs[pr, 0, i]
        err[pr] = ERR_NONE
        for t in range(T):
            for i in range(n):
                xs[pr, t, i] = x[i]
            _apply_f(F, x, k, n, f)
            ok3 = False
            if k == 3:  # the straight-line path; anything it does not certify goes to _boxqp_one
                ok3, r, lv, it = _qp3(H, f, lb, ub, st, u, 1e-12, 1e-10, 10, False, S[2])
                status, pa, c = _OPTIMAL, _P_ACTIVE, 0
            if not ok3:
                status, pa, r, lv, it, c = _boxqp_one(
                    H, f, lb, ub, k, st, u, 1e-12, 1e-10, max(10, 2 * k), 12, False, False, S
                )
            if status == _FAILED:
                err[pr] = ERR_UNCERTIFIED if c == 0 else ERR_TOO_LARGE
            stg = 0.0
            for i in range(n):
                for j in range(n):
                    stg += x[i] * Q[i, j] * x[j]
            for i in range(m):
                us[pr, t, i] = u[i]
                for j in range(m):
                    stg += u[i] * R[i, j] * u[j]
            stage[pr, t] = stg
            for i in range(n):
                s = noise[e, t, i]
                for j in range(n):
                    s += A_true[i, j] * x[j]
                for j in range(m):
                    s += B_true[i, j] * u[j]
                xn[i] = s
            for i in range(n):
                x[i] = xn[i]
        for i in range(n):
            xs[pr, T, i] = x[i]


post_kernel_fixed = njit(nogil=True, cache=True)(_renamed(post_kernel.py_func, "post_kernel_fixed"))
""":func:`post_kernel` with the small helpers inlined, for size tags that are non-empty tuples."""


# ----------------------------------------------------------------------------------------------
# one box QP per call (dualmpc.qp.box.BoxQPWorkspace)
# ----------------------------------------------------------------------------------------------
# slots of the one float64 work array of boxqp_single: options (set once), results (of the last solve), then scratch
W_PD_TOL = 0
W_TOL = 1
W_MAX_ITER = 2
W_MAX_ENUM = 3
W_WANT_LAM = 4
W_NONCONVEX_RAISE = 5
W_WARM = 6  # 1: start from the active set in the work array (every solve resets it to 0); 0: cold start (all free)
W_K = 7  # the number of variables
W_STATUS = 8
W_PATH = 9
W_KKT = 10
W_LAM = 11
W_ITERS = 12
W_OBJECTIVE = 13
W_SCRATCH = 16

# return codes of boxqp_single besides ERR_NONE, ERR_NONCONVEX, ERR_UNCERTIFIED and ERR_TOO_LARGE
ERR_INFINITE_BOUND = 5  # a non-convex QP with an infinite bound (it may be unbounded)
ERR_SHAPE_H = -1  # an argument does not have the workspace's size k
ERR_SHAPE_F = -2
ERR_SHAPE_LB = -3
ERR_SHAPE_UB = -4
ERR_SHAPE_OUT = -5
ERR_INVALID = -6  # H or f not finite, a bound NaN, lb > ub or an empty box (nothing solved)


@njit(cache=True)
def single_layout(k):  # pragma: no cover - compiled
    """The work array of :func:`boxqp_single` for k variables: (length, start of the k int64 face indices in
    int64 units, start of the 2 k int8 states in bytes).

    float64 slots: the ``W_*`` header, then M, Lw, W (k x k each), rhs, sol, target, cand (k each), then the same
    memory viewed as int64 (face indices) and as int8 (the warm start / active set, then the next active set).
    """
    o_int = W_SCRATCH + 3 * k * k + 4 * k
    o_byte = 8 * (o_int + k)
    return o_int + k + (2 * k + 7) // 8, o_int, o_byte


@njit(cache=True)
def boxqp_single(H, f, lb, ub, u, work):  # pragma: no cover - compiled
    """Solve one box QP with the algorithm of :func:`boxqp_batch` (the same ``_boxqp_one``), into ``u``.

    ``work`` (see :func:`single_layout`) holds the options, the results (``W_STATUS`` .. ``W_OBJECTIVE``), the
    warm start (read when ``work[W_WARM]`` is set) that is replaced by the active set of ``u`` (the rule of
    ``dualmpc.qp.box._state_from_u``), and all scratch. One array, because numba's dispatch costs ~0.1 us per array
    argument (0.4 us for these six, 0.6 us for eight); no ``nogil``, which costs another ~0.07 us per call.

    Returns ERR_NONE, ERR_UNCERTIFIED (``u`` is set, status failed), ERR_NONCONVEX, ERR_TOO_LARGE,
    ERR_INFINITE_BOUND, or, with nothing solved, ERR_SHAPE_* when an argument's size is not k and ERR_INVALID for
    data the checks of ``solve_box_qp(validate=True)`` reject (symmetry aside). That check guards the certificate:
    ``_kkt`` drops NaN (``max(0.0, nan)`` is 0.0 in numba), so NaN data would otherwise pass as certified.
    """
    k = int(work[W_K])
    warm = work[W_WARM] != 0.0
    work[W_WARM] = 0.0
    if H.shape[0] != k or H.shape[1] != k:
        return ERR_SHAPE_H
    if f.shape[0] != k:
        return ERR_SHAPE_F
    if lb.shape[0] != k:
        return ERR_SHAPE_LB
    if ub.shape[0] != k:
        return ERR_SHAPE_UB
    if u.shape[0] != k:
        return ERR_SHAPE_OUT
    finite = True  # every bound finite (infinite ones are allowed on convex problems)
    for i in range(k):
        lo = lb[i]
        hi = ub[i]
        if not (math.isfinite(f[i]) and lo <= hi and lo < np.inf and hi > -np.inf):  # False for NaN too
            return ERR_INVALID
        if not (math.isfinite(lo) and math.isfinite(hi)):
            finite = False
        for j in range(k):
            if not math.isfinite(H[i, j]):
                return ERR_INVALID
    _n, o_int, o_byte = single_layout(k)
    kk = k * k
    o = W_SCRATCH
    M = work[o : o + kk].reshape((k, k))
    Lw = work[o + kk : o + 2 * kk].reshape((k, k))
    W = work[o + 2 * kk : o + 3 * kk].reshape((k, k))
    o += 3 * kk
    rhs = work[o : o + k]
    sol = work[o + k : o + 2 * k]
    target = work[o + 2 * k : o + 3 * k]
    cand = work[o + 3 * k : o + 4 * k]
    fidx = work.view(np.int64)[o_int : o_int + k]
    states = work.view(np.int8)
    st = states[o_byte : o_byte + k]
    new = states[o_byte + k : o_byte + 2 * k]
    S = (M, Lw, W, rhs, sol, fidx, new, target, cand)  # the types of _scratch(k): the same compiled _boxqp_one
    if not warm:
        for i in range(k):
            st[i] = 0
    # the numpy path enumerates faces only over a finite box: with an infinite bound the convex fallback skips
    # enumeration and a non-convex problem is an error (told apart from "too large" below)
    max_enum = int(work[W_MAX_ENUM])
    st_, pa, r, lv, it, c = _boxqp_one(
        H, f, lb, ub, k, st, u, work[W_PD_TOL], work[W_TOL], int(work[W_MAX_ITER]), max_enum if finite else -1,
        work[W_WANT_LAM] != 0.0, work[W_NONCONVEX_RAISE] != 0.0, S,
    )  # fmt: skip
    work[W_STATUS] = st_
    work[W_PATH] = pa
    work[W_KKT] = r
    work[W_LAM] = lv
    work[W_ITERS] = it
    if c == ERR_TOO_LARGE and k <= max_enum:
        return ERR_INFINITE_BOUND
    if c != ERR_NONE:
        work[W_OBJECTIVE] = np.nan
        return c
    J = 0.0
    for i in range(k):
        hi = 0.0
        for j in range(k):
            hi += H[i, j] * u[j]
        J += u[i] * (0.5 * hi + f[i])
        st[i] = -1 if u[i] <= lb[i] else (1 if u[i] >= ub[i] else 0)
    work[W_OBJECTIVE] = J
    return ERR_UNCERTIFIED if st_ == _FAILED else ERR_NONE
