"""The compiled branch and bound on the variables of a non-convex QP with rows (decision D-GLOBAL-BNB).

``minimise q(u) = 1/2 u' H u + f' u  subject to  lb <= u <= ub  (finite),  G u <= h``, any inertia of ``H``:
:func:`bnb_rows`, the extension of :func:`dualmpc._numba.bnb.bnb_box` to rows, for problems with more concave
directions than :func:`dualmpc._numba.bnb.bnb_dir` can afford (:func:`bnb_rows_solve` chooses).

* **Curved variables.** A variable ``j`` with ``H_jj > 0`` and no off-diagonal entry in its row of ``H`` (a slack
  of a soft row) is convex and separable: it needs no underestimator and is never branched on. The others are
  *curved*.
* **Root.** The box of the curved variables is tightened to the polytope: ``min +-u_j`` over the box and rows
  (each a dense QP with the small Hessian ``rho I``), whose multipliers ``y >= 0`` give the Lagrangian bound
  ``min over the box of +-u_j + y'(G u - h)``, valid whatever the solver's accuracy. The solutions are feasible
  points, so they are incumbent candidates too.
* **Nodes** are sub-boxes ``[lo, hi]`` of the curved variables' box, a child's box tightened by propagating the
  rows. Their relaxation is the alpha-BB underestimator ``q(u) + 1/2 sum_j d_j (u_j - lo_j)(u_j - hi_j)`` over the
  curved variables, with the uniform shift ``d_j = dA`` (``H_CC + dA I`` positive definite) or the width-scaled
  one ``d_j = dz / w_j^2`` (``w`` the widths, ``W (H_CC + D) W`` positive definite), whichever has the smaller
  largest gap (``dA sum_j w_j^2`` against ``nc dz``); ``dz = 0``: the node is convex and its relaxation is the
  problem. It is minimised with the rows by :func:`dualmpc._numba.dense.dense_core` in the node's scaled
  coordinates, the objective divided by its scale; a degenerate node the solver fails on is solved again on a
  box widened by 1e-12 (1e-9, 1e-6) of its widths. A node whose relaxation is certified infeasible is pruned.
* **Lower bound**: the Lagrangian first-order bound at the relaxation's minimiser ``v`` with the rows' multipliers
  ``y >= 0``, ``phi(v) + y'(G v - h) + sum_j min over [lo_j, hi_j] of g_j (w_j - v_j)`` with ``g`` the gradient of
  the Lagrangian: valid for any ``v`` and ``y >= 0``. A child's bound is at least its parent's.
* **Bound tightening**: when a node is taken from the pool, the same linear underestimator, held below the
  incumbent's value, bounds each curved variable (reduced-cost tightening); a node left empty is pruned.
* **Upper bound** (the incumbent): feasible points only. Every relaxation's minimiser (it satisfies the box and
  the rows) that beats the incumbent, and every one of the first 200 nodes' children, is improved by a proximal DC descent on the true objective with the rows:
  ``u <- argmin q(u) + 1/2 (u - u_t)' P (u - u_t)`` over the box and rows, ``P`` the positive semidefinite matrix
  that lifts ``H``'s eigenvalues below ``delta`` to the smallest eigenvalue at or above it; each step is a convex
  QP and never raises ``q``, and its fixed points are KKT points.
* **Branching**: on the curved variable of the largest alpha-BB gap ``d_j / 2 (v_j - lo_j)(hi_j - v_j)`` at ``v``
  (``d_j`` at most the uniform shift), at ``v_j`` when that lies inside its interval (else at the midpoint); on
  the widest one, at the midpoint, when those gaps explain less than half of ``q(v)`` minus the node's bound.
  Binary fixing of concave axes is not valid with rows (a minimiser can lie on a row), so no variable is fixed.
* **Search**: best first, as :func:`dualmpc._numba.bnb.bnb_box`: it stops when the lowest open bound is within
  ``gap_tol * max(1, |upper|)`` of the incumbent (status global), or after ``node_limit`` nodes (status gap).

Deterministic: no randomness, and ties between equal bounds broken by node number.
"""

# mypy: allow-untyped-defs

from __future__ import annotations

import numpy as np
from numba import njit

