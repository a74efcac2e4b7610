"""The compiled box-QP solver: batch, single-problem and closed-loop entry points of one algorithm.

``minimise 1/2 u' H u + f' u  subject to  lb <= u <= ub``, the algorithm of :func:`dualmpc.qp.box.solve_box_qp`:
convexity from the eigenvalues (``want_lam``) or from a Cholesky factorisation with pivots
``> pd_tol * max(1, max|H|)``; the primal-dual active-set iteration (each face by Cholesky of ``H_FF`` and one step
of iterative refinement); the primal active-set fallback with Bland's rule; face enumeration (non-convex problems,
the fallback's last resort and ``force_enum``); the certificate ``kkt <= tol`` on the relative residual of
:func:`dualmpc.qp.box.kkt_residual` (decision D-CERTIFIED in docs/decisions.md).

Entry points, all on :func:`solve_list` (any k) and :func:`qp3` (k = 3):

* :func:`boxqp_range`: problems ``a0 .. a1 - 1`` of a flat batch into preallocated outputs
  (:func:`dualmpc.qp.box.solve_box_qp`'s compiled path hands blocks of one batch to its threads);
* :func:`boxqp_single`: one problem per call, everything in one work array (:class:`dualmpc.qp.box.BoxQPWorkspace`);
* the closed-loop kernels (:mod:`dualmpc._numba.closed_loop`) call :func:`qp3` and :func:`solve_list` themselves,
  with ``keep``: each QP warm-started from its previous step.

Problems are addressed by index (``H[b, i, j]`` for ``H`` of shape (nb, k, k); a single problem is an array of
shape (1, k, k) with b = 0), and the paths that solve most problems (the convex one, the enumeration) are written
out in the loop bodies: in numba every array argument of a call costs a reference-count increment and decrement
(atomic, and contended when two threads share the batch arrays), ~15 ns each, more than the arithmetic of a
3-variable QP. The helpers with array arguments serve the rare paths (the primal fallback, the eigenvalues by
Jacobi rotations). Further:

* k = 3 (the paper's QP) runs the primal-dual iteration in straight-line code on scalars (:func:`_pdas3`), with
  one branch on the number of free variables per iteration in place of a dozen loops whose trip counts change with
  the face, so that its cost is close to the latency of its divisions and square roots;
* the Cholesky factor of the convexity test is the first face of a cold start (all variables free), and every
  face keeps the rows of the previous face's factor that it shares (the leading ones), instead of factorising
  anew (:func:`_chol_rows`: the same entries by the same operations);
* ``H u`` of the last active-set classification gives the KKT residual and the objective.

Non-finite data: the residual propagates NaN (numba's ``max(0.0, nan)`` is 0.0, so a residual built on ``max``
could drop it and NaN data come back certified), and a residual whose scale ``1 + max|f| + max|H u|`` is not finite
is NaN as well (a finite residual divided by an infinite scale would be 0). A NaN residual is never ``<= tol``:
such a problem is ``STATUS_FAILED``. When no face qualifies in the enumeration (only possible for non-finite data)
the minimiser is NaN. The primal fallback's target starts at 0 for every problem, so no result depends on the
blocks a batch is cut into.
"""

# mypy: allow-untyped-defs

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dualmpc._codes import (
    ERR_INFINITE_BOUND,
    ERR_INVALID,
    ERR_NONCONVEX,
    ERR_NONE,
    ERR_SHAPE_F,
    ERR_SHAPE_H,
    ERR_SHAPE_LB,
    ERR_SHAPE_OUT,
    ERR_SHAPE_UB,
    ERR_TOO_LARGE,
    ERR_UNCERTIFIED,
    FEAS_TOL,
    FLAG_FAILED,
    FLAG_NONCONVEX,
    FLAG_TOO_LARGE,
    PATH_ACTIVE_SET,
    PATH_ENUMERATION,
    PATH_FALLBACK,
    STATUS_FAILED,
    STATUS_GLOBAL,
    STATUS_OPTIMAL,
    W_ITERS,
    W_K,
    W_KKT,
    W_LAM,
    W_MAX_ENUM,
    W_MAX_ITER,
    W_NONCONVEX_RAISE,
    W_OBJECTIVE,
    W_PATH,
    W_PD_TOL,
    W_SCRATCH,
    W_STATUS,
    W_TOL,
    W_WANT_LAM,
    W_WARM,
)
from dualmpc._numba.linalg import eig3, eig_min_max, nmax


# ----------------------------------------------------------------------------------------------------------------------
# small dense linear algebra on problem b of the batch (L: flat scratch with row stride k)
@njit(cache=True, nogil=True)
def _chol_rows(H, b, fidx, m, nf, L, k, thr):  # pragma: no cover - compiled
    """Rows m .. nf - 1 of the lower Cholesky factor of H[b][F, F] (F = fidx[:nf]) into L, rows < m given.

    Column by column, as :func:`dualmpc._numba.linalg.chol`: each entry ``(H_ij - sum_{q<j} L_iq L_jq) / L_jj`` (q ascending) by the
    same operations in the same order, so the factor is the same bit for bit; rows < m depend only on F[:m], so they
    can be kept from the factor of another face with the same first m free variables. (Within a column the rows
    are independent, which keeps the dependency chains short; a row-by-row order would chain every entry of a row
    through a division.) Returns nf, or the column whose pivot is not > thr (the rows before it are valid).
    """
    for j in range(nf):
        rj = j * k
        if j >= m:
            s = H[b, fidx[j], fidx[j]]
            for q in range(j):
                s -= L[rj + q] * L[rj + q]
            if not s > thr:
                return j
            L[rj + j] = math.sqrt(s)
        d = L[rj + j]
        cj = fidx[j]
        for i in range(max(j + 1, m), nf):
            ri = i * k
            s2 = H[b, fidx[i], cj]
            for q in range(j):
                s2 -= L[ri + q] * L[rj + q]
            L[ri + j] = s2 / d
    return nf


