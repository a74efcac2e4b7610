"""Separation metrics (eq:St, eq:Gt) and validation metrics (eq:Ecr, eq:Morc, J_reg, tr Sigma)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.model.belief import mat

__all__ = [
    "covariance_sensitivity",
    "cumulative_cost",
    "model_error",
    "oracle_mismatch",
    "separation_gap",
    "stage_cost",
    "trace_cov",
]

F64 = NDArray[np.float64]


def separation_gap(u_dual: ArrayLike, u_ce: ArrayLike) -> F64:
    """``S_t = ||u_dual - u_CE||_2`` over the last axis (eq:St)."""
    return np.linalg.norm(np.asarray(u_dual, dtype=float) - np.asarray(u_ce, dtype=float), axis=-1)


def covariance_sensitivity(u_dual_eps: ArrayLike, u_dual: ArrayLike, Sigma: ArrayLike, *, eps: float) -> F64:
    """``G_t = ||pi(.., (1+eps) Sigma) - pi(.., Sigma)||_2 / (eps ||Sigma||_F)`` (eq:Gt; decision 8).

    Parameters
    ----------
    u_dual_eps, u_dual : array_like, shape (..., m)
        Dual inputs at ``(1 + eps) Sigma`` and at ``Sigma``.
    Sigma : array_like, shape (..., p, p)
    eps : float
        The perturbation, ``> 0``.
    """
    e = v.scalar("eps", eps, low=0.0, low_open=True)
    num = np.linalg.norm(np.asarray(u_dual_eps, dtype=float) - np.asarray(u_dual, dtype=float), axis=-1)
    return num / (e * np.linalg.norm(np.asarray(Sigma, dtype=float), axis=(-2, -1)))


def model_error(theta_hat: ArrayLike, theta_true: ArrayLike, *, n: int) -> F64:
    """``E_par = ||mat(theta_hat) - Theta*||_F`` (eq:Ecr)."""
    return np.linalg.norm(mat(theta_hat, n) - mat(theta_true, n), axis=(-2, -1))


def oracle_mismatch(u: ArrayLike, u_oracle: ArrayLike) -> F64:
    """``M_orc = ||u - u_orc||_2`` (eq:Morc)."""
    return np.linalg.norm(np.asarray(u, dtype=float) - np.asarray(u_oracle, dtype=float), axis=-1)


def stage_cost(x: ArrayLike, u: ArrayLike, *, Q: ArrayLike, R: ArrayLike) -> F64:
    """``l_reg(x, u) = x' Q x + u' R u`` (eq:ell_reg)."""
    xa = np.asarray(x, dtype=float)
    ua = np.asarray(u, dtype=float)
    return np.einsum("...i,ij,...j->...", xa, np.asarray(Q, dtype=float), xa) + np.einsum(
        "...i,ij,...j->...", ua, np.asarray(R, dtype=float), ua
    )


def cumulative_cost(stage: ArrayLike, *, axis: int = -1) -> F64:
    """``J_reg,t = sum_{i <= t} l_reg(x_i, u_i)`` along ``axis`` (decision 6)."""
    return np.cumsum(np.asarray(stage, dtype=float), axis=axis)


def trace_cov(Sigma: ArrayLike) -> F64:
    """``tr Sigma`` over the last two axes."""
    return np.trace(np.asarray(Sigma, dtype=float), axis1=-2, axis2=-1)