from dualmpc._codes import (
    BNB_DELTA_REL,
    BNB_DIRECTIONS_MAX,
    BNB_FIRST_NODES,
    QW_STATUS,
    STATUS_FAILED,
    STATUS_GAP,
    STATUS_GLOBAL,
    STATUS_INFEASIBLE,
    STATUS_OPTIMAL,
)
from dualmpc._numba.bnb import (
    B_LOWER,
    B_NODES,
    B_RELAX_FAILED,
    B_STATUS,
    B_UPPER,
    _grow1,
    _grow2,
    _heap_pop,
    _heap_push,
    _q,
    bnb_dir,
)
from dualmpc._numba.dense import dense_core, init_work, work_size

_OBBT_RHO = 1e-9  # the Hessian rho I of the root's bound-tightening QPs, relative to max(1, max|H|)
_MIN_WIDTH = 1e-7  # no curved interval narrower than this fraction of its root width (the relaxation's conditioning)
_DCA_STEPS = 30  # most proximal DC steps per incumbent candidate
_DCA_NODES = 200  # the first nodes descend from every child's relaxation minimiser, better or not
_RELAX_EIG = 1e-8  # the smallest eigenvalue of a scaled relaxation's Hessian, relative to its largest entry


@njit(cache=True, nogil=True)
def _dca(H, f, lb, ub, G, h, k, u, val, S):  # pragma: no cover - compiled
    """Proximal DC descent of ``q`` from the feasible ``u`` (in place, value ``val``) over the box and rows;
    returns ``q(u)``. Each step minimises ``q(w) + 1/2 (w - u)' P (w - u)`` (an upper model of ``q``, equal to it
    at ``u``); a step is taken only when it lowers ``q``."""
    Hp, P, fm, uo, zl, zu, yr, act, work = S
    for _ in range(_DCA_STEPS):
        for i in range(k):
            s = f[i]
            for j in range(k):
                s -= P[i, j] * u[j]
            fm[i] = s
        dense_core(Hp, fm, lb, ub, G, h, uo, zl, zu, yr, act, work)
        if int(work[QW_STATUS]) != STATUS_OPTIMAL:
            break
        for j in range(k):
            uo[j] = min(max(uo[j], lb[j]), ub[j])
        nv = _q(H, f, k, uo)
        if not nv < val:
            break
        small = not val - nv > 1e-14 * max(1.0, abs(val))
        for j in range(k):
            u[j] = uo[j]
        val = nv
        if small:
            break
    return val


@njit(cache=True, nogil=True)
def _relax_rows(H, f, lo, hi, G, h, cidx, lminc, R, v, gap, grad):  # pragma: no cover - compiled
    """The relaxation of the node ``[lo, hi]``; returns (bound, code) as :func:`_relax_once`, and code 3 when only
    a box widened a little was solved (a degenerate node can make the active-set solver fail; the relaxation over a
    wider box bounds the node from below too, but its minimiser need not be a feasible point)."""
    lo2, hi2 = R[18], R[19]
    for attempt in range(4):
        if attempt == 0:
            b, code = _relax_once(H, f, lo, hi, G, h, cidx, lminc, R, v, gap, grad)
        else:
            widen = 10.0 ** (3 * attempt - 15)  # 1e-12, 1e-9, 1e-6 of (1 + the width)
            for j in range(lo.shape[0]):
                pad = widen * (1.0 + hi[j] - lo[j])
                lo2[j] = lo[j] - pad
                hi2[j] = hi[j] + pad
            b, code = _relax_once(H, f, lo2, hi2, G, h, cidx, lminc, R, v, gap, grad)
            if code == 0:
                code = 3
        if code != 2:
            return b, code
    return b, code


