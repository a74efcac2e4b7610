"""The separation and validation metrics: the one definition of each.

The numpy closed loop (:mod:`dualmpc.study.closed_loop`), :func:`dualmpc.study.evaluate.evaluate_policy` and
the tests (as the reference for the compiled kernels) all compute the metrics with these functions.

- separation gap ``S_t`` (eq. (24), ``eq:St``): :func:`separation_gap`;
- covariance sensitivity ``G_t`` (eq. (25), ``eq:Gt``; decision D-G-SCALING): :func:`covariance_sensitivity`;
- model error ``E_par`` (eq. (26), ``eq:Ecr``): :func:`model_error`;
- oracle mismatch ``M_orc`` (eq. (27), ``eq:Morc``): :func:`oracle_mismatch`;
- regulation stage cost (eq. (4), ``eq:ell_reg``) and ``J_reg``: :func:`stage_cost`, :func:`cumulative_cost`;
- exact and approximate one-step information gain (eqs. (12)/(14) and (16)): :func:`information_gain`,
  :func:`information_gain_approx`;
- ``tr Sigma``: :func:`trace_cov`.

The functions take arrays with any leading batch shape. The ``*_unchecked`` forms skip the argument checks
(for the closed loop's inner loop); the checked forms validate and then call them, so both give the same
numbers bit for bit.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import ShapeError
from dualmpc.model.belief import phi_times, sigma_phi_t
from dualmpc.model.information import info_weight, info_weight_unchecked

__all__ = [
    "covariance_sensitivity",
    "cumulative_cost",
    "information_gain",
    "information_gain_approx",
    "information_gain_approx_unchecked",
    "information_gain_unchecked",
    "model_error",
    "model_error_unchecked",
    "oracle_mismatch",
    "separation_gap",
    "stage_cost",
    "trace_cov",
]

F64 = NDArray[np.float64]


def separation_gap(u_dual: ArrayLike, u_ce: ArrayLike) -> F64:
    """Separation gap ``S_t = ||u_dual - u_CE||_2`` over the last axis (eq. (24), ``eq:St``).

    Parameters
    ----------
    u_dual, u_ce : array_like, shape (..., m)
        First inputs of the dual and the CE MPC at the same belief (eq. (23)).

    Returns
    -------
    ndarray, shape (...)
    """
    return np.linalg.norm(np.asarray(u_dual, dtype=float) - np.asarray(u_ce, dtype=float), axis=-1)


def covariance_sensitivity(u_dual_eps: ArrayLike, u_dual: ArrayLike, Sigma: ArrayLike, *, eps: float) -> F64:
    """Covariance sensitivity ``G_t = ||pi(.., (1+eps) Sigma) - pi(.., Sigma)||_2 / (eps ||Sigma||_F)`` (eq. (25)).

    The whole ``Sigma`` is scaled by ``1 + eps`` and the norm is the Frobenius norm of the whole
    ``Sigma`` (decision D-G-SCALING).

    Parameters
    ----------
    u_dual_eps, u_dual : array_like, shape (..., m)
        Dual inputs at ``(1 + eps) Sigma`` and at ``Sigma``.
    Sigma : array_like, shape (..., p, p)
        The posterior covariance.
    eps : float
        The perturbation, ``> 0``.

    Returns
    -------
    ndarray, shape (...)
    """
    e = v.scalar("eps", eps, low=0.0, low_open=True)
    num = np.linalg.norm(np.asarray(u_dual_eps, dtype=float) - np.asarray(u_dual, dtype=float), axis=-1)
    return num / (e * np.linalg.norm(np.asarray(Sigma, dtype=float), axis=(-2, -1)))


def model_error(theta_hat: ArrayLike, theta_true: ArrayLike, *, n: int) -> F64:
    """Model error ``E_par = ||mat(theta_hat) - Theta*||_F`` (eq. (26), ``eq:Ecr``).

    The Frobenius norm of ``mat(d)`` is the Euclidean norm of ``d``, so it is computed on the vectors.

    Parameters
    ----------
    theta_hat, theta_true : array_like, shape (..., p)
        Posterior mean and true parameters, ``vec([A B])``, ``p = n (n + m)``.
    n : int
        Number of states.

    Returns
    -------
    ndarray, shape (...)
    """
    nn = v.integer("n", n, low=1)
    th = np.asarray(theta_hat, dtype=float)
    if th.ndim < 1 or th.shape[-1] % nn or th.shape[-1] <= nn * nn:
        raise ShapeError(f"theta_hat: expected length n (n + m) with n = {nn}, m >= 1, found shape {th.shape}")
    return model_error_unchecked(th, np.asarray(theta_true, dtype=float))


def model_error_unchecked(theta_hat: F64, theta_true: F64) -> F64:
    """:func:`model_error` without argument checks."""
    return np.linalg.norm(np.asarray(theta_hat, dtype=float) - np.asarray(theta_true, dtype=float), axis=-1)


def oracle_mismatch(u: ArrayLike, u_oracle: ArrayLike) -> F64:
    """Oracle mismatch ``M_orc = ||u - u_orc||_2`` (eq. (27), ``eq:Morc``).

    Parameters
    ----------
    u, u_oracle : array_like, shape (..., m)
        The applied input and the oracle MPC's input at the same state.

    Returns
    -------
    ndarray, shape (...)
    """
    return np.linalg.norm(np.asarray(u, dtype=float) - np.asarray(u_oracle, dtype=float), axis=-1)


def stage_cost(x: ArrayLike, u: ArrayLike, *, Q: ArrayLike, R: ArrayLike) -> F64:
    """Regulation stage cost ``l_reg(x, u) = x' Q x + u' R u`` (eq. (4), ``eq:ell_reg``).

    Parameters
    ----------
    x : array_like, shape (..., n)
    u : array_like, shape (..., m)
    Q : array_like, shape (n, n)
    R : array_like, shape (m, m)

    Returns
    -------
    ndarray, shape (...)
    """
    xa = np.asarray(x, dtype=float)
    ua = np.asarray(u, dtype=float)
    return np.einsum("...i,ij,...j->...", xa, np.asarray(Q, dtype=float), xa) + np.einsum(
        "...i,ij,...j->...", ua, np.asarray(R, dtype=float), ua
    )


def cumulative_cost(stage: ArrayLike, *, axis: int = -1) -> F64:
    """Cumulative regulation cost ``J_reg,t = sum_{i <= t} l_reg(x_i, u_i)`` along ``axis`` (D-INDEXING)."""
    return np.cumsum(np.asarray(stage, dtype=float), axis=axis)


def trace_cov(Sigma: ArrayLike) -> F64:
    """``tr Sigma`` over the last two axes."""
    return np.trace(np.asarray(Sigma, dtype=float), axis1=-2, axis2=-1)


def information_gain_unchecked(Sigma: F64, z: F64, sigma_w2: float, n: int) -> F64:
    """:func:`information_gain` without argument checks (arrays of the documented shapes)."""
    Nmat = sigma_w2 * np.eye(n) + phi_times(sigma_phi_t(Sigma, z, n), z, n)
    return np.asarray(np.linalg.slogdet(Nmat / sigma_w2)[1])


def information_gain(Sigma: ArrayLike, z: ArrayLike, *, sigma_w2: float, n: int) -> F64:
    """Exact one-step information gain ``log det(Sigma_{t+1}^{-1}) - log det(Sigma_t^{-1})`` (eq. (12)).

    Computed by the determinant lemma as ``log det(I + Sigma (z z' kron I_n) / sigma_w2)`` (eq. (14))
    ``= log det(N_t / sigma_w2)`` with the ``n x n`` innovation covariance ``N_t`` of eq. (5).

    Parameters
    ----------
    Sigma : array_like, shape (..., p, p)
        Positive definite posterior covariance, ``p = n (n + m)``.
    z : array_like, shape (..., n + m)
        The regressor ``[x; u]`` of the step.
    sigma_w2 : float
        Noise variance, ``> 0``.
    n : int
        Number of states.

    Returns
    -------
    ndarray, shape (...)
    """
    s2 = v.scalar("sigma_w2", sigma_w2, low=0.0, low_open=True)
    n = v.integer("n", n, low=1)
    za = v.array("z", z, (None,))
    p = n * za.shape[-1]
    S = v.positive_definite("Sigma", v.array("Sigma", Sigma, (p, p)))
    return information_gain_unchecked(S, za, s2, n)


def information_gain_approx_unchecked(Sigma: F64, z: F64, sigma_w2: float, n: int) -> F64:
    """:func:`information_gain_approx` without argument checks."""
    W = info_weight_unchecked(Sigma, sigma_w2, n)
    return np.asarray(np.einsum("...i,...ij,...j->...", z, W, z))


def information_gain_approx(Sigma: ArrayLike, z: ArrayLike, *, sigma_w2: float, n: int) -> F64:
    """First-order approximation ``tr(Sigma (z z' kron I_n)) / sigma_w2 = z' W(Sigma) z`` (eq. (16)).

    Parameters
    ----------
    Sigma : array_like, shape (..., p, p)
        Posterior covariance, ``p = n (n + m)``.
    z : array_like, shape (..., n + m)
        The regressor ``[x; u]`` of the step.
    sigma_w2 : float
        Noise variance, ``> 0``.
    n : int
        Number of states.

    Returns
    -------
    ndarray, shape (...)
    """
    W = info_weight(Sigma, sigma_w2=sigma_w2, n=n)
    za = v.array("z", z, (None,))
    return np.asarray(np.einsum("...i,...ij,...j->...", za, W, za))
