"""Prediction matrices and the condensed MPC QP, compiled (the numbers of :mod:`dualmpc.qp.condense`).

With ``X = Om x0 + Ga U`` over the horizon, the stage and terminal costs become ``1/2 U' H U + f' U``
(:func:`condense_full`); a model whose QP is reused from many initial states gets ``H`` and ``F`` with
``f = F x0`` once (:func:`condense_hf`, :func:`apply_f`).
"""

# mypy: allow-untyped-defs

from __future__ import annotations

from numba import njit

from dualmpc._numba.specialize import into_fixed_size


@njit(cache=True, nogil=True, inline=into_fixed_size)
def prediction(A, B, n, m, N, Om, Ga):  # pragma: no cover - compiled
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


@njit(cache=True, nogil=True, inline=into_fixed_size)
def condense_full(Om, Ga, x0, L, P, n, m, N, H, f, with_terminal, Ox, T1, Y):  # pragma: no cover - compiled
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


@njit(cache=True, nogil=True)
def condense_hf(Om, Ga, L, P, n, m, N, H, F, T1, Y, Z):  # pragma: no cover - compiled
    """H (symmetric) and F (k, n) with f = F x0 for a model whose condensed QP is reused over many x0.

    The same sums as :func:`condense_full` with the terminal cost, with ``x0`` left out, for the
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


@njit(cache=True, nogil=True, inline=into_fixed_size)
def apply_f(F, x, k, n, f):  # pragma: no cover - compiled
    """f = F x."""
    for a in range(k):
        s = 0.0
        for b in range(n):
            s += F[a, b] * x[b]
        f[a] = s