@njit(cache=True, nogil=True)
def _relax_once(H, f, lo, hi, G, h, cidx, lminc, R, v, gap, grad):  # pragma: no cover - compiled
    """The relaxation of the box ``[lo, hi]`` (see the module's docstring): its minimiser into ``v``, the alpha-BB
    gap of each variable at it into ``gap`` (with the uniform shift's ``d`` where the scaled one's is larger: the
    scaled shift of a narrow interval grows as it narrows, and splitting it again removes nothing) and the
    Lagrangian's gradient into ``grad``. Returns (bound, code): code 0 solved, 1 certified infeasible (the box holds
    no feasible point), 2 the solver failed (no bound).

    It is solved in the node's scaled coordinates (``u_j = lo_j + w_j z_j``, ``z_j`` in ``[0, 1]``, for the curved
    variables), where its Hessian ``W H W + dz I`` (on the curved block) does not depend on how unequal the widths
    have become; the bound is then evaluated in the original coordinates."""
    Hr, fr, uo, zl, zu, yr, act, work, dv, wv, Hz, fz, lz, uz, Gz, hz, c0, sc, _, _ = R
    k = f.shape[0]
    m = h.shape[0]
    nc = cidx.shape[0]
    for i in range(k):
        c0[i] = 0.0
        sc[i] = 1.0
        lz[i] = lo[i]
        uz[i] = hi[i]
    for a in range(nc):
        j = cidx[a]
        wv[a] = hi[j] - lo[j]
        c0[j] = lo[j]
        sc[j] = wv[a]
        lz[j] = 0.0
        uz[j] = 1.0
    mscale = 0.0
    for i in range(k):
        for j in range(k):
            Hz[i, j] = sc[i] * H[i, j] * sc[j]
            mscale = max(mscale, abs(Hz[i, j]))
    M = np.empty((nc, nc))
    for a in range(nc):
        for b in range(nc):
            M[a, b] = Hz[cidx[a], cidx[b]]
    lmin = np.linalg.eigvalsh(M)[0] if nc else 0.0
    target = _RELAX_EIG * mscale
    dz = max(0.0, target - lmin)
    # the uniform shift instead (d_j = dA), when its largest gap sum_j dA w_j^2 / 8 is the smaller: the scaled
    # one's, nc dz / 8, does not shrink with one width alone
    minw2 = np.inf
    sumw2 = 0.0
    for a in range(nc):
        minw2 = min(minw2, wv[a] * wv[a])
        sumw2 += wv[a] * wv[a]
    da = max(0.0, target / minw2 - lminc) if minw2 > 0.0 else np.inf
    uniform = da * sumw2 < nc * dz
    for i in range(k):
        dv[i] = 0.0
        fr[i] = f[i]
        for j in range(k):
            Hr[i, j] = H[i, j]
    const = 0.0
    for a in range(nc):
        j = cidx[a]
        if uniform:
            d = da
        else:
            d = dz / (wv[a] * wv[a]) if wv[a] > 0.0 else 0.0
        dv[j] = d
        Hr[j, j] += d
        fr[j] -= 0.5 * d * (lo[j] + hi[j])
        const += 0.5 * d * lo[j] * hi[j]
        Hz[j, j] += d * wv[a] * wv[a]
    # the scaled problem: fz = S (fr + Hr c0) (Hr c0 = H c0 + D c0), rows G S z <= h - G c0
    for i in range(k):
        s = fr[i]
        for j in range(k):
            s += Hr[i, j] * c0[j]
        fz[i] = sc[i] * s
    for r in range(m):
        s = h[r]
        for j in range(k):
            s -= G[r, j] * c0[j]
            Gz[r, j] = G[r, j] * sc[j]
        hz[r] = s
    # the objective divided by its scale (the largest entry of the scaled Hessian): the same minimiser, and the
    # solver's absolute thresholds meet a problem of unit size however small the node; multipliers scaled back
    sig = mscale if mscale > 0.0 else 1.0
    for i in range(k):
        fz[i] /= sig
        for j in range(k):
            Hz[i, j] /= sig
    dense_core(Hz, fz, lz, uz, Gz, hz, uo, zl, zu, yr, act, work)
    for r in range(m):
        yr[r] *= sig
    st = int(work[QW_STATUS])
    if st == STATUS_INFEASIBLE:
        return np.inf, 1
    if st != STATUS_OPTIMAL:
        for j in range(k):
            v[j] = 0.5 * (lo[j] + hi[j])
            gap[j] = 0.0
            grad[j] = 0.0
        for a in range(nc):
            j = cidx[a]
            gap[j] = wv[a] * wv[a]
        return -np.inf, 2
    for j in range(k):
        uo[j] = c0[j] + sc[j] * uo[j]
    for j in range(k):
        v[j] = min(max(uo[j], lo[j]), hi[j])
    bound = const
    for r in range(m):
        yv = max(yr[r], 0.0)
        s = -h[r]
        for j in range(k):
            s += G[r, j] * v[j]
        bound += yv * s
    for i in range(k):
        hv = 0.0
        for j in range(k):
            hv += Hr[i, j] * v[j]
        bound += v[i] * (0.5 * hv + fr[i])
        g = fr[i] + hv
        for r in range(m):
            g += max(yr[r], 0.0) * G[r, i]
        grad[i] = g
        bound += min(g * (lo[i] - v[i]), g * (hi[i] - v[i]))
        gap[i] = 0.5 * min(dv[i], da) * (v[i] - lo[i]) * (hi[i] - v[i])
    return bound, 0


