"""The compiled branch and bound: the global minimiser of a non-convex QP with a certified gap (D-GLOBAL-BNB).

``minimise q(u) = 1/2 u' H u + f' u  subject to  lb <= u <= ub`` (finite bounds, any inertia of ``H``), and ``G u <= h``
for :func:`bnb_dir`. Three entry points, one implementation for every backend (the numpy path of
:func:`dualmpc.qp.box.solve_box_qp` and :func:`dualmpc.qp.dense.solve_qp` calls them as well as the compiled kernels):

* :func:`bnb_solve` chooses: ``H`` without a negative eigenvalue (an ill-conditioned convex problem) on the box
  solver's convex path without the convexity threshold; at most ``BNB_DIRECTIONS_MAX`` negative eigenvalues and no
  negative diagonal entry: :func:`bnb_dir`; else :func:`bnb_box`;
* :func:`bnb_dir` branches on the concave eigen-directions (see its docstring);
* :func:`bnb_box` branches on the variables, as follows.

* **Nodes** are sub-boxes ``[lo, hi]`` of the box. A variable with ``H_jj < 0`` is *binary*: ``q`` is concave along
  its axis, so moving it to the better end of its interval never increases ``q``, and some global minimiser has every
  such variable at a bound; branching on it makes two children with ``lo_j = hi_j`` at either bound. Any other
  variable is *continuous* and branched by bisection, at the relaxation's minimiser when that lies inside its
  interval (else at the midpoint).
* **Lower bound** of a node: the better of two convex underestimators over the node's box, its fixed variables
  substituted: the alpha-BB one ``q(u) + d/2 sum_j (u_j - lo_j)(u_j - hi_j)`` over its free variables with the uniform
  shift ``d`` that makes the free block's smallest eigenvalue ``delta = BNB_DELTA_REL * max(1, max|H_FF|)`` (``d``
  may be negative when every free variable is binary: the added terms vanish where they matter), and the spectral
  one (each eigen-term of ``H_FF`` below ``delta`` written as ``delta/2 y^2`` plus a concave rest replaced by its
  secant over the range of ``y`` on the box; separable, in closed form, when every eigenvalue is below ``delta``).
  Each is solved by the box solver's convex path (:func:`dualmpc._numba.boxqp.solve_list`), and the bound taken is
  the first-order bound at its solution ``v``, ``phi(v) + sum_j min(g_j (lo_j - v_j), g_j (hi_j - v_j))`` with ``g``
  the gradient of the underestimator ``phi``: valid whatever the accuracy of ``v`` (phi is convex, so it lies above
  its tangent plane), and equal to the relaxation's minimum at an exact ``v``. A child's bound is at least its
  parent's.
* **Upper bound** (the incumbent): at every node, the relaxation's minimiser and its rounding (binary variables to
  the nearer bound) are improved by coordinate descent (each variable in turn to the minimiser of ``q`` along its
  axis within the box, until no pass lowers ``q`` by more than a relative ``1e-15``), and one that beats the
  incumbent is polished on its face (the face's stationary point when ``H_FF`` is positive definite); a
  coordinate-wise minimiser of a box QP satisfies its KKT conditions, which the caller certifies.
* **Search**: best first (the open node of the lowest bound). It stops when that bound is within
  ``gap_tol * max(1, |upper|)`` of the incumbent (proved: status global), or after ``node_limit`` nodes (status gap,
  with both bounds). A node whose bound is within the same tolerance of the incumbent is pruned.

The search is deterministic: no randomness, and ties between equal bounds broken by node number.
"""

# mypy: allow-untyped-defs

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dualmpc._codes import (
    BNB_DELTA_REL,
    BNB_DIRECTIONS_MAX,
    QW_STATUS,
    STATUS_FAILED,
    STATUS_GAP,
    STATUS_GLOBAL,
    STATUS_INFEASIBLE,
    STATUS_OPTIMAL,
)
from dualmpc._numba.boxqp import scratch, solve_list
from dualmpc._numba.dense import dense_core, init_work, work_size

# slots of the float64 info array of bnb_box
B_UPPER = 0
B_LOWER = 1
B_NODES = 2
B_STATUS = 3
B_RELAX_FAILED = 4
N_INFO = 5


@njit(cache=True, nogil=True)
def _q(H, f, k, u):  # pragma: no cover - compiled
    s = 0.0
    for i in range(k):
        hi = 0.0
        for j in range(k):
            hi += H[i, j] * u[j]
        s += u[i] * (0.5 * hi + f[i])
    return s


@njit(cache=True, nogil=True)
def _descend(H, f, lb, ub, k, u, g, max_pass):  # pragma: no cover - compiled
    """Coordinate descent of ``q`` from ``u`` (in place) within the box; returns ``q(u)``."""
    for i in range(k):
        s = f[i]
        for j in range(k):
            s += H[i, j] * u[j]
        g[i] = s
    val = _q(H, f, k, u)
    for _ in range(max_pass):
        gain = 0.0
        for j in range(k):
            hjj = H[j, j]
            uj = u[j]
            gj = g[j]
            # the minimiser along axis j of gj * t + hjj / 2 * t^2 over t in [lb_j - uj, ub_j - uj]
            tlo = lb[j] - uj
            thi = ub[j] - uj
            best_t = 0.0
            best_v = 0.0
            for t in (tlo, thi):
                vt = gj * t + 0.5 * hjj * t * t
                if vt < best_v:
                    best_v = vt
                    best_t = t
            if hjj > 0.0:
                t = min(max(-gj / hjj, tlo), thi)
                vt = gj * t + 0.5 * hjj * t * t
                if vt < best_v:
                    best_v = vt
                    best_t = t
            if best_t != 0.0 and best_v < 0.0:
                nu = min(max(uj + best_t, lb[j]), ub[j])
                dt = nu - uj
                u[j] = nu
                for i in range(k):
                    g[i] += H[i, j] * dt
                gain -= best_v
        if not gain > 1e-15 * max(1.0, abs(val)):
            break
        val = _q(H, f, k, u)
    return _q(H, f, k, u)


