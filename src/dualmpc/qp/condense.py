"""Prediction matrices and condensed QP data for the CE (eq:ce_mpc) and dual (eq:dual_mpc) MPC.

For a model ``x_{k+1} = A x_k + B u_k`` and input sequence ``U = [u_0; ...; u_{N-1}]``
(stacked time-major, shape ``N m``), the predicted states ``X = [x_0; ...; x_N]`` are
``X = Omega x_0 + Gamma U``. With a stage matrix ``L = [[Lxx, Lxu], [Lux, Luu]]`` on
``z_k = [x_k; u_k]`` for ``k = 0..N-1`` (D-STAGE-K0: the ``k = 0`` term is included) and a
terminal cost ``x_N' P x_N``, the MPC cost is

    J(U) = 1/2 U' H U + f' U + c.

Every function broadcasts over leading batch dimensions of ``A``, ``B``, ``x0`` and ``L``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import ShapeError

__all__ = ["CondensedQP", "condense", "condense_stages", "mpc_cost", "predict_states", "prediction_matrices"]

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class CondensedQP:
    """Condensed MPC cost ``J(U) = 1/2 U' H U + f' U + c``.

    Attributes
    ----------
    H : ndarray, shape (..., N m, N m)
    f : ndarray, shape (..., N m)
    c : ndarray, shape (...)
        The constant ``x_0' Omega' Qbar Omega x_0``, so that ``J`` equals the MPC cost exactly.
    """

    H: F64
    f: F64
    c: F64


def _check_sizes(A: F64, B: F64, x0: F64, L: F64, P: F64, *, stages: bool = False) -> None:
    """Sizes and batch shapes of the condensing arguments: :class:`ShapeError` naming them, not numpy's error."""
    if A.ndim < 2 or B.ndim < 2 or A.shape[-2:] != (B.shape[-2], B.shape[-2]) or min(B.shape[-2:]) < 1:
        raise ShapeError(f"A, B: expected shapes (..., n, n), (..., n, m) with n, m >= 1, found {A.shape}, {B.shape}")
    n, m = B.shape[-2:]
    lk = 3 if stages else 2
    if x0.ndim < 1 or x0.shape[-1] != n:
        raise ShapeError(f"x0: expected shape (..., {n}), found {x0.shape}")
    if L.ndim < lk or L.shape[-2:] != (n + m, n + m):
        raise ShapeError(f"L: expected shape (...,{' N,' if stages else ''} {n + m}, {n + m}), found {L.shape}")
    if P.ndim < 2 or P.shape[-2:] != (n, n):
        raise ShapeError(f"P: expected shape (..., {n}, {n}), found {P.shape}")
    v.batch_shape(A=A.shape[:-2], B=B.shape[:-2], x0=x0.shape[:-1], L=L.shape[:-lk], P=P.shape[:-2])


def prediction_matrices(A: F64, B: F64, N: int) -> tuple[F64, F64]:
    """``Omega`` (..., (N+1) n, n) and ``Gamma`` (..., (N+1) n, N m) with ``X = Omega x0 + Gamma U``."""
    n, m = B.shape[-2], B.shape[-1]
    batch = v.batch_shape(A=A.shape[:-2], B=B.shape[:-2])
    A = np.broadcast_to(A, (*batch, n, n))
    B = np.broadcast_to(B, (*batch, n, m))
    Omega = np.empty((*batch, N + 1, n, n))
    Omega[..., 0, :, :] = np.eye(n)
    for k in range(1, N + 1):
        Omega[..., k, :, :] = A @ Omega[..., k - 1, :, :]
    # Gamma block (k, j) = A^{k-1-j} B for j < k
    AkB = Omega[..., :N, :, :] @ B[..., None, :, :]  # (..., N, n, m): A^i B
    Gamma = np.zeros((*batch, N + 1, n, N, m))
    for k in range(1, N + 1):
        for j in range(k):
            Gamma[..., k, :, j, :] = AkB[..., k - 1 - j, :, :]
    return (
        Omega.reshape(*batch, (N + 1) * n, n),
        Gamma.reshape(*batch, (N + 1) * n, N * m),
    )