@njit(cache=True, nogil=True)
def _chol_free(H, b, fidx, nf, L, k, thr):  # pragma: no cover - compiled
    """Lower Cholesky factor of H[b][F, F] (F = fidx[:nf]) into L; False when a pivot is not > thr."""
    return _chol_rows(H, b, fidx, 0, nf, L, k, thr) == nf


@njit(cache=True, nogil=True)
def _tri_solve(L, k, nf, v):  # pragma: no cover - compiled
    """v <- (L L')^{-1} v in place (forward, then back substitution)."""
    for i in range(nf):
        ri = i * k
        s = v[i]
        for q in range(i):
            s -= L[ri + q] * v[q]
        v[i] = s / L[ri + i]
    for i in range(nf - 1, -1, -1):
        s = v[i]
        for q in range(i + 1, nf):
            s -= L[q * k + i] * v[q]
        v[i] = s / L[i * k + i]


@njit(cache=True, nogil=True)
def _solve_refined(H, b, fidx, nf, L, k, rhs, sol):  # pragma: no cover - compiled
    """sol <- H_FF^{-1} rhs with one step of iterative refinement (rhs is overwritten by the correction)."""
    for a in range(nf):
        sol[a] = rhs[a]
    _tri_solve(L, k, nf, sol)
    for a in range(nf):
        ia = fidx[a]
        r = rhs[a]
        for c in range(nf):
            r -= H[b, ia, fidx[c]] * sol[c]
        rhs[a] = r
    _tri_solve(L, k, nf, rhs)
    for a in range(nf):
        sol[a] = sol[a] + rhs[a]


@njit(cache=True, nogil=True)
def _face_rhs(H, f, b, k, st, x, fidx, nf, rhs):  # pragma: no cover - compiled
    """rhs_a = -f_i - sum over the fixed j of H_ij x_j, for the free i = fidx[a]."""
    for a in range(nf):
        i = fidx[a]
        r = -f[b, i]
        if nf < k:
            for j in range(k):
                t = H[b, i, j] * x[j]
                r -= t if st[j] != 0 else 0.0  # r - 0.0 is r, bit for bit: the free j are skipped
        rhs[a] = r


@njit(cache=True, nogil=True)
def _face(lb, ub, b, k, st, x, fidx):  # pragma: no cover - compiled
    """Set the fixed variables of face st to their bounds; the free ones into fidx; returns their number."""
    nf = 0
    for i in range(k):  # without branches (selects): faces change from problem to problem
        s = st[i]
        x[i] = lb[b, i] if s < 0 else (ub[b, i] if s > 0 else x[i])
        fidx[nf] = i
        nf += 1 if s == 0 else 0
    return nf


@njit(cache=True, nogil=True)
def _solve_face(H, f, lb, ub, b, k, st, x, L, rhs, sol, fidx):  # pragma: no cover - compiled
    """Minimise over face st into x; False if H_FF is not positive definite."""
    nf = _face(lb, ub, b, k, st, x, fidx)
    if nf == 0:
        return True
    _face_rhs(H, f, b, k, st, x, fidx, nf, rhs)
    if not _chol_free(H, b, fidx, nf, L, k, 0.0):
        return False
    _solve_refined(H, b, fidx, nf, L, k, rhs, sol)
    for a in range(nf):
        x[fidx[a]] = sol[a]
    return True


@njit(cache=True, nogil=True)
def _matvec(H, b, k, x, hu):  # pragma: no cover - compiled
    """hu = H[b] x (each entry summed from 0 in column order)."""
    for i in range(k):
        s = 0.0
        for j in range(k):
            s += H[b, i, j] * x[j]
        hu[i] = s


@njit(cache=True, nogil=True)
def _kkt_term(xi, lo, hi, hui, fi):  # pragma: no cover - compiled
    """One variable's term of the KKT residual: its bound violation or wrong-signed / nonzero gradient."""
    g = hui + fi
    at_lb = xi <= lo
    at_ub = xi >= hi
    if at_lb and at_ub:
        r = 0.0
    elif at_lb:
        r = nmax(-g, 0.0)
    elif at_ub:
        r = nmax(g, 0.0)
    else:
        r = abs(g)
    return nmax(r, nmax(nmax(lo - xi, xi - hi), 0.0))


@njit(cache=True, nogil=True)
def _residual(f, lb, ub, b, k, x, hu):  # pragma: no cover - compiled
    """Relative KKT residual of x given hu = H x (:func:`dualmpc.qp.box.kkt_residual`), NaN-propagating (module docstring)."""
    res = 0.0
    fmax = 0.0
    humax = 0.0
    for i in range(k):
        fi = f[b, i]
        humax = nmax(humax, abs(hu[i]))
        fmax = nmax(fmax, abs(fi))
        res = nmax(res, _kkt_term(x[i], lb[b, i], ub[b, i], hu[i], fi))
    return _scaled(res, fmax, humax)


@njit(cache=True, nogil=True)
def _scaled(res, fmax, humax):  # pragma: no cover - compiled
    """res / (1 + max|f| + max|H u|); NaN when that scale is not finite."""
    scale = 1.0 + fmax + humax
    if not scale < np.inf:  # infinite or NaN
        return np.nan
    return res / scale


