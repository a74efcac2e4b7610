"""The post-learning evaluation (decision D-POST-LEARNING): CE MPC (alpha = 0) with each frozen model.

Each episode's final posterior mean of every applied method, and the true model as the yardstick, drive
CE MPC from ``x_0`` for ``T`` steps with fresh noise shared by every model; no belief update.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dualmpc._runtime import Backend, resolve_backend
from dualmpc.model.metrics import (
    stage_cost,
)
from dualmpc.model.systems import LinearSystem
from dualmpc.policies.base import MPCCost
from dualmpc.policies.mpc import CEPolicy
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
        ``x`` (K, E, T+1, n), ``u`` (K, E, T, m), ``stage_cost`` (K, E, T).

    Other Parameters
    ----------------
    backend, threads, specialize
        As in :func:`simulate_learning` (the work is K x E x T).
    """
    if resolve_backend(backend) == "numba":
        spz = resolve_specialize(specialize, A_models.shape[0] * A_models.shape[1] * noise.shape[1])
        return simulate_post_learning_compiled(
            system, cost, A_models, B_models, x0, noise, threads=threads, specialize=spz
        )
    K, E = A_models.shape[:2]
    T = noise.shape[1]
    n, m = system.n, system.m
    ce = CEPolicy(cost)
    x = np.broadcast_to(x0, (K, E, n)).copy()
    xs = np.empty((K, E, T + 1, n))
    us = np.empty((K, E, T, m))
    stage = np.empty((K, E, T))
    ws = None
    for t in range(T):
        xs[:, :, t] = x
        r = ce.solve_model(x, A_models, B_models, warm_start=ws)
        assert r.qp is not None
        ws = r.qp.active
        u = r.u
        us[:, :, t] = u
        stage[:, :, t] = stage_cost(x, u, Q=cost.Q, R=cost.R)
        x = x @ system.A.T + u @ system.B.T + noise[:, t][None]
    xs[:, :, T] = x
    return {"x": xs, "u": us, "stage_cost": stage}