def condense(A: F64, B: F64, x0: F64, L: F64, P: F64, N: int) -> CondensedQP:
    """Condensed cost of ``sum_{k<N} z_k' L z_k + x_N' P x_N`` (eq:ce_mpc with ``L = blkdiag(Q, R)``, eq:dual_mpc).

    Parameters
    ----------
    A : ndarray, shape (..., n, n)
    B : ndarray, shape (..., n, m)
    x0 : ndarray, shape (..., n)
    L : ndarray, shape (..., n + m, n + m)
        Stage matrix (symmetric; need not be positive definite).
    P : ndarray, shape (..., n, n)
        Terminal matrix.
    N : int
        Horizon (>= 1).

    Returns
    -------
    CondensedQP

    Raises
    ------
    ShapeError
        Sizes that do not match, or batch shapes that do not broadcast (naming the arguments and their shapes).
    """
    _check_sizes(A, B, x0, L, P)
    n, m = B.shape[-2], B.shape[-1]
    Omega, Gamma = prediction_matrices(A, B, N)
    # Gamma's rows split per time step: G_k (n, N m), O_k (n, n)
    G = Gamma.reshape(*Gamma.shape[:-2], N + 1, n, N * m)
    O = Omega.reshape(*Omega.shape[:-2], N + 1, n, n)
    Lxx = L[..., :n, :n]
    Lxu = L[..., :n, n:]
    Luu = L[..., n:, n:]
    Lx = Lxx[..., None, :, :]
    Gs = G[..., :N, :, :]
    Os = O[..., :N, :, :]
    GT = np.swapaxes(Gs, -1, -2)
    # sum_k G_k' Lxx G_k + G_N' P G_N
    H_xx = np.sum(GT @ Lx @ Gs, axis=-3) + np.swapaxes(G[..., N, :, :], -1, -2) @ P @ G[..., N, :, :]
    # cross terms: sum_k 2 x_k' Lxu u_k with x_k = O_k x0 + G_k U, u_k = E_k U
    # E_k selects u_k: the cross Hessian is sum_k G_k' Lxu E_k (+ transpose)
    batch = H_xx.shape[:-2]
    C = np.zeros((*batch, N * m, N * m))
    # the linear term also carries x0's batch dimensions (a batch of states with one shared model)
    f_cross = np.zeros((*np.broadcast_shapes(batch, x0.shape[:-1]), N * m))
    x0b = x0[..., None, :]
    for k in range(N):
        blk = GT[..., k, :, :] @ Lxu  # (..., N m, m)
        C[..., :, k * m : (k + 1) * m] += blk
        # linear term from x_k = O_k x0: 2 x0' O_k' Lxu u_k
        lin = (x0b @ np.swapaxes(Os[..., k, :, :], -1, -2) @ Lxu)[..., 0, :]
        f_cross[..., k * m : (k + 1) * m] += lin
    Rbar = np.zeros((*batch, N * m, N * m))
    for k in range(N):
        Rbar[..., k * m : (k + 1) * m, k * m : (k + 1) * m] = Luu
    H = 2.0 * (H_xx + C + np.swapaxes(C, -1, -2) + Rbar)
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    # linear term 2 U' (sum_k G_k' Lxx O_k + G_N' P O_N) x0
    Ox = np.einsum("...kij,...j->...ki", O, x0)  # (..., N+1, n)
    lin_xx = np.einsum("...kia,...kab,...kb->...i", np.swapaxes(Gs, -1, -2), Lx, Ox[..., :N, :])
    lin_xx = lin_xx + np.einsum("...ia,...ab,...b->...i", np.swapaxes(G[..., N, :, :], -1, -2), P, Ox[..., N, :])
    f = 2.0 * (lin_xx + f_cross)
    c = np.einsum("...ka,...kab,...kb->...", Ox[..., :N, :], Lx, Ox[..., :N, :]) + np.einsum(
        "...a,...ab,...b->...", Ox[..., N, :], P, Ox[..., N, :]
    )
    return CondensedQP(H=H, f=f, c=np.asarray(c))