@njit(cache=True, nogil=True)
def _polish(H, f, lb, ub, k, u, w, g, val):  # pragma: no cover - compiled
    """The stationary point of ``u``'s face (bounds of the variables at them kept, the others solved for), taken
    when ``H_FF`` is positive definite and it does not raise ``q``; then coordinate descent. Makes the incumbent a
    KKT point to rounding (descent alone converges only linearly). Returns ``q(u)``.

    A stationary point outside the box is not jumped to: the step goes as far towards it as the box allows (``q``
    is convex along the segment, so it decreases), the variable that stops it joins its bound, and the face
    shrinks. Where ``H_FF`` is not positive definite the step follows its eigenvector of the smallest eigenvalue
    downhill to the box. At most ``k`` such steps besides the three to stationary points."""
    full = 0
    for _ in range(k + 3):
        nf = 0
        for j in range(k):
            if lb[j] < u[j] < ub[j]:
                nf += 1
        if nf == 0:
            break
        HF = np.empty((nf, nf))
        rhs = np.empty(nf)
        fidx = np.empty(nf, dtype=np.int64)
        a = 0
        for j in range(k):
            if lb[j] < u[j] < ub[j]:
                fidx[a] = j
                a += 1
        for a in range(nf):
            i = fidx[a]
            s = -f[i]
            for j in range(k):
                if not (lb[j] < u[j] < ub[j]):
                    s -= H[i, j] * u[j]
            rhs[a] = s
            for c in range(nf):
                HF[a, c] = H[i, fidx[c]]
        lam, vec = np.linalg.eigh(HF)
        dvec = np.empty(nf)
        if lam[0] > 0.0:
            sol = np.linalg.solve(HF, rhs)
            for a in range(nf):
                dvec[a] = sol[a] - u[fidx[a]]
            t = 1.0
        else:
            # not positive definite on the face, so no local minimiser inside it: along the eigenvector of the
            # smallest eigenvalue, signed downhill, to the box (q decreases all the way: slope <= 0, curvature
            # <= 0), where a variable joins its bound
            sol = rhs  # not used
            slope = 0.0
            for a in range(nf):
                i = fidx[a]
                gi = f[i]
                for j in range(k):
                    gi += H[i, j] * u[j]
                slope += gi * vec[a, 0]
            if lam[0] == 0.0 and slope == 0.0:
                break
            sgn = -1.0 if slope > 0.0 else 1.0
            for a in range(nf):
                dvec[a] = sgn * vec[a, 0]
            t = np.inf
        # the longest step t (at most 1 towards the stationary point) that stays in the box, and the variable
        # that stops it
        jb = -1
        bval = 0.0
        for a in range(nf):
            j = fidx[a]
            dj = dvec[a]
            if dj < 0.0:
                tj = (lb[j] - u[j]) / dj
                bj = lb[j]
            elif dj > 0.0:
                tj = (ub[j] - u[j]) / dj
                bj = ub[j]
            else:
                continue
            if tj < t:
                t = tj
                jb = j
                bval = bj
        if not math.isfinite(t):
            break
        for j in range(k):
            w[j] = u[j]
        for a in range(nf):
            j = fidx[a]
            w[j] = sol[a] if jb < 0 else min(max(u[j] + t * dvec[a], lb[j]), ub[j])
        if jb >= 0:
            w[jb] = bval  # exactly at its bound, so that the face shrinks
        wv = _q(H, f, k, w)
        if not wv <= val + 1e-14 * max(1.0, abs(val)):
            break
        for j in range(k):
            u[j] = w[j]
        val = _descend(H, f, lb, ub, k, u, g, 10 * k + 10)
        if jb < 0:
            full += 1
            if full >= 3:
                break
    return _q(H, f, k, u)


@njit(cache=True, nogil=True)
def _local(H, f, lb, ub, k, u, w, g, upper):  # pragma: no cover - compiled
    """Local improvement of an incumbent candidate ``u`` (in place): coordinate descent, then, when that beats
    ``upper`` (the incumbent's value), face polishing; returns ``q(u)``."""
    val = _descend(H, f, lb, ub, k, u, g, 10 * k + 10)
    if val < upper:
        val = _polish(H, f, lb, ub, k, u, w, g, val)
    return val


@njit(cache=True, nogil=True)
def _grow2(a, n):  # pragma: no cover - compiled
    b = np.empty((n, a.shape[1]), dtype=a.dtype)
    b[: a.shape[0]] = a
    return b


@njit(cache=True, nogil=True)
def _grow1(a, n):  # pragma: no cover - compiled
    b = np.empty(n, dtype=a.dtype)
    b[: a.shape[0]] = a
    return b


@njit(cache=True, nogil=True)
def _heap_push(keys, ids, tie, n, key, ident, t):  # pragma: no cover - compiled
    i = n
    keys[i] = key
    ids[i] = ident
    tie[i] = t
    while i > 0:
        p = (i - 1) // 2
        if keys[p] < keys[i] or (keys[p] == keys[i] and tie[p] <= tie[i]):
            break
        keys[p], keys[i] = keys[i], keys[p]
        ids[p], ids[i] = ids[i], ids[p]
        tie[p], tie[i] = tie[i], tie[p]
        i = p
    return n + 1


