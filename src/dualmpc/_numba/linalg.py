"""Small dense linear algebra for the compiled kernels: Cholesky factors and eigenvalue bounds.

Plain loops on small matrices (a few to a few dozen rows), written so that the operations and their order are
fixed: the same data give the same bits in every kernel that calls them.
"""

# mypy: allow-untyped-defs

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dualmpc._numba.specialize import into_fixed_size


@njit(cache=True, nogil=True)
def nmax(a, b):  # pragma: no cover - compiled
    """max(a, b), NaN if either is NaN (numba's max drops a NaN second argument)."""
    if a >= b:
        return a
    if a < b:
        return b
    return np.nan


@njit(cache=True, nogil=True)
def chol(A, k, L, tol):  # pragma: no cover - compiled
    """Lower Cholesky factor of ``A[:k, :k]`` into ``L``; False if a pivot is ``<= tol``."""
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


@njit(cache=True, nogil=True, inline=into_fixed_size)
def chol_solve(L, k, b, out):  # pragma: no cover - compiled
    """Solve ``(L L') out = b`` for the first k entries (forward, then back substitution)."""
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


@njit(cache=True, nogil=True)
def eig3(a00, a11, a22, a01, a02, a12):  # pragma: no cover - compiled
    """Smallest and largest eigenvalue of a symmetric 3 x 3 matrix (trigonometric closed form).

    Accurate to a few ulps of ``||A||``, like a Jacobi or LAPACK solver, except where two eigenvalues nearly
    coincide (``|r| -> 1``): there ``acos`` amplifies rounding by ``1 / sqrt(1 - r^2)`` (half the digits lost at a
    double eigenvalue, e.g. a rank-1 PSD matrix), so it returns NaN for ``|r| > 0.999`` (amplification <= ~22) and
    the caller uses Jacobi rotations instead.
    """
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
def eig_min_max(A, b, k, W):  # pragma: no cover - compiled
    """Smallest and largest eigenvalue of the symmetric ``A[b]`` (k x k; ``A`` of shape (nb, k, k)).

    Closed form for k <= 3 (:func:`eig3`, unless it declines), else cyclic Jacobi rotations on ``W`` (flat
    scratch of k * k entries, row stride k). A single matrix is passed as an array of shape (1, k, k), b = 0.
    """
    if k == 1:
        return A[b, 0, 0], A[b, 0, 0]
    if k == 2:
        h = 0.5 * (A[b, 0, 0] + A[b, 1, 1])
        r = math.sqrt((0.5 * (A[b, 0, 0] - A[b, 1, 1])) ** 2 + A[b, 0, 1] * A[b, 1, 0])
        return h - r, h + r
    if k == 3:
        lo, hi = eig3(A[b, 0, 0], A[b, 1, 1], A[b, 2, 2], A[b, 0, 1], A[b, 0, 2], A[b, 1, 2])
        if not math.isnan(lo):
            return lo, hi
        # near-repeated eigenvalues: Jacobi below
    for i in range(k):
        for j in range(k):
            W[i * k + j] = A[b, i, j]
    for _sweep in range(60):
        off = 0.0
        tot = 0.0
        for i in range(k):
            for j in range(k):
                w = W[i * k + j]
                if i != j:
                    off += w * w
                tot += w * w
        if off <= 1e-30 * tot or off == 0.0:
            break
        for p in range(k - 1):
            for q in range(p + 1, k):
                apq = W[p * k + q]
                if apq == 0.0:
                    continue
                theta = (W[q * k + q] - W[p * k + p]) / (2.0 * apq)
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for r in range(k):
                    wrp = W[r * k + p]
                    wrq = W[r * k + q]
                    W[r * k + p] = c * wrp - s * wrq
                    W[r * k + q] = s * wrp + c * wrq
                for r in range(k):
                    wpr = W[p * k + r]
                    wqr = W[q * k + r]
                    W[p * k + r] = c * wpr - s * wqr
                    W[q * k + r] = s * wpr + c * wqr
    lo = W[0]
    hi = W[0]
    for i in range(1, k):
        lo = min(lo, W[i * k + i])
        hi = max(hi, W[i * k + i])
    return lo, hi
