"""Compiled kernels of the dynamic program of the scalar unknown-gain problem (:mod:`dualmpc.model.bayes`).

The value table of one stage is an array ``V[ix, imu, is2]`` on the grid ``x_i = x_lo + i hx``,
``mu_j = mu_lo + j hmu``, ``log s2_k = ls_lo + k hls``. It is read by :func:`interp`: Catmull-Rom cubic in ``x``
(the end intervals use a ghost node from the quadratic through the three end nodes, so that the interpolant
reproduces quadratics everywhere) with quadratic extrapolation beyond the grid, Catmull-Rom cubic in ``mu``
(clamped to the grid) and linear in ``log s2`` (clamped).

:func:`objective` is the one-step Bellman objective ``q x^2 + r u^2 + E V(x+, mu+, s2+)`` by Gauss-Hermite
quadrature over the standardised ``x+``; :func:`minimise` minimises it over the input box: the best of ``n_u``
evenly spaced inputs, then golden-section search on the two grid cells around it down to a bracket of ``u_tol``.

Entry points: :func:`sweep_range` (one backward step over a contiguous block of flat grid indices; the model
module hands blocks to threads, the kernel releases the GIL), :func:`policy_range` and :func:`value_range` (at
arbitrary states).
"""

# mypy: allow-untyped-defs

from __future__ import annotations

import math

from numba import njit

INV_PHI = 0.6180339887498949
"""``1 / golden ratio``: the golden-section bracket shrinks by this factor per evaluation."""


@njit(cache=True, nogil=True)
def cubic_axis(s, n, extrapolate):
    """Base index ``j`` and weights of nodes ``j .. j+3`` at grid position ``s`` (in units of the spacing).

    Catmull-Rom inside; the end intervals take the missing neighbour from the quadratic through the three end
    nodes (``f_-1 = 3 f_0 - 3 f_1 + f_2``), so quadratics are reproduced exactly. Outside ``[0, n-1]``:
    quadratic extrapolation through the three end nodes (``extrapolate``) or the end value (clamp). ``n >= 4``.
    """
    last = n - 1.0
    if s < 0.0:
        if extrapolate:
            return 0, 0.5 * (s - 1.0) * (s - 2.0), -s * (s - 2.0), 0.5 * s * (s - 1.0), 0.0
        s = 0.0
    if s > last:
        if extrapolate:
            d = s - last
            return n - 4, 0.0, 0.5 * d * (d + 1.0), -d * (d + 2.0), 0.5 * (d + 1.0) * (d + 2.0)
        s = last
    i = int(s)  # s >= 0 here: truncation is floor
    if i > n - 2:
        i = n - 2
    t = s - i
    t2 = t * t
    t3 = t2 * t
    wm = 0.5 * (-t3 + 2.0 * t2 - t)
    w0 = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
    w1 = 0.5 * (-3.0 * t3 + 4.0 * t2 + t)
    w2 = 0.5 * (t3 - t2)
    if i == 0:
        return 0, w0 + 3.0 * wm, w1 - 3.0 * wm, w2 + wm, 0.0
    if i == n - 2:
        return n - 4, 0.0, wm + w2, w0 - 3.0 * w2, w1 + 3.0 * w2
    return i - 1, wm, w0, w1, w2


@njit(cache=True, nogil=True)
def interp(V, x, mu, s2, g):
    """``V`` (n_x, n_mu, n_s2) at ``(x, mu, s2)``; ``g`` = (x_lo, hx, mu_lo, hmu, ls_lo, hls) (module docstring)."""
    nx, nmu, ns2 = V.shape
    jx, ax0, ax1, ax2, ax3 = cubic_axis((x - g[0]) / g[1], nx, True)
    jm, am0, am1, am2, am3 = cubic_axis((mu - g[2]) / g[3], nmu, False)
    sk = (math.log(s2) - g[4]) / g[5]
    if sk < 0.0:
        sk = 0.0
    if sk > ns2 - 1.0:
        sk = ns2 - 1.0
    k = int(sk)  # sk >= 0 here
    if k > ns2 - 2:
        k = ns2 - 2
    b1 = sk - k
    b0 = 1.0 - b1
    wx = (ax0, ax1, ax2, ax3)
    wm = (am0, am1, am2, am3)
    acc = 0.0
    for a in range(4):
        if wx[a] == 0.0:
            continue
        inner = 0.0
        for c in range(4):
            if wm[c] == 0.0:
                continue
            inner += wm[c] * (b0 * V[jx + a, jm + c, k] + b1 * V[jx + a, jm + c, k + 1])
        acc += wx[a] * inner
    return acc


