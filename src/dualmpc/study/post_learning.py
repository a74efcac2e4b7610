"""The post-learning evaluation (decision D-POST-LEARNING): CE MPC (alpha = 0) with each frozen model.

Each episode's final posterior mean of every applied method, and the true model as the yardstick, drive
CE MPC from ``x_0`` for ``T`` steps with fresh noise shared by every model; no belief update.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dualmpc._codes import DIVERGED_NOT_RUN, DIVERGENCE_BOUND
from dualmpc._runtime import Backend, resolve_backend
from dualmpc.exceptions import UncertifiedSolutionError
from dualmpc.model.metrics import (
    stage_cost,
)
from dualmpc.model.systems import LinearSystem
from dualmpc.policies.base import MPCCost
from dualmpc.policies.mpc import CEPolicy
from dualmpc.study.divergence import beyond_bound, blank_post_learning, breakdown_hint
from dualmpc.study.kernels import (
    resolve_specialize,
    simulate_post_learning_compiled,
)

__all__ = ["simulate_post_learning"]

F64 = NDArray[np.float64]


def simulate_post_learning(
    system: LinearSystem,
    cost: MPCCost,
    A_models: F64,
    B_models: F64,
    x0: F64,
    noise: F64,
    *,
    backend: Backend = "auto",
    threads: int | None = None,
    specialize: bool | None = None,
    divergence_bound: float = DIVERGENCE_BOUND,
    true_models: tuple[F64, F64] | None = None,
) -> dict[str, F64]:
    """Post-learning evaluation (D-POST-LEARNING): CE MPC (alpha = 0) with frozen models, no belief update.

    Parameters
    ----------
    A_models : ndarray, shape (K, E, n, n)
    B_models : ndarray, shape (K, E, n, m)
        Frozen models per evaluated model kind and episode.
    x0 : ndarray, shape (n,)
    noise : ndarray, shape (E, T, n)
        Post-learning noise, shared by every model of an episode.

    Returns
    -------
    dict of ndarray
        ``x`` (K, E, T+1, n), ``u`` (K, E, T, m), ``stage_cost`` (K, E, T) and ``diverged_step``
        (K, E) int32: the first ``t`` whose state is beyond ``divergence_bound`` (its later entries
        NaN), -1 if none, or :data:`dualmpc._codes.DIVERGED_NOT_RUN` (-2) where the model is not
        finite (a learning episode that diverged; every entry NaN). Decision D-DIVERGENCE.

    Other Parameters
    ----------------
    backend, threads, specialize
        As in :func:`simulate_learning` (the work is K x E x T).
    divergence_bound : float
        The bound on ``max_i |x_t[i]|`` beyond which an episode is stopped (``inf``: only non-finite states).
    true_models : (ndarray, ndarray), optional
        Each episode's true ``A`` (E, n, n) and ``B`` (E, n, m) (``study.true_model = "prior"``,
        D-TRUE-MODEL; the numpy path); default: the system's in every episode.
    """
    # a model that is not finite (its learning episode diverged) is not run: the true model stands in, then blanked
    not_run = np.asarray(~(np.isfinite(A_models).all(axis=(-2, -1)) & np.isfinite(B_models).all(axis=(-2, -1))))
    if np.any(not_run):
        A_models = np.where(not_run[..., None, None], system.A, A_models)
        B_models = np.where(not_run[..., None, None], system.B, B_models)
    if true_models is not None:
        out = _simulate_post_learning_numpy(system, cost, A_models, B_models, x0, noise, divergence_bound, true_models)
    elif resolve_backend(backend) == "numba":
        spz = resolve_specialize(specialize, A_models.shape[0] * A_models.shape[1] * noise.shape[1])
        out = simulate_post_learning_compiled(
            system, cost, A_models, B_models, x0, noise, threads=threads, specialize=spz,
            divergence_bound=divergence_bound,
        )  # fmt: skip
    else:
        out = _simulate_post_learning_numpy(system, cost, A_models, B_models, x0, noise, divergence_bound)
    div = out["diverged_step"]
    div[not_run] = DIVERGED_NOT_RUN
    blank_post_learning(out, div)
    return out


def _simulate_post_learning_numpy(
    system: LinearSystem,
    cost: MPCCost,
    A_models: F64,
    B_models: F64,
    x0: F64,
    noise: F64,
    divergence_bound: float,
    true_models: tuple[F64, F64] | None = None,
) -> dict[str, F64]:
    """The numpy reference path of :func:`simulate_post_learning` (stopped episodes not yet blanked)."""
    K, E = A_models.shape[:2]
    T = noise.shape[1]
    n, m = system.n, system.m
    ce = CEPolicy(cost)
    x = np.broadcast_to(x0, (K, E, n)).copy()
    xs = np.empty((K, E, T + 1, n))
    us = np.empty((K, E, T, m))
    stage = np.empty((K, E, T))
    div = np.full((K, E), -1, dtype=np.int32)

    def stop_diverged(t: int) -> None:
        nonlocal x
        new = beyond_bound(x, divergence_bound) & (div < 0)
        div[new] = t
        if np.any(div >= 0):
            x = np.where((div >= 0)[..., None], x0, x)  # a placeholder; blank_post_learning blanks what follows

    ws = None
    for t in range(T):
        xs[:, :, t] = x
        stop_diverged(t)
        try:
            r = ce.solve_model(x, A_models, B_models, warm_start=ws)
        except UncertifiedSolutionError as exc:
            raise UncertifiedSolutionError(f"post-learning: {exc}{breakdown_hint(xs[:, :, : t + 1])}") from exc
        assert r.qp is not None
        ws = r.qp.active
        u = r.u
        us[:, :, t] = u
        stage[:, :, t] = stage_cost(x, u, Q=cost.Q, R=cost.R)
        if true_models is None:
            x = x @ system.A.T + u @ system.B.T + noise[:, t][None]
        else:
            A_t, B_t = true_models
            x = np.einsum("eij,kej->kei", A_t, x) + np.einsum("eij,kej->kei", B_t, u) + noise[:, t][None]
    xs[:, :, T] = x
    stop_diverged(T)
    return {"x": xs, "u": us, "stage_cost": stage, "diverged_step": div}