@njit(cache=True, nogil=True)
def _heap_pop(keys, ids, tie, n):  # pragma: no cover - compiled
    """Remove the top (smallest key) of a heap of ``n`` entries; returns the new size (the top moved to slot n-1)."""
    n -= 1
    keys[0], keys[n] = keys[n], keys[0]
    ids[0], ids[n] = ids[n], ids[0]
    tie[0], tie[n] = tie[n], tie[0]
    i = 0
    while True:
        a = 2 * i + 1
        if a >= n:
            break
        b = a + 1
        c = a
        if b < n and (keys[b] < keys[a] or (keys[b] == keys[a] and tie[b] < tie[a])):
            c = b
        if keys[i] < keys[c] or (keys[i] == keys[c] and tie[i] <= tie[c]):
            break
        keys[c], keys[i] = keys[i], keys[c]
        ids[c], ids[i] = ids[i], ids[c]
        tie[c], tie[i] = tie[i], tie[c]
        i = c
    return n


@njit(cache=True, nogil=True)
def _bound(k, lo, hi, const, pd_tol, tol, R, v):  # pragma: no cover - compiled
    """Minimise the convex relaxation held in ``R`` (``Hr``, ``fr``: identity rows and ``lb = ub`` for the fixed
    variables) plus ``const``; its minimiser into ``v``; return (the first-order bound at it, ok)."""
    Hr, fr, lr, ur, warm, todo, S, uo, obj, sta, pa, kk, lam, its, code, act = R
    for i in range(k):
        lr[0, i] = lo[i]
        ur[0, i] = hi[i] if lo[i] < hi[i] else lo[i]
    todo[0] = 0
    solve_list(
        Hr, fr, lr, ur, warm, False, todo, 1, S, pd_tol, tol, 50, 0, False, True, False,
        False, uo, obj, sta, pa, kk, lam, its, code, act,
    )  # fmt: skip
    if code[0] != 0 or sta[0] == STATUS_FAILED:
        return -np.inf, False
    # phi(v) + sum_j min over [lo_j, hi_j] of g_j (w_j - v_j): below phi everywhere on the box (phi is convex)
    phi = const
    bound = 0.0
    for i in range(k):
        v[i] = min(max(uo[0, i], lo[i]), hi[i])
    for i in range(k):
        if lo[i] < hi[i]:
            hv = 0.0
            for j in range(k):
                hv += Hr[0, i, j] * v[j]
            phi += v[i] * (0.5 * hv + fr[0, i])
            g = fr[0, i] + hv
            bound += min(g * (lo[i] - v[i]), g * (hi[i] - v[i]))
    return phi + bound, True


@njit(cache=True, nogil=True)
def _relax(H, f, lo, hi, k, pd_tol, tol, R, v, gap, v2):  # pragma: no cover - compiled
    """Lower bound of ``q`` over the box ``[lo, hi]`` (see the module's docstring): the better of the alpha-BB and
    the spectral relaxation; the minimiser of that one into ``v`` and its gap terms per variable into ``gap`` (what
    branching on the variable can remove). Returns (bound, ok, d) with ``d`` the alpha-BB shift (0: the node's
    problem is convex, and its relaxation is the problem)."""
    Hr, fr = R[0], R[1]
    nf = 0
    hmax = 1.0
    all_binary = True
    for i in range(k):
        if lo[i] < hi[i]:
            nf += 1
            all_binary = all_binary and H[i, i] < 0.0
            for j in range(k):
                if lo[j] < hi[j]:
                    hmax = max(hmax, abs(H[i, j]))
    delta = BNB_DELTA_REL * hmax
    fidx = np.empty(nf, dtype=np.int64)
    a = 0
    for i in range(k):
        if lo[i] < hi[i]:
            fidx[a] = i
            a += 1
    # the problem over the free variables, the fixed ones substituted: 1/2 u_F' H_FF u_F + fF' u_F + c0
    fF = np.empty(nf)
    c0 = 0.0
    for i in range(k):
        if not lo[i] < hi[i]:
            s = f[i]
            for j in range(k):
                if not lo[j] < hi[j]:
                    s += 0.5 * H[i, j] * lo[j]
            c0 += s * lo[i]
    for a in range(nf):
        i = fidx[a]
        s = f[i]
        for j in range(k):
            if not lo[j] < hi[j]:
                s += H[i, j] * lo[j]
        fF[a] = s
    for i in range(k):
        for j in range(k):
            Hr[0, i, j] = 0.0
        if not lo[i] < hi[i]:
            Hr[0, i, i] = 1.0
            fr[0, i] = 0.0
    if nf == 0:
        for i in range(k):
            v[i] = lo[i]
            gap[i] = 0.0
        return c0, True, 0.0
    HF = np.empty((nf, nf))
    for a in range(nf):
        for c in range(nf):
            HF[a, c] = H[fidx[a], fidx[c]]
    lam, V = np.linalg.eigh(HF)
    # alpha-BB: q + d/2 sum_F (u_j - lo_j)(u_j - hi_j), its smallest eigenvalue delta; d < 0 (tighter) only when
    # every free variable is binary, where the added terms vanish at the points that matter
    d = delta - lam[0]
    if not all_binary:
        d = max(0.0, d)
    const = c0
    for a in range(nf):
        i = fidx[a]
        for c in range(nf):
            Hr[0, i, fidx[c]] = HF[a, c]
        Hr[0, i, i] += d
        fr[0, i] = fF[a] - 0.5 * d * (lo[i] + hi[i])
        const += 0.5 * d * lo[i] * hi[i]
    b1, ok1 = _bound(k, lo, hi, const, pd_tol, tol, R, v)
    if ok1:
        for a in range(nf):
            i = fidx[a]
            gap[i] = abs(0.5 * d * (v[i] - lo[i]) * (hi[i] - v[i]))
    if d == 0.0 and ok1:
        for i in range(k):
            if not lo[i] < hi[i]:
                gap[i] = 0.0
        return b1, True, d
    # spectral: each eigen-term with lam_i < delta written as delta / 2 y_i^2 + (lam_i - delta) / 2 y_i^2 (y_i = V_i' u),
    # the concave second part replaced by its secant over the range [a_i, b_i] of y_i on the box
    ya = np.empty(nf)
    yb = np.empty(nf)
    const2 = c0
    for i in range(nf):
        if lam[i] < delta:
            s_lo = 0.0
            s_hi = 0.0
            for a in range(nf):
                j = fidx[a]
                p1 = V[a, i] * lo[j]
                p2 = V[a, i] * hi[j]
                s_lo += min(p1, p2)
                s_hi += max(p1, p2)
            ya[i] = s_lo
            yb[i] = s_hi
            const2 -= 0.5 * (lam[i] - delta) * s_lo * s_hi
    flat = lam[nf - 1] < delta  # every free eigenvalue below delta: the relaxation's Hessian is delta I
    for a in range(nf):
        i = fidx[a]
        for c in range(nf):
            if flat:
                Hr[0, i, fidx[c]] = delta if a == c else 0.0
                continue
            s = 0.0
            for e in range(nf):
                s += max(lam[e], delta) * V[a, e] * V[c, e]
            Hr[0, i, fidx[c]] = s
        s = fF[a]
        for e in range(nf):
            if lam[e] < delta:
                s += 0.5 * (lam[e] - delta) * (ya[e] + yb[e]) * V[a, e]
        fr[0, i] = s
    if flat:  # a separable relaxation: its minimiser in closed form
        b2 = const2
        for i in range(k):
            if lo[i] < hi[i]:
                v2[i] = min(max(-fr[0, i] / delta, lo[i]), hi[i])
                g = delta * v2[i] + fr[0, i]
                b2 += v2[i] * (0.5 * delta * v2[i] + fr[0, i]) + min(g * (lo[i] - v2[i]), g * (hi[i] - v2[i]))
            else:
                v2[i] = lo[i]
        ok2 = True
    else:
        b2, ok2 = _bound(k, lo, hi, const2, pd_tol, tol, R, v2)
    if ok2 and (not ok1 or b2 > b1):
        # the gap of each concave direction at v2, shared among the variables by their part of its range's width
        for i in range(k):
            v[i] = v2[i]
            gap[i] = 0.0
        for e in range(nf):
            if lam[e] < delta:
                y = 0.0
                wsum = 0.0
                for a in range(nf):
                    j = fidx[a]
                    y += V[a, e] * v2[j]
                    wsum += abs(V[a, e]) * (hi[j] - lo[j])
                ge = 0.5 * (lam[e] - delta) * (y - ya[e]) * (y - yb[e])
                if ge > 0.0 and wsum > 0.0:
                    for a in range(nf):
                        j = fidx[a]
                        gap[j] += ge * abs(V[a, e]) * (hi[j] - lo[j]) / wsum
        return b2, True, d
    if not ok1:
        # no bound: the caller keeps the parent's; branch the widest free variable, from the box's centre
        for i in range(k):
            v[i] = 0.5 * (lo[i] + hi[i])
            gap[i] = (hi[i] - lo[i]) ** 2
        return -np.inf, False, d
    for i in range(k):
        if not lo[i] < hi[i]:
            gap[i] = 0.0
    return b1, True, d