@njit(cache=True, nogil=True)
def _tighten(lo, hi, v, grad, own, target, cidx, w0):  # pragma: no cover - compiled
    """Reduced-cost tightening of the curved intervals of a node (in place): every point of the node with
    ``q < target`` has ``own + sum_j (g_j (u_j - v_j) - min over [lo_j, hi_j] of g_j (w_j - v_j)) < target``
    (``own`` the node's own Lagrangian bound, ``g = grad``). Returns False when that leaves the node empty."""
    if not np.isfinite(own):
        return True
    for a in range(cidx.shape[0]):
        j = cidx[a]
        g = grad[j]
        if g == 0.0:
            continue
        t = min(g * (lo[j] - v[j]), g * (hi[j] - v[j]))
        room = target - (own - t)  # g_j (u_j - v_j) < room
        pad = 1e-9 * w0[a]
        if g > 0.0:
            cap = v[j] + room / g + pad
            if cap < lo[j]:
                return False
            cap = max(cap, lo[j] + _MIN_WIDTH * w0[a])
            if cap < hi[j]:
                hi[j] = cap
        else:
            cap = v[j] + room / g - pad
            if cap > hi[j]:
                return False
            cap = min(cap, hi[j] - _MIN_WIDTH * w0[a])
            if cap > lo[j]:
                lo[j] = cap
    return True


@njit(cache=True, nogil=True)
def _propagate(lo, hi, G, h, cidx, w0, passes):  # pragma: no cover - compiled
    """Bound propagation of the rows on the curved intervals (in place): row ``r`` gives ``G_rj u_j <= h_r - sum
    over i != j of min over [lo_i, hi_i] of G_ri u_i``. Returns False when a row cannot be met in the box (the
    node is empty). No interval is narrowed below ``_MIN_WIDTH`` of its root width (it is left as it was)."""
    m = h.shape[0]
    k = lo.shape[0]
    for _ in range(passes):
        changed = False
        for r in range(m):
            act_min = 0.0
            for j in range(k):
                g = G[r, j]
                act_min += min(g * lo[j], g * hi[j])
            slack = h[r] - act_min
            if slack < -1e-9 * (1.0 + abs(h[r])):
                return False
            for a in range(cidx.shape[0]):
                j = cidx[a]
                g = G[r, j]
                if g == 0.0:
                    continue
                room = slack + min(g * lo[j], g * hi[j])  # g u_j <= room
                pad = 1e-9 * w0[a]
                if g > 0.0:
                    cap = room / g + pad
                    if cap < hi[j] - 1e-6 * w0[a] and cap - lo[j] > _MIN_WIDTH * w0[a]:
                        hi[j] = cap
                        changed = True
                else:
                    cap = room / g - pad
                    if cap > lo[j] + 1e-6 * w0[a] and hi[j] - cap > _MIN_WIDTH * w0[a]:
                        lo[j] = cap
                        changed = True
                if changed:
                    # the row's minimal activity with the new interval
                    act_min = 0.0
                    for i in range(k):
                        gi = G[r, i]
                        act_min += min(gi * lo[i], gi * hi[i])
                    slack = h[r] - act_min
        if not changed:
            break
    return True