# ----------------------------------------------------------------------------------------------------------------------
# the three solution methods
@njit(cache=True, nogil=True)
def _active_set(H, f, lb, ub, b, k, x, st, max_iter, tgt, L, rhs, sol, fidx):  # pragma: no cover - compiled
    """Primal active-set method from the point x (clipped), Bland's rule on release; returns iterations.

    ``tgt`` starts at 0 for every problem, so that a face whose factorisation fails (which leaves its free entries
    as they were) cannot carry numbers over from another problem of the block.
    """
    for i in range(k):
        tgt[i] = 0.0
        x[i] = min(max(x[i], lb[b, i]), ub[b, i])
        st[i] = -1 if x[i] <= lb[b, i] else (1 if x[i] >= ub[b, i] else 0)
    for it in range(1, max_iter + 1):
        _solve_face(H, f, lb, ub, b, k, st, tgt, L, rhs, sol, fidx)
        pmax = 0.0
        umax = 0.0
        for i in range(k):
            pmax = max(pmax, abs(tgt[i] - x[i]))
            umax = max(umax, abs(x[i]))
        if pmax <= 1e-15 * (1.0 + umax):
            release = -1
            for i in range(k):
                if st[i] != 0 and lb[b, i] < ub[b, i]:
                    g = f[b, i]
                    for j in range(k):
                        g += H[b, i, j] * x[j]
                    mult = g if st[i] < 0 else -g
                    if mult < 0.0:
                        release = i
                        break
            if release < 0:
                return it
            st[release] = 0
            continue
        step = np.inf
        jblk = -1
        for i in range(k):
            if st[i] == 0:
                p = tgt[i] - x[i]
                if p < 0:
                    s = (lb[b, i] - x[i]) / p
                elif p > 0:
                    s = (ub[b, i] - x[i]) / p
                else:
                    continue
                if s < step:
                    step = s
                    jblk = i
        alpha = min(1.0, step)
        if alpha < 1.0:
            downward = tgt[jblk] < x[jblk]
            for i in range(k):
                x[i] = x[i] + alpha * (tgt[i] - x[i])
            if downward:
                x[jblk] = lb[b, jblk]
                st[jblk] = -1
            else:
                x[jblk] = ub[b, jblk]
                st[jblk] = 1
        else:
            for i in range(k):
                x[i] = tgt[i]
    return max_iter


@njit(cache=True, nogil=True)
def _enumerate(H, f, lb, ub, b, k, pd_tol, best, cand, L, rhs, sol, fidx, pidx):  # pragma: no cover - compiled
    """Exact global minimiser over the box by enumerating its faces into best (NaN if no face qualifies).

    The face order of the numpy path (:func:`dualmpc.qp.box._enumerate`): free sets by
    ``itertools.product`` order (variable i free when bit k - 1 - i of the mask is set), a free set skipped when
    the Cholesky pivots of H_FF are not > pd_tol * max(1, max|H|), the fixed variables' bound choices with the
    first fixed variable most significant, a face's stationary point kept when within FEAS_TOL of the box (then
    clipped to it), and the first candidate of least objective kept. Consecutive free sets share their leading
    free variables, whose factor rows are kept (``_chol_rows``).
    """
    hscale = 1.0
    for i in range(k):
        for j in range(k):
            hscale = max(hscale, abs(H[b, i, j]))
    thr = pd_tol * hscale
    for i in range(k):
        best[i] = np.nan
    best_J = np.inf
    nvalid = 0  # valid rows of L, the factor of the free set pidx[:nvalid]
    for mask in range(1 << k):
        nfree = 0
        for i in range(k):
            if (mask >> (k - 1 - i)) & 1:
                fidx[nfree] = i
                nfree += 1
        if nfree:
            # the factor of H_FF, rows shared with the previous free set kept (_chol_rows, written out: no arrays
            # are passed to functions inside these loops)
            m = 0
            top = min(nfree, nvalid)
            while m < top and fidx[m] == pidx[m]:
                m += 1
            nvalid = nfree
            for j in range(nfree):
                rj = j * k
                cj = fidx[j]
                if j >= m:
                    sd = H[b, cj, cj]
                    for q in range(j):
                        sd -= L[rj + q] * L[rj + q]
                    if not sd > thr:
                        nvalid = j
                        break
                    L[rj + j] = math.sqrt(sd)
                dj = L[rj + j]
                for i in range(max(j + 1, m), nfree):
                    ri = i * k
                    s2 = H[b, fidx[i], cj]
                    for q in range(j):
                        s2 -= L[ri + q] * L[rj + q]
                    L[ri + j] = s2 / dj
            for a in range(nfree):
                pidx[a] = fidx[a]
            if nvalid < nfree:
                continue
        nfix = k - nfree
        for combo in range(1 << nfix):
            pos = 0
            for i in range(k):
                if not (mask >> (k - 1 - i)) & 1:
                    bit = (combo >> (nfix - 1 - pos)) & 1
                    cand[i] = ub[b, i] if bit else lb[b, i]
                    pos += 1
            if nfree:
                for a in range(nfree):
                    i = fidx[a]
                    r = -f[b, i]
                    for j in range(k):
                        if not (mask >> (k - 1 - j)) & 1:
                            r -= H[b, i, j] * cand[j]
                    rhs[a] = r
                # solve, the residual of the reduced system, its correction (_solve_refined)
                for a in range(nfree):
                    sol[a] = rhs[a]
                for i in range(nfree):
                    ri = i * k
                    sv = sol[i]
                    for q in range(i):
                        sv -= L[ri + q] * sol[q]
                    sol[i] = sv / L[ri + i]
                for i in range(nfree - 1, -1, -1):
                    sv = sol[i]
                    for q in range(i + 1, nfree):
                        sv -= L[q * k + i] * sol[q]
                    sol[i] = sv / L[i * k + i]
                for a in range(nfree):
                    ia = fidx[a]
                    ra = rhs[a]
                    for cc in range(nfree):
                        ra -= H[b, ia, fidx[cc]] * sol[cc]
                    rhs[a] = ra
                for i in range(nfree):
                    ri = i * k
                    sv = rhs[i]
                    for q in range(i):
                        sv -= L[ri + q] * rhs[q]
                    rhs[i] = sv / L[ri + i]
                for i in range(nfree - 1, -1, -1):
                    sv = rhs[i]
                    for q in range(i + 1, nfree):
                        sv -= L[q * k + i] * rhs[q]
                    rhs[i] = sv / L[i * k + i]
                for a in range(nfree):
                    sol[a] = sol[a] + rhs[a]
                ok = True
                for a in range(nfree):
                    i = fidx[a]
                    val = sol[a]
                    lo = lb[b, i]
                    hi = ub[b, i]
                    tol = FEAS_TOL * (1.0 + max(abs(lo), abs(hi)))
                    if val < lo - tol or val > hi + tol:
                        ok = False
                        break
                    cand[i] = min(max(val, lo), hi)
                if not ok:
                    continue
            J = 0.0
            for i in range(k):
                hi_ = 0.0
                for j in range(k):
                    hi_ += H[b, i, j] * cand[j]
                J += cand[i] * (0.5 * hi_ + f[b, i])
            if J < best_J:
                best_J = J
                for i in range(k):
                    best[i] = cand[i]
    return best_J