@njit(cache=True, nogil=True)
def bnb_box(H, f, lb, ub, gap_tol, node_limit, pd_tol, tol, u, info):  # pragma: no cover - compiled
    """Global minimiser of ``1/2 u'Hu + f'u`` over the finite box ``[lb, ub]`` by branch and bound.

    Parameters
    ----------
    H : float64 (k, k); f, lb, ub : float64 (k,)
        The problem (``lb <= ub`` finite).
    gap_tol : float
        Stop when ``upper - lower <= gap_tol * max(1, |upper|)``.
    node_limit : int
        Largest number of nodes processed (branched) before stopping with status gap.
    pd_tol, tol : float
        Convexity threshold of a node's relaxation and the box solver's certificate threshold.
    u : float64 (k,)
        Output: the best point found.
    info : float64 (N_INFO,)
        Output: upper bound ``q(u)``, lower bound, nodes processed, status (STATUS_GLOBAL, STATUS_GAP, or
        STATUS_OPTIMAL for a convex ``H``: the root relaxation is the problem) and the number of relaxations whose
        solve failed (their node kept its parent's bound).
    """
    k = f.shape[0]
    R = (
        np.zeros((1, k, k)), np.zeros((1, k)), np.zeros((1, k)), np.zeros((1, k)), np.zeros((1, k), dtype=np.int8),
        np.zeros(1, dtype=np.int64), scratch(k), np.zeros((1, k)), np.zeros(1), np.zeros(1, dtype=np.int8),
        np.zeros(1, dtype=np.int8), np.zeros(1), np.zeros(1), np.zeros(1, dtype=np.int32), np.zeros(1, dtype=np.int8),
        np.zeros((1, k), dtype=np.int8),
    )  # fmt: skip
    cap = 1024
    nlo = np.empty((cap, k))
    nhi = np.empty((cap, k))
    nlb = np.empty(cap)
    nv = np.empty((cap, k))
    ngap = np.empty((cap, k))
    keys = np.empty(cap)
    ids = np.empty(cap, dtype=np.int64)
    tie = np.empty(cap, dtype=np.int64)
    free_slots = np.empty(cap, dtype=np.int64)
    nfree = 0
    used = 0
    v = np.empty(k)
    gap = np.empty(k)
    cv = np.empty(k)
    cgap = np.empty(k)
    v2 = np.empty(k)
    w = np.empty(k)
    w2 = np.empty(k)
    gw = np.empty(k)
    lo = np.empty(k)
    hi = np.empty(k)
    binary = np.empty(k, dtype=np.bool_)
    for j in range(k):
        binary[j] = H[j, j] < 0.0
    relax_failed = 0

    for j in range(k):
        lo[j] = lb[j]
        hi[j] = ub[j]
        u[j] = min(max(0.0, lb[j]), ub[j])
    upper = _descend(H, f, lb, ub, k, u, gw, 10 * k + 10)
    lower, ok, d_root = _relax(H, f, lo, hi, k, pd_tol, tol, R, v, gap, v2)
    if not ok:
        relax_failed += 1
    convex_root = ok and d_root == 0.0
    nodes = 0
    nheap = 0
    count = 0

    # the root, then the loop: evaluate a node's relaxation point (incumbent), branch it, push its children
    have = True  # (lo, hi, lower, v, gap) hold a node to branch
    node_lb = lower
    while True:
        if have:
            # incumbent candidates: the relaxation's minimiser, and its rounding, each improved by descent
            for rnd in range(2):
                for j in range(k):
                    wj = v[j]
                    if rnd == 1 and binary[j]:
                        wj = lb[j] if (wj - lb[j]) <= (ub[j] - wj) else ub[j]
                    w[j] = wj
                val = _local(H, f, lb, ub, k, w, w2, gw, upper)
                if val < upper:
                    upper = val
                    for j in range(k):
                        u[j] = w[j]
            thr = gap_tol * max(1.0, abs(upper))
            if node_lb < upper - thr:
                nodes += 1
                jb = -1
                gmax = 0.0
                for j in range(k):
                    if lo[j] < hi[j] and gap[j] > gmax:
                        gmax = gap[j]
                        jb = j
                if jb < 0 or gmax <= 0.0:
                    # the relaxation is exact where it is minimal (a convex node, or v at the bounds): the node's
                    # minimum is q(v), already an incumbent candidate; nothing to branch
                    jb = -1
                if jb >= 0:
                    if binary[jb]:
                        cuts_lo0, cuts_hi0 = lo[jb], lo[jb]
                        cuts_lo1, cuts_hi1 = hi[jb], hi[jb]
                    else:
                        width = hi[jb] - lo[jb]
                        mid = v[jb]
                        if not (lo[jb] + 1e-3 * width < mid < hi[jb] - 1e-3 * width):
                            mid = 0.5 * (lo[jb] + hi[jb])
                        cuts_lo0, cuts_hi0 = lo[jb], mid
                        cuts_lo1, cuts_hi1 = mid, hi[jb]
                    olo = lo[jb]
                    ohi = hi[jb]
                    for side in range(2):
                        lo[jb] = cuts_lo0 if side == 0 else cuts_lo1
                        hi[jb] = cuts_hi0 if side == 0 else cuts_hi1
                        clb, ok, _ = _relax(H, f, lo, hi, k, pd_tol, tol, R, cv, cgap, v2)
                        if not ok:
                            relax_failed += 1
                            clb = node_lb
                        clb = max(clb, node_lb)
                        # the child's relaxation point is an incumbent candidate too (its rounding comes when
                        # the child is branched)
                        for j in range(k):
                            w[j] = cv[j]
                        val = _local(H, f, lb, ub, k, w, w2, gw, upper)
                        if val < upper:
                            upper = val
                            for j in range(k):
                                u[j] = w[j]
                        thr = gap_tol * max(1.0, abs(upper))
                        if clb < upper - thr:
                            if nfree:
                                nfree -= 1
                                slot = free_slots[nfree]
                            else:
                                if used == cap:
                                    cap2 = 2 * cap
                                    nlo = _grow2(nlo, cap2)
                                    nhi = _grow2(nhi, cap2)
                                    nv = _grow2(nv, cap2)
                                    ngap = _grow2(ngap, cap2)
                                    nlb = _grow1(nlb, cap2)
                                    keys = _grow1(keys, cap2)
                                    ids = _grow1(ids, cap2)
                                    tie = _grow1(tie, cap2)
                                    free_slots = _grow1(free_slots, cap2)
                                    cap = cap2
                                slot = used
                                used += 1
                            for j in range(k):
                                nlo[slot, j] = lo[j]
                                nhi[slot, j] = hi[j]
                                nv[slot, j] = cv[j]
                                ngap[slot, j] = cgap[j]
                            nlb[slot] = clb
                            count += 1
                            nheap = _heap_push(keys, ids, tie, nheap, clb, slot, count)
                    lo[jb] = olo
                    hi[jb] = ohi
        have = False
        if nodes >= node_limit:
            break
        # the next node: the open one of the lowest bound, unless it cannot improve the incumbent
        thr = gap_tol * max(1.0, abs(upper))
        if nheap == 0 or not keys[0] < upper - thr:
            nheap_lb = upper if nheap == 0 else min(upper, keys[0])
            lower = nheap_lb
            break
        nheap = _heap_pop(keys, ids, tie, nheap)
        slot = ids[nheap]
        node_lb = nlb[slot]
        for j in range(k):
            lo[j] = nlo[slot, j]
            hi[j] = nhi[slot, j]
            v[j] = nv[slot, j]
            gap[j] = ngap[slot, j]
        free_slots[nfree] = slot
        nfree += 1
        have = True
    upper = _polish(H, f, lb, ub, k, u, w, gw, upper)
    thr = gap_tol * max(1.0, abs(upper))
    if nheap and keys[0] < upper - thr:
        lower = keys[0]
        status = STATUS_GAP
    else:
        lower = min(lower, upper)
        status = STATUS_OPTIMAL if convex_root else STATUS_GLOBAL
    if not math.isfinite(upper):
        status = STATUS_FAILED
    info[B_UPPER] = upper
    info[B_LOWER] = lower
    info[B_NODES] = nodes
    info[B_STATUS] = status
    info[B_RELAX_FAILED] = relax_failed
    return status