@njit(cache=True, nogil=True)
def objective(u, x, mu, s2, Vn, g, prob, z, w):
    """``q x^2 + r u^2 + sum_k w_k Vn(x+_k, mu+_k, s2+)`` with ``x+_k = a x + mu u + sd z_k``, ``sd^2 = sw2 + s2 u^2``.

    ``prob`` = (a, sigma_w2, q, r); ``z``, ``w``: Gauss-Hermite nodes and weights of the standard normal (weights
    summing to one). ``mu+_k = mu + s2 u z_k / sd`` and ``s2+ = s2 sw2 / sd^2`` are the Bayesian update at
    ``x+_k``.
    """
    a = prob[0]
    sw2 = prob[1]
    var = sw2 + s2 * u * u
    sd = math.sqrt(var)
    s2n = s2 * sw2 / var
    mean = a * x + mu * u
    gain = s2 * u / sd
    acc = 0.0
    for k in range(z.shape[0]):
        acc += w[k] * interp(Vn, mean + sd * z[k], mu + gain * z[k], s2n, g)
    return prob[2] * x * x + prob[3] * u * u + acc


@njit(cache=True, nogil=True)
def minimise(x, mu, s2, Vn, g, prob, z, w, u_lo, u_hi, n_u, u_tol):
    """``(u*, J(u*))``: best of ``n_u`` evenly spaced inputs on ``[u_lo, u_hi]``, refined by golden section to ``u_tol``."""
    du = (u_hi - u_lo) / (n_u - 1)
    best = 0
    jbest = math.inf
    for i in range(n_u):
        u = u_lo + i * du if i < n_u - 1 else u_hi
        j = objective(u, x, mu, s2, Vn, g, prob, z, w)
        if j < jbest:
            jbest = j
            best = i
    ubest = u_lo + best * du if best < n_u - 1 else u_hi
    lo = u_lo + (best - 1) * du if best > 0 else u_lo
    hi = u_lo + (best + 1) * du if best < n_u - 1 else u_hi
    if hi > u_hi:
        hi = u_hi
    c = hi - INV_PHI * (hi - lo)
    d = lo + INV_PHI * (hi - lo)
    fc = objective(c, x, mu, s2, Vn, g, prob, z, w)
    fd = objective(d, x, mu, s2, Vn, g, prob, z, w)
    while hi - lo > u_tol:
        if fc <= fd:
            hi = d
            d = c
            fd = fc
            c = hi - INV_PHI * (hi - lo)
            fc = objective(c, x, mu, s2, Vn, g, prob, z, w)
        else:
            lo = c
            c = d
            fc = fd
            d = lo + INV_PHI * (hi - lo)
            fd = objective(d, x, mu, s2, Vn, g, prob, z, w)
    if fc <= fd:
        um, fm = c, fc
    else:
        um, fm = d, fd
    # the refinement never returns worse than the best grid input (a bracket end can be the optimum)
    if fm <= jbest:
        return um, fm
    return ubest, jbest


@njit(cache=True, nogil=True)
def sweep_range(Vn, Vt, Ut, xs, mus, s2s, g, prob, z, w, u_lo, u_hi, n_u, u_tol, i0, i1):
    """One backward step on flat grid indices ``i0 .. i1-1``: ``Vt[ix, imu, is2] = min_u J`` and ``Ut`` its minimiser."""
    nmu = mus.shape[0]
    ns2 = s2s.shape[0]
    for flat in range(i0, i1):
        ix = flat // (nmu * ns2)
        rem = flat - ix * nmu * ns2
        im = rem // ns2
        ik = rem - im * ns2
        u, j = minimise(xs[ix], mus[im], s2s[ik], Vn, g, prob, z, w, u_lo, u_hi, n_u, u_tol)
        Vt[ix, im, ik] = j
        Ut[ix, im, ik] = u


@njit(cache=True, nogil=True)
def policy_range(Vn, x, mu, s2, g, prob, z, w, u_lo, u_hi, n_u, u_tol, out_u, out_j, i0, i1):
    """The minimiser (``out_u``) and minimum (``out_j``) of the Bellman objective at states ``i0 .. i1-1``."""
    for i in range(i0, i1):
        u, j = minimise(x[i], mu[i], s2[i], Vn, g, prob, z, w, u_lo, u_hi, n_u, u_tol)
        out_u[i] = u
        out_j[i] = j


@njit(cache=True, nogil=True)
def value_range(V, x, mu, s2, g, out, i0, i1):
    """``out[i] = interp(V, x[i], mu[i], s2[i])`` for ``i0 .. i1-1``."""
    for i in range(i0, i1):
        out[i] = interp(V, x[i], mu[i], s2[i], g)