def condense_stages(A: F64, B: F64, x0: F64, Ls: F64, P: F64, N: int) -> CondensedQP:
    """Condensed cost of ``sum_{k<N} z_k' L_k z_k + x_N' P x_N`` with a stage matrix per prediction step.

    The time-varying form of :func:`condense`, used by the dual MPC with the covariance
    propagated over the horizon (:mod:`dualmpc.policies.horizon`). Written as ``z_k = S_k x0 + T_k U``
    with ``S_k = [O_k; 0]`` and ``T_k = [G_k; E_k]`` (``E_k`` selects ``u_k``), so that
    ``H = 2 (sum_k T_k' L_k T_k + G_N' P G_N)``, ``f = 2 (sum_k T_k' L_k S_k x0 + G_N' P O_N x0)``.

    Parameters
    ----------
    A : ndarray, shape (..., n, n)
    B : ndarray, shape (..., n, m)
    x0 : ndarray, shape (..., n)
    Ls : ndarray, shape (..., N, n + m, n + m)
        Stage matrix of each prediction step ``k = 0..N-1`` (symmetric; need not be definite).
    P : ndarray, shape (..., n, n)
    N : int

    Returns
    -------
    CondensedQP
    """
    _check_sizes(A, B, x0, Ls, P, stages=True)
    n, m = B.shape[-2], B.shape[-1]
    Omega, Gamma = prediction_matrices(A, B, N)
    G = Gamma.reshape(*Gamma.shape[:-2], N + 1, n, N * m)
    O = Omega.reshape(*Omega.shape[:-2], N + 1, n, n)
    sel = np.zeros((N, m, N * m))
    for k in range(N):
        sel[k, :, k * m : (k + 1) * m] = np.eye(m)
    Gs = G[..., :N, :, :]
    Tk = np.concatenate([Gs, np.broadcast_to(sel, (*Gs.shape[:-3], N, m, N * m))], axis=-2)  # (..., N, n+m, Nm)
    Sx = np.einsum("...kij,...j->...ki", O[..., :N, :, :], x0)  # x-part of S_k x0: (..., N, n)
    Sk = np.concatenate([Sx, np.zeros((*Sx.shape[:-1], m))], axis=-1)  # (..., N, n+m)
    TkT = np.swapaxes(Tk, -1, -2)
    GN = G[..., N, :, :]
    xN0 = np.einsum("...ij,...j->...i", O[..., N, :, :], x0)
    H = 2.0 * (np.sum(TkT @ Ls @ Tk, axis=-3) + np.swapaxes(GN, -1, -2) @ P @ GN)
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    f = 2.0 * (np.einsum("...kai,...kab,...kb->...i", Tk, Ls, Sk) + np.einsum("...ai,...ab,...b->...i", GN, P, xN0))
    c = np.einsum("...ka,...kab,...kb->...", Sk, Ls, Sk) + np.einsum("...a,...ab,...b->...", xN0, P, xN0)
    return CondensedQP(H=H, f=f, c=np.asarray(c))


def predict_states(A: F64, B: F64, x0: F64, U: F64) -> F64:
    """Roll the model forward: U (..., N, m) -> X (..., N + 1, n), by direct simulation."""
    N = U.shape[-2]
    batch = np.broadcast_shapes(A.shape[:-2], B.shape[:-2], x0.shape[:-1], U.shape[:-2])
    X = np.empty((*batch, N + 1, x0.shape[-1]))
    X[..., 0, :] = x0
    for k in range(N):
        X[..., k + 1, :] = np.einsum("...ij,...j->...i", A, X[..., k, :]) + np.einsum(
            "...ij,...j->...i", B, U[..., k, :]
        )
    return X


def mpc_cost(A: F64, B: F64, x0: F64, U: F64, L: F64, P: F64, *, per_stage: bool = False) -> F64:
    """The MPC cost ``sum_{k<N} z_k' L z_k + x_N' P x_N`` by direct simulation (an independent check of :func:`condense`).

    With ``per_stage=True``, ``L`` has shape (..., N, n + m, n + m): one stage matrix per step
    (the check of :func:`condense_stages`).
    """
    X = predict_states(A, B, x0, U)
    N = U.shape[-2]
    Z = np.concatenate([X[..., :N, :], np.broadcast_to(U, (*X.shape[:-2], N, U.shape[-1]))], axis=-1)
    if per_stage:
        stage = np.einsum("...ki,...kij,...kj->...", Z, L, Z)
    else:
        stage = np.einsum("...ki,...ij,...kj->...", Z, L, Z)
    return stage + np.einsum("...i,...ij,...j->...", X[..., N, :], P, X[..., N, :])