# ----------------------------------------------------------------------------------------------------------------------
# few concave directions: branching on them


@njit(cache=True, nogil=True)
def _dir_relax(f, lb, ub, D, k, m, nc, ns, ya, yb, v, cgap):  # pragma: no cover - compiled
    """The relaxation of a node of :func:`bnb_dir`; returns (bound, code): 0 ok, 1 infeasible, 2 failed.

    ``ns`` secant directions ``cidx[:ns]``, the first ``nc`` of them (the concave ones) with interval rows.
    """
    Hp, Gr, hr, fp, uo, zl, zu, yr, act, work, lam, V, cidx, shift, ya0, yb0, wa, wb = D
    mr = m + 2 * nc
    st = STATUS_FAILED
    const = 0.0
    # the node's linear term, constant and interval rows. The active-set solver can fail on a degenerate node (a
    # split plane through a vertex of the box); then the intervals are widened a little (the secants over wider
    # intervals still bound q from below on them) and solved again.
    for attempt in range(4):
        widen = 0.0 if attempt == 0 else 10.0 ** (3 * attempt - 15)  # 1e-12, 1e-9, 1e-6 of the root width
        const = 0.0
        for c in range(ns):
            pad = widen * (1.0 + yb0[c] - ya0[c]) if c < nc else 0.0
            wa[c] = ya[c] - pad
            wb[c] = yb[c] + pad
        for j in range(k):
            s = f[j]
            for c in range(ns):
                e = cidx[c]
                s += 0.5 * (lam[e] - shift[e]) * (wa[c] + wb[c]) * V[j, e]
            fp[j] = s
        for c in range(ns):
            e = cidx[c]
            const -= 0.5 * (lam[e] - shift[e]) * wa[c] * wb[c]
        for c in range(nc):
            hr[m + 2 * c] = wb[c]
            hr[m + 2 * c + 1] = -wa[c]
        dense_core(Hp, fp, lb, ub, Gr, hr, uo, zl, zu, yr, act, work)
        st = int(work[QW_STATUS])
        if st == STATUS_INFEASIBLE:
            return np.inf, 1
        if st == STATUS_OPTIMAL:
            break
    if st != STATUS_OPTIMAL:
        for j in range(k):
            v[j] = min(max(0.0, lb[j]), ub[j])
        for c in range(ns):
            cgap[c] = yb[c] - ya[c]
        return -np.inf, 2
    # the Lagrangian first-order bound at v = uo with the multipliers of the rows (y >= 0)
    for j in range(k):
        v[j] = min(max(uo[j], lb[j]), ub[j])
    bound = const
    for r in range(mr):
        yv = max(yr[r], 0.0)
        s = -hr[r]
        for j in range(k):
            s += Gr[r, j] * v[j]
        bound += yv * s
    for i in range(k):
        hv = 0.0
        for j in range(k):
            hv += Hp[i, j] * v[j]
        bound += v[i] * (0.5 * hv + fp[i])
        g = fp[i] + hv
        for r in range(mr):
            g += max(yr[r], 0.0) * Gr[r, i]
        bound += min(g * (lb[i] - v[i]), g * (ub[i] - v[i]))
    for c in range(ns):
        e = cidx[c]
        y = 0.0
        for j in range(k):
            y += V[j, e] * v[j]
        cgap[c] = max(0.0, 0.5 * (lam[e] - shift[e]) * (y - ya[c]) * (y - yb[c]))
    return bound, 0


