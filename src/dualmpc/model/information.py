"""The information weight ``W(Sigma)`` (eq:W), the dual stage matrix ``L(Sigma)`` (eq:L) and convexity limits.

With the paper's numbers (``Sigma_0 = I_6``, ``sigma_w^2 = 5e-4``, ``alpha = 1``) ``W = 4000 I_3``
and ``L(Sigma_0)`` is indefinite (decision D-NONCONVEX): :func:`max_alpha_stage` and
:func:`max_alpha_hessian` give the largest exploration weights for which ``L`` and the
condensed Hessian stay positive definite.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import ShapeError
from dualmpc.qp.condense import condense

__all__ = ["info_weight", "max_alpha_hessian", "max_alpha_stage", "stage_matrix"]

F64 = NDArray[np.float64]


def info_weight_unchecked(Sigma: F64, sigma_w2: float, n: int) -> F64:
    p = Sigma.shape[-1]
    d = p // n
    S = Sigma.reshape(*Sigma.shape[:-2], d, n, d, n)
    return np.einsum("...iaja->...ij", S) / sigma_w2


def info_weight(Sigma: ArrayLike, *, sigma_w2: float, n: int) -> F64:
    """``W(Sigma)`` with ``[W]_ij = tr(Sigma_ij) / sigma_w^2`` over the ``n x n`` blocks of Sigma (eq:W).

    ``z' W(Sigma) z = tr(Sigma (z z' kron I_n)) / sigma_w^2`` (eq:W_definition).

    Parameters
    ----------
    Sigma : array_like, shape (..., p, p)
        Covariance of ``theta = vec([A B])``, ``p = n (n + m)``.
    sigma_w2 : float
        Noise variance (> 0).
    n : int
        State dimension.

    Returns
    -------
    ndarray, shape (..., n + m, n + m)
    """
    s2 = v.scalar("sigma_w2", sigma_w2, low=0.0, low_open=True)
    nn = v.integer("n", n, low=1)
    S = v.array("Sigma", Sigma, (None, None))
    p = S.shape[-1]
    if S.shape[-2] != p or p % nn:
        raise ShapeError(f"Sigma: expected shape (..., p, p) with p a multiple of n = {nn}, found {S.shape}")
    S = v.positive_definite("Sigma", S, semi=True)
    return info_weight_unchecked(S, s2, nn)


def stage_matrix(Q: F64, R: F64, W: F64 | None = None, alpha: float = 0.0) -> F64:
    """``L = blkdiag(Q, R) - alpha W`` (eq:L); with ``W = None`` the CE stage matrix ``blkdiag(Q, R)``."""
    n, m = Q.shape[-1], R.shape[-1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = Q
    M[n:, n:] = R
    if W is None or alpha == 0.0:
        return M if W is None else np.broadcast_to(M, W.shape).copy()
    return M - alpha * W


def max_alpha_pencil(M: F64, K: F64) -> F64:
    """Sup of ``alpha >= 0`` with ``M - alpha K`` positive definite, for PD ``M`` and symmetric ``K``.

    ``M - alpha K > 0`` iff ``alpha * lambda_max(C^{-1} K C^{-T}) < 1`` with ``M = C C'``;
    infinite where ``lambda_max <= 0``. Batched over leading dimensions.
    """
    Mb, Kb = np.broadcast_arrays(M, K)
    C = np.linalg.cholesky(Mb)
    Y = np.linalg.solve(C, Kb)  # C^{-1} K
    S = np.linalg.solve(C, np.swapaxes(Y, -1, -2))  # C^{-1} K C^{-T} (K symmetric)
    lmax = np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, -1, -2)))[..., -1]
    with np.errstate(divide="ignore"):
        return np.where(lmax > 0.0, 1.0 / np.where(lmax > 0.0, lmax, 1.0), np.inf)


def max_alpha_stage(Sigma: ArrayLike, *, Q: ArrayLike, R: ArrayLike, sigma_w2: float) -> F64:
    """The supremum of ``alpha`` for which ``L(Sigma) = blkdiag(Q, R) - alpha W(Sigma)`` is positive definite.

    ``L`` is positive definite exactly for ``0 <= alpha < max_alpha_stage``; ``inf`` where ``W = 0``.

    Returns
    -------
    ndarray, shape (...)
    """
    Qa = v.positive_definite("Q", v.array("Q", Q, (None, None), batch=False))
    Ra = v.positive_definite("R", v.array("R", R, (None, None), batch=False))
    W = info_weight(Sigma, sigma_w2=sigma_w2, n=Qa.shape[0])
    return max_alpha_pencil(stage_matrix(Qa, Ra), W)


def max_alpha_hessian(
    A: ArrayLike,
    B: ArrayLike,
    Sigma: ArrayLike,
    *,
    Q: ArrayLike,
    R: ArrayLike,
    P: ArrayLike,
    N: int,
    sigma_w2: float,
) -> F64:
    """The supremum of ``alpha`` for which the condensed Hessian of eq:dual_mpc is positive definite.

    The Hessian is affine in alpha, ``H(alpha) = H_CE - alpha H_W``, with ``H_CE`` positive
    definite (``R > 0``), so the bound is ``1 / lambda_max(H_CE^{-1/2} H_W H_CE^{-1/2})``.
    It is never smaller than :func:`max_alpha_stage`.

    Returns
    -------
    ndarray, shape (...)
    """
    Qa = v.positive_definite("Q", v.array("Q", Q, (None, None), batch=False))
    Ra = v.positive_definite("R", v.array("R", R, (None, None), batch=False))
    Pa = v.positive_definite("P", v.array("P", P, (None, None), batch=False))
    Nn = v.integer("N", N, low=1)
    n = Qa.shape[0]
    Aa = v.array("A", A, (n, n))
    Ba = v.array("B", B, (n, Ra.shape[0]))
    W = info_weight(Sigma, sigma_w2=sigma_w2, n=n)
    x0 = np.zeros(n)
    H_ce = condense(Aa, Ba, x0, stage_matrix(Qa, Ra), Pa, Nn).H
    # H_W: the Hessian of sum_k z_k' W z_k (no terminal term), so H(alpha) = H_ce - alpha H_W
    H_w = condense(Aa, Ba, x0, W, np.zeros_like(Pa), Nn).H
    return max_alpha_pencil(H_ce, H_w)