# ----------------------------------------------------------------------------------------------------------------------
# k = 3: the common case, a convex problem that the primal-dual iteration certifies, on scalars
@njit(cache=True, nogil=True)
def _pdas3(hh, ff, lo, hi, s0, s1, s2, max_iter, factored, fac):  # pragma: no cover - compiled
    """The primal-dual active-set iteration for k = 3 from face (s0, s1, s2) and x = 0, in straight-line code on scalars, bit for bit.

    ``hh`` = H row by row, ``ff``, ``lo``, ``hi`` = f, lb, ub (tuples: no arrays, hence no reference counting per
    call). The same operations in the same order as the primal-dual loop of :func:`solve_list`, with one branch on the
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
        # classify: g summed from f, hu from 0 (as solve_list)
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
def _qp3s(hh, ff, lo, hi, s0, s1, s2, pd_tol, tol, max_iter, want_lam, elo, ehi):  # pragma: no cover - compiled
    """:func:`qp3` on scalars: ``hh`` = H row by row, ``ff``, ``lo``, ``hi`` = f, lb, ub (tuples), ``elo``, ``ehi``
    the smallest and largest eigenvalue of H when ``want_lam`` (else unused). No array arguments, so inlining it
    into a loop over problems adds no reference counting there."""
    h00, h01, h02, h10, h11, h12, h20, h21, h22 = hh
    lv = np.nan
    d0 = d1 = d2 = l10 = l20 = l21 = 1.0
    factored = False
    if want_lam:
        lv = elo
        ok = elo > pd_tol * max(1.0, max(abs(elo), abs(ehi)))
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
    x0 = x1 = x2 = u0 = u1 = u2 = r = 0.0
    it = 0
    if ok:
        factored = factored and s0 == 0 and s1 == 0 and s2 == 0
        f0, f1, f2 = ff
        lo0, lo1, lo2 = lo
        hi0, hi1, hi2 = hi
        it, conv, x0, x1, x2, u0, u1, u2 = _pdas3(
            hh, ff, lo, hi, s0, s1, s2, max_iter, factored, (d0, d1, d2, l10, l20, l21)
        )
        ok = conv
        if ok:
            humax = nmax(nmax(nmax(0.0, abs(u0)), abs(u1)), abs(u2))
            fmax = nmax(nmax(nmax(0.0, abs(f0)), abs(f1)), abs(f2))
            res = nmax(0.0, _kkt_term(x0, lo0, hi0, u0, f0))
            res = nmax(res, _kkt_term(x1, lo1, hi1, u1, f1))
            res = nmax(res, _kkt_term(x2, lo2, hi2, u2, f2))
            r = _scaled(res, fmax, humax)
            ok = r <= tol
    return ok, it, r, lv, x0, x1, x2, u0, u1, u2


@njit(cache=True, nogil=True, inline="always")
def qp3(H, f, lb, ub, b, s0, s1, s2, pd_tol, tol, max_iter, want_lam, W):  # pragma: no cover - compiled
    """Problem b of size 3 if it is convex and the primal-dual iteration certifies it, on scalars.

    The convexity test of :func:`solve_list` (the Cholesky factor with pivots > pd_tol * max(1, max|H|), or the
    eigenvalues; ``W``: 9 entries of scratch for Jacobi rotations), its iteration from the face (s0, s1, s2) and
    x = 0 (:func:`_pdas3`) and its certificate, the same operations in the same order. Inlined.

    Returns
    -------
    tuple
        (solved, iterations, residual, lambda_min, x0, x1, x2, hu0, hu1, hu2), hu = H x. When ``solved`` is False
        (not convex, not converged or not certified) the caller solves the problem by :func:`solve_list`, which
        takes the same steps and goes on from there; ``lambda_min`` is then NaN or the eigenvalue it found.
    """
    hh = (H[b, 0, 0], H[b, 0, 1], H[b, 0, 2], H[b, 1, 0], H[b, 1, 1], H[b, 1, 2], H[b, 2, 0], H[b, 2, 1], H[b, 2, 2])
    elo = ehi = np.nan
    if want_lam:
        elo, ehi = eig3(hh[0], hh[4], hh[8], hh[1], hh[2], hh[5])
        if math.isnan(elo):  # near-repeated eigenvalues: Jacobi rotations
            elo, ehi = eig_min_max(H, b, 3, W)
    return _qp3s(
        hh, (f[b, 0], f[b, 1], f[b, 2]), (lb[b, 0], lb[b, 1], lb[b, 2]), (ub[b, 0], ub[b, 1], ub[b, 2]),
        s0, s1, s2, pd_tol, tol, max_iter, want_lam, elo, ehi,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------------
# any k, every path
@njit(cache=True, nogil=True)
def scratch(k):  # pragma: no cover - compiled
    """The scratch arrays of :func:`solve_list` for k variables: (L, W, hu, rhs, sol, tgt, cand, fidx, pidx, x, st)."""
    return (
        np.empty(k * k),
        np.empty(k * k),
        np.empty(k),
        np.empty(k),
        np.empty(k),
        np.empty(k),
        np.empty(k),
        np.empty(k, dtype=np.int64),
        np.empty(k, dtype=np.int64),
        np.empty(k),
        np.empty(k, dtype=np.int8),
    )


@njit(cache=True, nogil=True)
def solve_list(
    H, f, lb, ub, warm, use_warm, todo, n, S, pd_tol, tol, max_iter, max_enum, want_lam, nonconvex_raise, force_enum,
    keep, u, objective, status, path, kkt, lam, iters, code, active,
):  # fmt: skip  # pragma: no cover - compiled
    """Solve problems ``todo[:n]`` of ``H (nb, k, k)``, ``f, lb, ub (nb, k)`` by every path, writing their outputs.

    The loop over problems is inside (a call per problem would pass a dozen arrays, a reference-count pair each,
    ~15 ns, more than a small QP's arithmetic); one problem is a call with ``n = 1``.

    Parameters
    ----------
    H, f, lb, ub : ndarray
        The problems (float64, indexed ``[b, ...]``).
    warm : int8 (nb, k), or any (n, k) int8 array when ``use_warm`` is False
        The faces the primal-dual iteration starts from (-1, 0, +1); else all free.
    todo : int64 (>= n,)
        The problems to solve.
    S : tuple
        :func:`scratch` of size k.
    pd_tol, tol, max_iter, max_enum, want_lam, nonconvex_raise, force_enum
        Convexity threshold, certificate threshold, primal-dual iterations, largest k for enumeration,
        convexity from the eigenvalues (and lambda_min reported), raise on a non-convex problem, and
        ``method="enumerate"`` (the caller sets ``want_lam`` with it).
    keep : bool
        False: a cold solve from x = 0, and ``active`` the active set of ``u`` (the rule of
        ``dualmpc.qp.box._state_from_u``). True, the closed loop's warm start: x starts from ``u[b]`` (where the
        primal fallback starts if a face factorisation stops the primal-dual iteration), ``active[b]`` becomes the
        face that iteration settled on (path active set) or else the active set of ``u``, and ``u[b]`` and
        ``active[b]`` are left as they were for a problem not solved (``code`` set). ``active`` may be ``warm``.
    u (nb, k), objective, kkt, lam (nb,) float64; status, path, code (nb,) int8; iters (nb,) int32; active (nb, k)
    int8
        Outputs; ``code`` ERR_NONE, ERR_NONCONVEX or ERR_TOO_LARGE (then nothing is solved: status failed, ``kkt``
        and ``objective`` NaN, and without ``keep`` u = 0).

    Returns
    -------
    int
        The FLAG_* bits of what occurred.
    """
    L, W, hu, rhs, sol, tgt, cand, fidx, pidx, x, st = S
    k = f.shape[1]
    flags = 0
    for t in range(n):
        b = todo[t]
        for i in range(k):
            x[i] = u[b, i] if keep else 0.0
            st[i] = warm[b, i] if use_warm else 0
        lv = np.nan
        convex = False
        c = ERR_NONE
        it = 0
        r = np.nan
        sta = STATUS_FAILED
        pa = PATH_ENUMERATION
        nvalid = 0  # valid rows of L, the Cholesky factor of the face pidx[:nvalid]
        for i in range(k):
            pidx[i] = i
        if want_lam:
            lo, hi = eig_min_max(H, b, k, W)
            lv = lo
            convex = lo > pd_tol * max(1.0, max(abs(lo), abs(hi)))
        elif not force_enum:
            # the convexity test: the Cholesky factor of the whole H[b], pivots > pd_tol * max(1, max|H|)
            # (as _chol_rows; written out here and below: no arrays are passed to functions on this path)
            hmax = 1.0
            for i in range(k):
                for j in range(k):
                    hmax = max(hmax, abs(H[b, i, j]))
            thr = pd_tol * hmax
            convex = True
            for j in range(k):
                rj = j * k
                sd = H[b, j, j]
                for q in range(j):
                    sd -= L[rj + q] * L[rj + q]
                if not sd > thr:
                    convex = False
                    break
                L[rj + j] = math.sqrt(sd)
                dj = L[rj + j]
                for i in range(j + 1, k):
                    ri = i * k
                    s2 = H[b, i, j]
                    for q in range(j):
                        s2 -= L[ri + q] * L[rj + q]
                    L[ri + j] = s2 / dj
            if convex:
                nvalid = k  # the factor of the all-free face: a cold start's first
        if force_enum:
            _enumerate(H, f, lb, ub, b, k, pd_tol, x, cand, L, rhs, sol, fidx, pidx)
            _matvec(H, b, k, x, hu)
            r = _residual(f, lb, ub, b, k, x, hu)
            sta = (STATUS_OPTIMAL if convex else STATUS_GLOBAL) if r <= tol else STATUS_FAILED
        elif convex:
            # the primal-dual active-set iteration from the face st
            conv = False
            it = max_iter
            for itr in range(max_iter):
                # the face: fixed variables to their bounds (selects, no branches), the free ones into fidx
                nf = 0
                for i in range(k):
                    si = st[i]
                    x[i] = lb[b, i] if si < 0 else (ub[b, i] if si > 0 else x[i])
                    fidx[nf] = i
                    nf += 1 if si == 0 else 0
                if nf:
                    # rhs_a = -f_i - sum over the fixed j of H_ij x_j (r - 0.0 is r bit for bit: free j skipped)
                    for a in range(nf):
                        i = fidx[a]
                        ra = -f[b, i]
                        if nf < k:
                            for j in range(k):
                                tj = H[b, i, j] * x[j]
                                ra -= tj if st[j] != 0 else 0.0
                        rhs[a] = ra
                    # the factor of H_FF: rows shared with the previous face kept (_chol_rows)
                    m = 0
                    top = min(nf, nvalid)
                    while m < top and fidx[m] == pidx[m]:
                        m += 1
                    nvalid = nf
                    for j in range(nf):
                        rj = j * k
                        cj = fidx[j]
                        if j >= m:
                            sd = H[b, cj, cj]
                            for q in range(j):
                                sd -= L[rj + q] * L[rj + q]
                            if not sd > 0.0:
                                nvalid = j
                                break
                            L[rj + j] = math.sqrt(sd)
                        dj = L[rj + j]
                        for i in range(max(j + 1, m), nf):
                            ri = i * k
                            s2 = H[b, fidx[i], cj]
                            for q in range(j):
                                s2 -= L[ri + q] * L[rj + q]
                            L[ri + j] = s2 / dj
                    for a in range(nf):
                        pidx[a] = fidx[a]
                    if nvalid < nf:
                        it = itr + 1
                        break
                    # solve, the residual of the reduced system, its correction (_solve_refined)
                    for a in range(nf):
                        sol[a] = rhs[a]
                    for i in range(nf):
                        ri = i * k
                        sv = sol[i]
                        for q in range(i):
                            sv -= L[ri + q] * sol[q]
                        sol[i] = sv / L[ri + i]
                    for i in range(nf - 1, -1, -1):
                        sv = sol[i]
                        for q in range(i + 1, nf):
                            sv -= L[q * k + i] * sol[q]
                        sol[i] = sv / L[i * k + i]
                    for a in range(nf):
                        ia = fidx[a]
                        ra = rhs[a]
                        for cc in range(nf):
                            ra -= H[b, ia, fidx[cc]] * sol[cc]
                        rhs[a] = ra
                    for i in range(nf):
                        ri = i * k
                        sv = rhs[i]
                        for q in range(i):
                            sv -= L[ri + q] * rhs[q]
                        rhs[i] = sv / L[ri + i]
                    for i in range(nf - 1, -1, -1):
                        sv = rhs[i]
                        for q in range(i + 1, nf):
                            sv -= L[q * k + i] * rhs[q]
                        rhs[i] = sv / L[i * k + i]
                    for a in range(nf):
                        x[fidx[a]] = sol[a] + rhs[a]
                # classify: w = x - g / diag(H), g summed from f; hu = H x summed from 0
                same = True
                for i in range(k):
                    g = f[b, i]
                    sx = 0.0
                    for j in range(k):
                        hx = H[b, i, j] * x[j]
                        g += hx
                        sx += hx
                    hu[i] = sx
                    w = x[i] - g / H[b, i, i]
                    sc = -1 if w < lb[b, i] else (1 if w > ub[b, i] else 0)
                    same = same and sc == st[i]
                    st[i] = sc
                if same:
                    it = itr + 1
                    conv = True
                    break
            if conv:  # the residual (_residual) from hu of the last classification
                res = 0.0
                fmax = 0.0
                humax = 0.0
                for i in range(k):
                    fi = f[b, i]
                    humax = nmax(humax, abs(hu[i]))
                    fmax = nmax(fmax, abs(fi))
                    res = nmax(res, _kkt_term(x[i], lb[b, i], ub[b, i], hu[i], fi))
                r = _scaled(res, fmax, humax)
            sta = STATUS_OPTIMAL
            pa = PATH_ACTIVE_SET
            if not (conv and r <= tol):
                it += _active_set(H, f, lb, ub, b, k, x, st, 50 * k + 50, tgt, L, rhs, sol, fidx)
                _matvec(H, b, k, x, hu)
                r = _residual(f, lb, ub, b, k, x, hu)
                pa = PATH_FALLBACK
                if not r <= tol and k <= max_enum:
                    _enumerate(H, f, lb, ub, b, k, pd_tol, tgt, cand, L, rhs, sol, fidx, pidx)
                    _matvec(H, b, k, tgt, hu)
                    re = _residual(f, lb, ub, b, k, tgt, hu)
                    if re < r:
                        for i in range(k):
                            x[i] = tgt[i]
                        r = re
                    else:
                        _matvec(H, b, k, x, hu)
                if not r <= tol:
                    sta = STATUS_FAILED
        elif nonconvex_raise:
            c = ERR_NONCONVEX
        elif k > max_enum:
            c = ERR_TOO_LARGE
        else:
            _enumerate(H, f, lb, ub, b, k, pd_tol, x, cand, L, rhs, sol, fidx, pidx)
            _matvec(H, b, k, x, hu)
            r = _residual(f, lb, ub, b, k, x, hu)
            sta = STATUS_GLOBAL if r <= tol else STATUS_FAILED
        J = np.nan
        if c == ERR_NONE:
            J = 0.0
            for i in range(k):
                J += x[i] * (0.5 * hu[i] + f[b, i])
        J = np.nan
        if c == ERR_NONE:
            J = 0.0
            for i in range(k):
                J += x[i] * (0.5 * hu[i] + f[b, i])
        else:
            flags |= FLAG_NONCONVEX if c == ERR_NONCONVEX else FLAG_TOO_LARGE
        if sta == STATUS_FAILED:
            flags |= FLAG_FAILED
        if c == ERR_NONE or not keep:
            face = keep and pa == PATH_ACTIVE_SET
            for i in range(k):
                xi = x[i]
                u[b, i] = xi
                active[b, i] = st[i] if face else (-1 if xi <= lb[b, i] else (1 if xi >= ub[b, i] else 0))
        objective[b] = J
        status[b] = sta
        path[b] = pa
        kkt[b] = r
        lam[b] = lv
        iters[b] = it
        code[b] = c
    return flags


@njit(cache=True, nogil=True)
def _solve3(
    H, f, lb, ub, warm, use_warm, a0, a1, pd_tol, tol, max_iter, want_lam,
    u, objective, status, path, kkt, lam, iters, code, active, todo,
):  # fmt: skip  # pragma: no cover - compiled
    """k = 3: solve problems a0 .. a1 - 1 that :func:`qp3` settles, writing their outputs; list the others in
    ``todo`` (for :func:`solve_list`, which solves them from the start, the same way); return how many were
    listed."""
    n = 0
    W = np.empty(9)
    for b in range(a0, a1):
        s0 = s1 = s2 = 0
        if use_warm:
            s0 = warm[b, 0]
            s1 = warm[b, 1]
            s2 = warm[b, 2]
        # the problem as scalars (an array argument of the inlined qp3 would cost reference counting per problem)
        hh = (
            H[b, 0, 0], H[b, 0, 1], H[b, 0, 2], H[b, 1, 0], H[b, 1, 1], H[b, 1, 2], H[b, 2, 0], H[b, 2, 1], H[b, 2, 2]
        )  # fmt: skip
        ff = (f[b, 0], f[b, 1], f[b, 2])
        lo3 = (lb[b, 0], lb[b, 1], lb[b, 2])
        hi3 = (ub[b, 0], ub[b, 1], ub[b, 2])
        elo = ehi = np.nan
        if want_lam:
            elo, ehi = eig3(hh[0], hh[4], hh[8], hh[1], hh[2], hh[5])
            if math.isnan(elo):  # near-repeated eigenvalues: Jacobi rotations
                elo, ehi = eig_min_max(H, b, 3, W)
        ok, it, r, lv, x0, x1, x2, u0, u1, u2 = _qp3s(
            hh, ff, lo3, hi3, s0, s1, s2, pd_tol, tol, max_iter, want_lam, elo, ehi
        )
        if ok:
            lo0, lo1, lo2 = lo3
            hi0, hi1, hi2 = hi3
            u[b, 0] = x0
            u[b, 1] = x1
            u[b, 2] = x2
            J = 0.0
            J += x0 * (0.5 * u0 + f[b, 0])
            J += x1 * (0.5 * u1 + f[b, 1])
            J += x2 * (0.5 * u2 + f[b, 2])
            objective[b] = J
            active[b, 0] = -1 if x0 <= lo0 else (1 if x0 >= hi0 else 0)
            active[b, 1] = -1 if x1 <= lo1 else (1 if x1 >= hi1 else 0)
            active[b, 2] = -1 if x2 <= lo2 else (1 if x2 >= hi2 else 0)
            status[b] = STATUS_OPTIMAL
            path[b] = PATH_ACTIVE_SET
            kkt[b] = r
            lam[b] = lv
            iters[b] = it
            code[b] = ERR_NONE
        else:
            todo[n] = b
            n += 1
    return n


# ----------------------------------------------------------------------------------------------------------------------
# the batch kernel
@njit(cache=True, nogil=True)
def boxqp_range(
    H, f, lb, ub, warm, use_warm, a0, a1, pd_tol, tol, max_iter, max_enum, want_lam, nonconvex_raise, force_enum,
    u, objective, status, path, kkt, lam, iters, code, active,
):  # fmt: skip  # pragma: no cover - compiled
    """Solve problems ``a0 .. a1 - 1`` of the flat batch into rows ``a0 .. a1 - 1`` of the outputs.

    Parameters
    ----------
    H : float64 (nb, k, k); f, lb, ub : float64 (nb, k)
        The problems (finite bounds: the callers send infinite ones to the numpy path).
    warm : int8 (nb, k), or any (n, k) int8 array when ``use_warm`` is False
        Warm-start active sets (-1, 0, +1), read only.
    pd_tol, tol, max_iter, max_enum, want_lam, nonconvex_raise, force_enum
        As :func:`solve_list`.
    u (nb, k), objective, kkt, lam (nb,) float64; status, path, code (nb,) int8; iters (nb,) int32; active (nb, k)
    int8
        Outputs. ``active`` is the rule of ``dualmpc.qp.box._state_from_u`` on ``u``; ``code`` ERR_NONE,
        ERR_NONCONVEX or ERR_TOO_LARGE (with ``status`` failed, ``u`` 0 and ``kkt``, ``objective`` NaN).

    Returns
    -------
    int
        The FLAG_* bits of what occurred in the block.
    """
    k = f.shape[1]
    if k == 3 and not force_enum:
        todo = np.empty(max(0, a1 - a0), dtype=np.int64)
        n = _solve3(
            H, f, lb, ub, warm, use_warm, a0, a1, pd_tol, tol, max_iter, want_lam,
            u, objective, status, path, kkt, lam, iters, code, active, todo,
        )  # fmt: skip
        if n == 0:  # every problem settled: no scratch needed
            return 0
    else:
        todo = np.arange(a0, max(a0, a1))
        n = todo.shape[0]
    return solve_list(
        H, f, lb, ub, warm, use_warm, todo, n, scratch(k), pd_tol, tol, max_iter, max_enum, want_lam,
        nonconvex_raise, force_enum, False, u, objective, status, path, kkt, lam, iters, code, active,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------------
# one problem per call: everything in one work array
@njit(cache=True, nogil=True)
def single_layout(k):  # pragma: no cover - compiled
    """The work array of :func:`boxqp_single` for k variables: (length, start of its int64 part in int64 units,
    start of its int8 part in bytes).

    float64: the ``W_*`` header, then L, W (k x k each), hu, rhs, sol, tgt, cand, x (k each: the float arrays of
    :func:`scratch`); int64: fidx, pidx (k each), the problem list (1), iterations (1, viewed as int32); int8: the
    warm start / active set of :func:`boxqp_single` (k, :attr:`dualmpc.qp.box.BoxQPWorkspace.active`), st (k),
    status, path, code (1 each).
    """
    o_int = W_SCRATCH + 2 * k * k + 6 * k
    o_byte = 8 * (o_int + 2 * k + 2)
    return o_int + 2 * k + 2 + (2 * k + 3 + 7) // 8, o_int, o_byte


@njit(cache=True)
def boxqp_single(H, f, lb, ub, u, work):  # pragma: no cover - compiled
    """Solve one box QP with :func:`solve_list` (the algorithm of :func:`boxqp_range`), into ``u``.

    ``work`` (see :func:`single_layout`) holds the options, the results (``W_STATUS`` .. ``W_OBJECTIVE``), the
    warm start (read when ``work[W_WARM]`` is set) that is replaced by the active set of ``u`` (the rule of
    ``dualmpc.qp.box._state_from_u``), and all scratch. One array, because numba's dispatch costs ~0.1 us per array
    argument (0.4 us for these six, 0.6 us for eight); no ``nogil``, which costs another ~0.07 us per call.

    Returns
    -------
    int
        ERR_NONE, ERR_UNCERTIFIED (``u`` is set, status failed), ERR_NONCONVEX, ERR_TOO_LARGE,
        ERR_INFINITE_BOUND, or, with nothing solved, ERR_SHAPE_* when an argument's size is not k and ERR_INVALID
        for data the checks of ``solve_box_qp(validate=True)`` reject (symmetry aside).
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
    i8 = work.view(np.int8)
    if k == 3:  # the straight-line path first (as the batch kernel): no scratch views when it settles the problem
        st = i8[o_byte : o_byte + 3]
        if not warm:
            st[0] = st[1] = st[2] = 0
        H3, f3, lb3, ub3 = H.reshape((1, 3, 3)), f.reshape((1, 3)), lb.reshape((1, 3)), ub.reshape((1, 3))
        ok, it, r, lv, x0, x1, x2, u0, u1, u2 = qp3(
            H3, f3, lb3, ub3, 0, st[0], st[1], st[2], work[W_PD_TOL], work[W_TOL], int(work[W_MAX_ITER]),
            work[W_WANT_LAM] != 0.0, work[W_SCRATCH + 9 : W_SCRATCH + 18],
        )  # fmt: skip
        if ok:
            u[0] = x0
            u[1] = x1
            u[2] = x2
            J = 0.0
            J += x0 * (0.5 * u0 + f[0])
            J += x1 * (0.5 * u1 + f[1])
            J += x2 * (0.5 * u2 + f[2])
            st[0] = -1 if x0 <= lb[0] else (1 if x0 >= ub[0] else 0)
            st[1] = -1 if x1 <= lb[1] else (1 if x1 >= ub[1] else 0)
            st[2] = -1 if x2 <= lb[2] else (1 if x2 >= ub[2] else 0)
            work[W_STATUS] = STATUS_OPTIMAL
            work[W_PATH] = PATH_ACTIVE_SET
            work[W_KKT] = r
            work[W_LAM] = lv
            work[W_ITERS] = it
            work[W_OBJECTIVE] = J
            return ERR_NONE
        warm = True  # the face set above (a cold start's zeros, or the warm start)
    kk = k * k
    o = W_SCRATCH + 2 * kk
    ints = work.view(np.int64)
    S = (
        work[W_SCRATCH : W_SCRATCH + kk], work[W_SCRATCH + kk : o], work[o : o + k], work[o + k : o + 2 * k],
        work[o + 2 * k : o + 3 * k], work[o + 3 * k : o + 4 * k], work[o + 4 * k : o + 5 * k],
        ints[o_int : o_int + k], ints[o_int + k : o_int + 2 * k], work[o + 5 * k : o + 6 * k],
        i8[o_byte + k : o_byte + 2 * k],
    )  # fmt: skip
    todo = ints[o_int + 2 * k : o_int + 2 * k + 1]
    todo[0] = 0
    iters = work.view(np.int32)[2 * (o_int + 2 * k + 1) : 2 * (o_int + 2 * k + 1) + 1]
    active = i8[o_byte : o_byte + k].reshape((1, k))
    flags = i8[o_byte + 2 * k : o_byte + 2 * k + 3]  # status, path, code
    # the numpy path enumerates faces only over a finite box: with an infinite bound the convex fallback skips
    # enumeration and a non-convex problem is an error (told apart from "too large" below)
    max_enum = int(work[W_MAX_ENUM])
    solve_list(
        H.reshape((1, k, k)), f.reshape((1, k)), lb.reshape((1, k)), ub.reshape((1, k)), active, warm, todo, 1, S,
        work[W_PD_TOL], work[W_TOL], int(work[W_MAX_ITER]), max_enum if finite else -1, work[W_WANT_LAM] != 0.0,
        work[W_NONCONVEX_RAISE] != 0.0, False, False, u.reshape((1, k)), work[W_OBJECTIVE : W_OBJECTIVE + 1],
        flags[0:1], flags[1:2], work[W_KKT : W_KKT + 1], work[W_LAM : W_LAM + 1], iters, flags[2:3], active,
    )  # fmt: skip
    sta, pa, it, c = flags[0], flags[1], iters[0], flags[2]
    work[W_STATUS] = sta
    work[W_PATH] = pa
    work[W_ITERS] = it
    if c == ERR_TOO_LARGE and k <= max_enum:
        return ERR_INFINITE_BOUND
    if c != ERR_NONE:
        return c
    return ERR_UNCERTIFIED if sta == STATUS_FAILED else ERR_NONE