@njit(cache=True, nogil=True)
def bnb_dir(H, f, lb, ub, G, h, gap_tol, node_limit, pd_tol, tol, u, info):  # pragma: no cover - compiled
    """Global minimiser of ``1/2 u'Hu + f'u`` over ``lb <= u <= ub``, ``G u <= h`` by branching on the concave
    eigen-directions of ``H`` (few of them: the search is exponential in their number).

    With ``H = sum_i lam_i v_i v_i'`` and ``C`` the directions with ``lam_i < 0``, a node is a set of intervals
    ``a_c <= v_c' u <= b_c`` (c in C; at the root the range of ``v_c' u`` over the box). Its relaxation replaces each
    concave term ``lam_c / 2 (v_c' u)^2`` by its secant over ``[a_c, b_c]`` and keeps the rest, ``delta I`` added
    (strict convexity) and ``-delta/2 u_j^2`` replaced by secants over the box: a convex QP with the node's
    intervals as ``2 |C|`` more inequalities, solved by :func:`dualmpc._numba.dense.dense_core`. Its bound is the
    Lagrangian first-order bound at the solution ``v`` with multipliers ``y``: ``phi(v) + y'(A v - b) + sum_j min
    over [lb_j, ub_j] of g_j (w_j - v_j)``, ``g`` the gradient of the Lagrangian (valid for any ``v``, ``y >= 0``).
    A node whose relaxation is certified infeasible (a checked Farkas certificate) is empty and pruned. The
    direction with the largest secant gap at ``v`` is split, at ``v_c' v`` when that lies inside its interval,
    else at the middle. The relaxation's minimisers are the incumbent's candidates (feasible points); without
    ``G`` they are improved by coordinate descent and face polishing as in :func:`bnb_box`.

    Arguments and ``info`` as :func:`bnb_box`, with ``G`` (m, k) and ``h`` (m,) (``m = 0`` for none). Returns the
    status (STATUS_GLOBAL, STATUS_GAP, STATUS_INFEASIBLE when the root relaxation is, or STATUS_FAILED).
    """
    k = f.shape[0]
    m = h.shape[0]
    hmax = 1.0
    for i in range(k):
        for j in range(k):
            hmax = max(hmax, abs(H[i, j]))
    delta = BNB_DELTA_REL * hmax
    lam, V = np.linalg.eigh(H)
    # the directions with lam < delta: lam / 2 y^2 = dc / 2 y^2 + (lam - dc) / 2 y^2, the second part concave (its
    # secant is what branching tightens), dc the smallest eigenvalue at or above delta (delta if none): the
    # relaxation's Hessian is then no worse conditioned than H's convex part, which the active-set solver needs
    dc = np.inf
    for i in range(k):
        if lam[i] >= delta:
            dc = min(dc, lam[i])
    if not np.isfinite(dc):
        dc = delta
    # directions: the concave ones (lam < 0) first, branched on, with rows and the shift dc; then the flat ones
    # (0 <= lam < delta), with the shift delta and their secant over the box's range (implied by the box: no rows,
    # no branching; they cost at most (delta - lam) / 8 times their range's width squared in the bound)
    nc = 0
    nflat = 0
    for i in range(k):
        if lam[i] < 0.0:
            nc += 1
        elif lam[i] < delta:
            nflat += 1
    cidx = np.empty(nc + nflat, dtype=np.int64)
    shift = np.empty(k)
    a = 0
    for i in range(k):
        shift[i] = lam[i]
        if lam[i] < 0.0:
            cidx[a] = i
            shift[i] = dc
            a += 1
    for i in range(k):
        if 0.0 <= lam[i] < delta:
            cidx[a] = i
            shift[i] = delta
            a += 1
    # the relaxation's Hessian (the same at every node: eigenvalues max(lam, delta)) and its rows: G, then +-v_c' u
    Hp = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            s = 0.0
            for e in range(k):
                s += shift[e] * V[i, e] * V[j, e]
            Hp[i, j] = s
    mr = m + 2 * nc
    Gr = np.empty((mr, k))
    hr = np.empty(mr)
    for r in range(m):
        for j in range(k):
            Gr[r, j] = G[r, j]
        hr[r] = h[r]
    for c in range(nc):
        e = cidx[c]
        for j in range(k):
            Gr[m + 2 * c, j] = V[j, e]
            Gr[m + 2 * c + 1, j] = -V[j, e]
    work = np.empty(work_size(k, mr))
    init_work(work, k, mr, tol, pd_tol, max(50, 10 * (k + mr)))
    fp = np.empty(k)
    uo = np.empty(k)
    zl = np.empty(k)
    zu = np.empty(k)
    yr = np.empty(mr)
    act = np.zeros(k + mr, dtype=np.int8)
    ns = nc + nflat
    ya = np.empty(ns)
    yb = np.empty(ns)
    for c in range(ns):
        e = cidx[c]
        s_lo = 0.0
        s_hi = 0.0
        for j in range(k):
            p1 = V[j, e] * lb[j]
            p2 = V[j, e] * ub[j]
            s_lo += min(p1, p2)
            s_hi += max(p1, p2)
        ya[c] = s_lo
        yb[c] = s_hi
    ya0 = ya.copy()
    yb0 = yb.copy()
    wa = np.empty(ns)
    wb = np.empty(ns)
    v = np.empty(k)
    cgap = np.empty(ns)
    w = np.empty(k)
    w2 = np.empty(k)
    gw = np.empty(k)
    D = (Hp, Gr, hr, fp, uo, zl, zu, yr, act, work, lam, V, cidx, shift, ya0, yb0, wa, wb)

    cap = 256
    nya = np.empty((cap, ns))
    nyb = np.empty((cap, ns))
    nv = np.empty((cap, k))
    ng = np.empty((cap, ns))
    nlb = np.empty(cap)
    ncode = np.empty(cap, dtype=np.int64)
    keys = np.empty(cap)
    ids = np.empty(cap, dtype=np.int64)
    tie = np.empty(cap, dtype=np.int64)
    free_slots = np.empty(cap, dtype=np.int64)
    nfree = 0
    used = 0
    nheap = 0
    count = 0
    nodes = 0
    failed = 0
    upper = np.inf
    lower, code = _dir_relax(f, lb, ub, D, k, m, nc, ns, ya, yb, v, cgap)
    if code == 1 and m == 0:  # a box is never empty: the relaxation's solver failed
        code = 2
        lower = -np.inf
    if code == 1:
        info[0] = np.nan
        info[1] = np.inf
        info[2] = 0
        info[3] = STATUS_INFEASIBLE
        info[4] = 0
        for j in range(k):
            u[j] = np.nan
        return STATUS_INFEASIBLE
    if code == 2:
        failed += 1
    node_lb = lower
    have = True
    cya = np.empty(ns)
    cyb = np.empty(ns)
    cv = np.empty(k)
    cg = np.empty(ns)
    while True:
        if have and code != 1:
            if code == 0:
                for j in range(k):
                    w[j] = v[j]
                val = _local(H, f, lb, ub, k, w, w2, gw, upper) if m == 0 else _q(H, f, k, w)
                if val < upper:
                    upper = val
                    for j in range(k):
                        u[j] = w[j]
            thr = gap_tol * max(1.0, abs(upper))
            if node_lb < upper - thr and nc:
                nodes += 1
                cb = 0
                for c in range(1, nc):
                    if cgap[c] > cgap[cb]:
                        cb = c
                e = cidx[cb]
                ysplit = 0.0
                for j in range(k):
                    ysplit += V[j, e] * v[j]
                width = yb[cb] - ya[cb]
                if code != 0 or not (ya[cb] + 1e-3 * width < ysplit < yb[cb] - 1e-3 * width):
                    ysplit = 0.5 * (ya[cb] + yb[cb])
                for side in range(2):
                    for c in range(ns):
                        cya[c] = ya[c]
                        cyb[c] = yb[c]
                    if side == 0:
                        cyb[cb] = ysplit
                    else:
                        cya[cb] = ysplit
                    clb, ccode = _dir_relax(f, lb, ub, D, k, m, nc, ns, cya, cyb, cv, cg)
                    if ccode == 1:
                        continue
                    if ccode == 2:
                        failed += 1
                    clb = max(clb, node_lb)
                    if ccode == 0:
                        for j in range(k):
                            w[j] = cv[j]
                        val = _local(H, f, lb, ub, k, w, w2, gw, upper) if m == 0 else _q(H, f, k, w)
                        if val < upper:
                            upper = val
                            for j in range(k):
                                u[j] = w[j]
                    thr = gap_tol * max(1.0, abs(upper))
                    if clb < upper - thr:
                        if nfree:
                            nfree -= 1
                            slot = free_slots[nfree]
                        else:
                            if used == cap:
                                cap2 = 2 * cap
                                nya = _grow2(nya, cap2)
                                nyb = _grow2(nyb, cap2)
                                nv = _grow2(nv, cap2)
                                ng = _grow2(ng, cap2)
                                nlb = _grow1(nlb, cap2)
                                ncode = _grow1(ncode, cap2)
                                keys = _grow1(keys, cap2)
                                ids = _grow1(ids, cap2)
                                tie = _grow1(tie, cap2)
                                free_slots = _grow1(free_slots, cap2)
                                cap = cap2
                            slot = used
                            used += 1
                        for c in range(ns):
                            nya[slot, c] = cya[c]
                            nyb[slot, c] = cyb[c]
                            ng[slot, c] = cg[c]
                        for j in range(k):
                            nv[slot, j] = cv[j]
                        nlb[slot] = clb
                        ncode[slot] = ccode
                        count += 1
                        nheap = _heap_push(keys, ids, tie, nheap, clb, slot, count)
        have = False
        if nodes >= node_limit:
            break
        thr = gap_tol * max(1.0, abs(upper))
        if nheap == 0 or not keys[0] < upper - thr:
            break
        nheap = _heap_pop(keys, ids, tie, nheap)
        slot = ids[nheap]
        node_lb = nlb[slot]
        for c in range(ns):
            ya[c] = nya[slot, c]
            yb[c] = nyb[slot, c]
            cgap[c] = ng[slot, c]
        for j in range(k):
            v[j] = nv[slot, j]
        free_slots[nfree] = slot
        nfree += 1
        # a node whose relaxation failed keeps its parent's bound but has no relaxation point: its stored v is a
        # placeholder (not feasible for the rows), never an incumbent, and it is split at the middle
        code = ncode[slot]
        have = True
    if m == 0 and np.isfinite(upper):
        upper = _polish(H, f, lb, ub, k, u, w, gw, upper)
    thr = gap_tol * max(1.0, abs(upper))
    if nheap and keys[0] < upper - thr:
        lower = keys[0]
        status = STATUS_GAP
    else:
        lower = min(upper, keys[0]) if nheap else upper
        status = STATUS_GLOBAL
    if not np.isfinite(upper):
        status = STATUS_FAILED if nheap or failed else STATUS_INFEASIBLE
    info[B_UPPER] = upper
    info[B_LOWER] = lower
    info[B_NODES] = nodes
    info[B_STATUS] = status
    info[B_RELAX_FAILED] = failed
    return status