@njit(cache=True, nogil=True)
def bnb_rows(H, f, lb, ub, G, h, gap_tol, node_limit, pd_tol, tol, u, info, box):  # pragma: no cover - compiled
    """Global minimiser of ``1/2 u'Hu + f'u`` over ``lb <= u <= ub``, ``G u <= h`` by branching on the variables.

    Parameters
    ----------
    H : float64 (k, k); f, lb, ub : float64 (k,)
        The objective and the finite box (``lb <= ub``).
    G : float64 (m, k); h : float64 (m,)
        The rows (finite ``h``; ``m = 0`` for none).
    gap_tol : float
        Stop when ``upper - lower <= gap_tol * max(1, |upper|)``.
    node_limit : int
        Largest number of nodes processed (branched) before stopping with status gap.
    pd_tol, tol : float
        The dense solver's convexity threshold and certificate threshold (its relaxations and descent steps).
    u : float64 (k,)
        Output: the best point found (NaN when none).
    info : float64 (N_INFO,)
        Output, as :func:`dualmpc._numba.bnb.bnb_box`: upper bound ``q(u)``, lower bound, nodes processed, status
        and the number of relaxations whose solve failed (their node kept its parent's bound).
    box : float64 (2, k)
        Output: the root's tightened box (it holds every feasible point).

    Returns
    -------
    int
        STATUS_GLOBAL, STATUS_GAP, STATUS_INFEASIBLE (the root relaxation is certified infeasible, or no feasible
        point was found and no node failed) or STATUS_FAILED.
    """
    k = f.shape[0]
    m = h.shape[0]
    hmax = 1.0
    for i in range(k):
        for j in range(k):
            hmax = max(hmax, abs(H[i, j]))
    delta = BNB_DELTA_REL * hmax
    # the curved variables (the others: positive diagonal, no coupling)
    nc = 0
    curved = np.zeros(k, dtype=np.bool_)
    for i in range(k):
        c = not H[i, i] > 0.0
        for j in range(k):
            if j != i and H[i, j] != 0.0:
                c = True
        curved[i] = c
        if c:
            nc += 1
    cidx = np.empty(nc, dtype=np.int64)
    a = 0
    for i in range(k):
        if curved[i]:
            cidx[a] = i
            a += 1
    # the descent's Hessian H + P: eigenvalues below delta lifted to dc, the smallest at or above delta (delta if
    # none), so that it is no worse conditioned than H's convex part
    lam, V = np.linalg.eigh(H)
    dc = np.inf
    for i in range(k):
        if lam[i] >= delta:
            dc = min(dc, lam[i])
    if not np.isfinite(dc):
        dc = delta
    P = np.zeros((k, k))
    for e in range(k):
        if lam[e] < delta:
            s_e = dc - lam[e]
            for i in range(k):
                for j in range(k):
                    P[i, j] += s_e * V[i, e] * V[j, e]
    Hp = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            Hp[i, j] = H[i, j] + P[i, j]
    for i in range(k):
        for j in range(i):
            s = 0.5 * (Hp[i, j] + Hp[j, i])
            Hp[i, j] = s
            Hp[j, i] = s
    work = np.empty(work_size(k, m))
    init_work(work, k, m, tol, pd_tol, max(50, 10 * (k + m)))
    uo = np.empty(k)
    zl = np.empty(k)
    zu = np.empty(k)
    yr = np.empty(m)
    act = np.zeros(k + m, dtype=np.int8)
    S = (Hp, P, np.empty(k), uo, zl, zu, yr, act, work)
    R = (
        np.empty((k, k)),
        np.empty(k),
        uo,
        zl,
        zu,
        yr,
        act,
        work,
        np.empty(k),
        np.empty(nc),
        np.empty((k, k)),
        np.empty(k),
        np.empty(k),
        np.empty(k),
        np.empty((m, k)),
        np.empty(m),
        np.empty(k),
        np.empty(k),
        np.empty(k),
        np.empty(k),
    )
    w = np.empty(k)
    upper = np.inf
    for j in range(k):
        u[j] = np.nan
    lo = lb.copy()
    hi = ub.copy()
    # the root: the curved box tightened to the polytope; the tightening QPs' solutions are incumbent candidates
    Ho = np.zeros((k, k))
    for i in range(k):
        Ho[i, i] = _OBBT_RHO * hmax
    fo = np.zeros(k)
    for a in range(nc):
        j = cidx[a]
        for sgn in (1.0, -1.0):
            fo[j] = sgn
            dense_core(Ho, fo, lo, hi, G, h, uo, zl, zu, yr, act, work)
            fo[j] = 0.0
            st = int(work[QW_STATUS])
            if st == STATUS_INFEASIBLE:
                break
            if st != STATUS_OPTIMAL:
                continue
            # min over the box of sgn u_j + y'(G u - h), y >= 0: below sgn u_j on the feasible set
            bnd = 0.0
            for r in range(m):
                bnd -= max(yr[r], 0.0) * h[r]
            for i in range(k):
                c = sgn if i == j else 0.0
                for r in range(m):
                    c += max(yr[r], 0.0) * G[r, i]
                bnd += min(c * lo[i], c * hi[i])
            pad = 1e-9 * (ub[j] - lb[j]) + 1e-12 * abs(bnd)
            if sgn > 0.0:
                lo[j] = min(max(lo[j], bnd - pad), hi[j])
            else:
                hi[j] = max(min(hi[j], -bnd + pad), lo[j])
            for i in range(k):
                w[i] = min(max(uo[i], lb[i]), ub[i])
            val = _dca(H, f, lb, ub, G, h, k, w, _q(H, f, k, w), S)
            if val < upper:
                upper = val
                for i in range(k):
                    u[i] = w[i]
    HC = np.empty((nc, nc))
    for a in range(nc):
        for b in range(nc):
            HC[a, b] = H[cidx[a], cidx[b]]
    lminc = np.linalg.eigvalsh(HC)[0] if nc else 0.0
    w0 = np.empty(nc)
    for a in range(nc):
        j = cidx[a]
        if hi[j] - lo[j] < _MIN_WIDTH * (ub[j] - lb[j]):  # kept a little open (the relaxation's conditioning)
            c = 0.5 * (lo[j] + hi[j])
            half = 0.5 * _MIN_WIDTH * (ub[j] - lb[j])
            lo[j] = max(lb[j], c - half)
            hi[j] = min(ub[j], c + half)
        w0[a] = hi[j] - lo[j]

    if not _propagate(lo, hi, G, h, cidx, w0, 4):
        pass  # an empty root: its relaxation is certified infeasible below
    for j in range(k):
        box[0, j] = lo[j]
        box[1, j] = hi[j]
    cap = 256
    nlo = np.empty((cap, k))
    nhi = np.empty((cap, k))
    nv = np.empty((cap, k))
    ngap = np.empty((cap, k))
    ngr = np.empty((cap, k))
    nlb = np.empty(cap)
    nown = np.empty(cap)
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
    v = np.empty(k)
    gap = np.empty(k)
    grad = np.empty(k)
    cv = np.empty(k)
    cg = np.empty(k)
    cgr = np.empty(k)
    plo = np.empty(k)
    phi = np.empty(k)
    lower, code = _relax_rows(H, f, lo, hi, G, h, cidx, lminc, R, v, gap, grad)
    if code == 1:
        info[B_UPPER] = np.nan
        info[B_LOWER] = np.inf
        info[B_NODES] = 0
        info[B_STATUS] = STATUS_INFEASIBLE
        info[B_RELAX_FAILED] = 0
        for j in range(k):
            u[j] = np.nan
        return STATUS_INFEASIBLE
    if code == 2:
        failed += 1
    own = lower
    node_lb = lower
    have = True
    while True:
        if have:
            if code == 0:
                for j in range(k):
                    w[j] = v[j]
                val = _q(H, f, k, w)
                if val < upper:
                    val = _dca(H, f, lb, ub, G, h, k, w, val, S)
                    upper = val
                    for j in range(k):
                        u[j] = w[j]
            thr = gap_tol * max(1.0, abs(upper))
            if node_lb < upper - thr and _tighten(lo, hi, v, grad, own, upper - thr, cidx, w0):
                nodes += 1
                jb = -1
                gmax = 0.0
                for a in range(nc):
                    j = cidx[a]
                    if hi[j] - lo[j] > 2.0 * _MIN_WIDTH * w0[a] and gap[j] > gmax:
                        gmax = gap[j]
                        jb = j
                split = 0.0
                gsum = 0.0
                for a in range(nc):
                    gsum += max(gap[cidx[a]], 0.0)
                if jb >= 0 and np.isfinite(own) and 2.0 * gsum < _q(H, f, k, v) - own:
                    jb = -1  # the gaps at v explain little of the node's gap (v is far from the bound's minimiser)
                if jb < 0:
                    # no gap at v that explains the bound below the incumbent: bisect the widest
                    wmax = 0.0
                    for a in range(nc):
                        j = cidx[a]
                        rel = (hi[j] - lo[j]) / w0[a] if w0[a] > 0.0 else 0.0
                        if rel > 2.0 * _MIN_WIDTH and rel > wmax:
                            wmax = rel
                            jb = j
                    if jb >= 0:
                        split = 0.5 * (lo[jb] + hi[jb])
                else:
                    width = hi[jb] - lo[jb]
                    split = v[jb]
                    if code != 0 or not (lo[jb] + 1e-3 * width < split < hi[jb] - 1e-3 * width):
                        split = 0.5 * (lo[jb] + hi[jb])
                if jb >= 0:
                    for j in range(k):
                        plo[j] = lo[j]
                        phi[j] = hi[j]
                    for side in range(2):
                        for j in range(k):
                            lo[j] = plo[j]
                            hi[j] = phi[j]
                        if side == 0:
                            hi[jb] = split
                        else:
                            lo[jb] = split
                        if not _propagate(lo, hi, G, h, cidx, w0, 2):
                            continue
                        cown, ccode = _relax_rows(H, f, lo, hi, G, h, cidx, lminc, R, cv, cg, cgr)
                        if ccode == 1:
                            continue
                        if ccode == 2:
                            failed += 1
                        clb = max(cown, node_lb)
                        if ccode == 0:
                            for j in range(k):
                                w[j] = cv[j]
                            val = _q(H, f, k, w)
                            if val < upper or nodes <= _DCA_NODES:
                                val = _dca(H, f, lb, ub, G, h, k, w, val, S)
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
                                    ngr = _grow2(ngr, cap2)
                                    nlb = _grow1(nlb, cap2)
                                    nown = _grow1(nown, cap2)
                                    ncode = _grow1(ncode, cap2)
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
                                ngap[slot, j] = cg[j]
                                ngr[slot, j] = cgr[j]
                            nlb[slot] = clb
                            nown[slot] = cown if ccode == 0 or ccode == 3 else -np.inf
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
        own = nown[slot]
        for j in range(k):
            lo[j] = nlo[slot, j]
            hi[j] = nhi[slot, j]
            v[j] = nv[slot, j]
            gap[j] = ngap[slot, j]
            grad[j] = ngr[slot, j]
        free_slots[nfree] = slot
        nfree += 1
        code = ncode[slot]
        have = True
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
def bnb_rows_solve(H, f, lb, ub, G, h, gap_tol, node_limit, pd_tol, tol, u, info):  # pragma: no cover - compiled
    """The branch and bound of a non-convex QP with rows (decision D-GLOBAL-BNB): first
    :func:`dualmpc._numba.bnb.bnb_dir` (branching on the concave eigen-directions, at most ``BNB_FIRST_NODES``
    nodes) when ``H`` has at most ``BNB_DIRECTIONS_MAX`` negative eigenvalues, else :func:`bnb_rows` (branching
    on the variables, the whole node limit). When the first stops at its limit, the other runs on the box
    tightened by :func:`bnb_rows` (the same feasible set) with the whole node limit: the better point is kept
    and the larger lower bound (both are valid), and the problem is proved when they meet. Arguments and results
    as :func:`bnb_rows` (``info``'s node and failure counts are the sums of both searches')."""
    k = f.shape[0]
    lam = np.linalg.eigvalsh(H)
    neg = 0
    for i in range(lam.shape[0]):
        if lam[i] < 0.0:
            neg += 1
    box = np.empty((2, k))
    u2 = np.empty(k)
    info2 = np.empty(info.shape[0])
    first = min(node_limit, BNB_FIRST_NODES)  # the direction search, when it stalls, hands over early
    if neg <= BNB_DIRECTIONS_MAX:
        st = bnb_dir(H, f, lb, ub, G, h, gap_tol, first, pd_tol, tol, u, info)
        if st != STATUS_GAP:
            return st
        st2 = bnb_rows(H, f, lb, ub, G, h, gap_tol, node_limit, pd_tol, tol, u2, info2, box)
    else:
        st = bnb_rows(H, f, lb, ub, G, h, gap_tol, node_limit, pd_tol, tol, u, info, box)
        if st != STATUS_GAP:
            return st
        st2 = bnb_dir(H, f, box[0], box[1], G, h, gap_tol, node_limit, pd_tol, tol, u2, info2)
    if st2 != STATUS_GAP and st2 != STATUS_GLOBAL:
        return st
    lower = max(info[B_LOWER], info2[B_LOWER])
    if info2[B_UPPER] < info[B_UPPER]:
        for j in range(k):
            u[j] = u2[j]
        info[B_UPPER] = info2[B_UPPER]
    upper = info[B_UPPER]
    info[B_NODES] += info2[B_NODES]
    info[B_RELAX_FAILED] += info2[B_RELAX_FAILED]
    if st2 == STATUS_GLOBAL or upper - lower <= gap_tol * max(1.0, abs(upper)):
        info[B_LOWER] = min(lower, upper)
        info[B_STATUS] = STATUS_GLOBAL
        return STATUS_GLOBAL
    info[B_LOWER] = lower
    return STATUS_GAP