@njit(cache=True, nogil=True)
def bnb_solve(H, f, lb, ub, gap_tol, node_limit, pd_tol, tol, u, info):  # pragma: no cover - compiled
    """The branch and bound of a non-convex box QP: :func:`bnb_dir` when ``H`` has at most BNB_DIRECTIONS_MAX
    negative eigenvalues and no negative diagonal entry (no binary variable: branching on the variables would
    only bisect), else :func:`bnb_box` (decision D-GLOBAL-BNB).

    ``H`` without a negative eigenvalue (positive semidefinite, sent here because it failed the convexity test's
    threshold: ill-conditioned) is solved on the box solver's convex path without the threshold: a minimiser that
    passes the KKT certificate is global by convexity (status global, no nodes). Only if that fails does the
    search run."""
    k = f.shape[0]
    lam = np.linalg.eigvalsh(H)
    neg = 0
    for i in range(lam.shape[0]):
        if lam[i] < 0.0:
            neg += 1
    if neg == 0:
        Hb = H.copy().reshape((1, k, k))
        fb, lb1, ub1 = f.copy().reshape((1, k)), lb.copy().reshape((1, k)), ub.copy().reshape((1, k))
        ub_, obj, sta = np.zeros((1, k)), np.zeros(1), np.zeros(1, dtype=np.int8)
        pa, code, act = np.zeros(1, dtype=np.int8), np.zeros(1, dtype=np.int8), np.zeros((1, k), dtype=np.int8)
        kk, lm, its = np.zeros(1), np.zeros(1), np.zeros(1, dtype=np.int32)
        solve_list(
            Hb, fb, lb1, ub1, act, False, np.zeros(1, dtype=np.int64), 1, scratch(k), 0.0, tol, max(10, 2 * k), 0,
            False, True, False, False, ub_, obj, sta, pa, kk, lm, its, code, act,
        )  # fmt: skip
        if code[0] == 0 and sta[0] != STATUS_FAILED:
            for j in range(k):
                u[j] = ub_[0, j]
            info[B_UPPER] = obj[0]
            info[B_LOWER] = obj[0]
            info[B_NODES] = 0
            info[B_STATUS] = STATUS_GLOBAL
            info[B_RELAX_FAILED] = 0
            return STATUS_GLOBAL
    binary = False
    for i in range(lam.shape[0]):
        binary = binary or H[i, i] < 0.0
    if neg <= BNB_DIRECTIONS_MAX and not binary:
        return bnb_dir(H, f, lb, ub, np.zeros((0, f.shape[0])), np.zeros(0), gap_tol, node_limit, pd_tol, tol, u, info)
    return bnb_box(H, f, lb, ub, gap_tol, node_limit, pd_tol, tol, u, info)
