"""The closed loop of Algorithm 1, every (applied method, episode) pair stepped together.

At each step ``t`` and for every applied method and episode (a batch of shape (M, E)):

1. CE shadow solve of eq:ce_mpc at the method's own belief -> ``u_ce``;
2. dual shadow solve of eq:dual_mpc at ``Sigma_t`` -> ``u_dual`` and at ``(1 + eps) Sigma_t``
   -> ``u_dual_eps``;
3. oracle solve (eq:ce_mpc with the true model) -> ``u_oracle``;
4. apply the method's input, propagate the true system with the episode's noise (the same
   noise for every method: design decision 5);
5. record ``S_t`` (eq:St), ``G_t`` (eq:Gt), ``E_par`` (eq:Ecr), ``M_orc`` (eq:Morc), the stage
   cost, the exact and approximate information gain of the step and the convexity diagnostics,
   all at the belief before the update (decision 6);
6. update the belief with ``x_{t+1}`` (eq:S -- eq:Sigma_update).

Noise: episode ``e`` of phase ``k`` (0 learning, 1 post-learning) draws from
``numpy.random.default_rng(SeedSequence(seed, spawn_key=(k, e)))`` the array
``sqrt(sigma_w2) * standard_normal((T, n))``, so episode ``e`` has the same noise whatever
the number of episodes, the batch or the chunk it is computed in.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .belief import _phi_m, _sigma_phi_t, _update, mat
from .information import _info_weight
from .policies import CEPolicy, DualPolicy, MPCCost, OraclePolicy
from .systems import LinearSystem

__all__ = ["EVAL_PHASE", "LEARN_PHASE", "LearningSpec", "episode_noise", "simulate_learning", "simulate_post_learning"]

F64 = NDArray[np.float64]
LEARN_PHASE = 0
EVAL_PHASE = 1


def episode_noise(
    seed: int, episodes: Sequence[int] | NDArray[np.integer], steps: int, n: int, sigma_w2: float, *, phase: int
) -> F64:
    """Process noise ``w`` of shape (len(episodes), steps, n) for the given episode indices (decision 5)."""
    out = np.empty((len(episodes), steps, n))
    scale = np.sqrt(sigma_w2)
    for i, e in enumerate(episodes):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(phase, int(e))))
        out[i] = scale * rng.standard_normal((steps, n))
    return out


@dataclass(frozen=True, eq=False)
class LearningSpec:
    """Everything the learning closed loop needs besides the noise."""

    system: LinearSystem
    cost: MPCCost
    theta0: F64
    Sigma0: F64
    x0: F64
    alpha: float
    eps: float
    methods: tuple[str, ...] = ("dual", "ce", "oracle")
    belief_form: str = "covariance"
    nonconvex: str = "global"


def simulate_learning(
    spec: LearningSpec, noise: F64, *, progress: Callable[[int, int], None] | None = None
) -> dict[str, F64]:
    """Run Algorithm 1 for all methods and episodes; return every trace.

    Parameters
    ----------
    spec : LearningSpec
    noise : ndarray, shape (E, T, n)
        The episodes' noise (see :func:`episode_noise`).
    progress : callable, optional
        Called as ``progress(t + 1, T)`` after each step.

    Returns
    -------
    dict of ndarray
        ``x`` (M, E, T+1, n); ``u``, ``u_ce``, ``u_dual``, ``u_dual_eps``, ``u_oracle`` (M, E, T, m);
        ``theta_hat`` (M, E, T+1, p); ``Sigma`` (M, E, T+1, p, p); ``S``, ``G``, ``E_par``, ``M_orc``,
        ``stage_cost``, ``info_gain``, ``info_gain_approx``, ``lambda_min_L``, ``lambda_min_H``,
        ``lambda_min_H_eps``, ``kkt_max`` (M, E, T); ``qp_path_dual``, ``qp_path_dual_eps`` (M, E, T) int8;
        ``E_par_final`` (M, E) and ``tr_Sigma`` (M, E, T+1).
    """
    sysm, cost = spec.system, spec.cost
    n, m, p = sysm.n, sysm.m, sysm.p
    E, T = noise.shape[0], noise.shape[1]
    M = len(spec.methods)
    s2 = sysm.sigma_w2
    ce = CEPolicy(cost)
    dual = DualPolicy(cost, alpha=spec.alpha, sigma_w2=s2, nonconvex=spec.nonconvex)  # type: ignore[arg-type]
    oracle = OraclePolicy(cost, sysm)
    theta_star = sysm.theta

    x = np.broadcast_to(spec.x0, (M, E, n)).copy()
    theta = np.broadcast_to(spec.theta0, (M, E, p)).copy()
    Sigma = np.broadcast_to(spec.Sigma0, (M, E, p, p)).copy()

    out: dict[str, F64] = {
        "x": np.empty((M, E, T + 1, n)),
        "theta_hat": np.empty((M, E, T + 1, p)),
        "Sigma": np.empty((M, E, T + 1, p, p)),
    }
    for key in ("u", "u_ce", "u_dual", "u_dual_eps", "u_oracle"):
        out[key] = np.empty((M, E, T, m))
    for key in (
        "S",
        "G",
        "E_par",
        "M_orc",
        "stage_cost",
        "info_gain",
        "info_gain_approx",
        "lambda_min_L",
        "lambda_min_H",
        "lambda_min_H_eps",
        "kkt_max",
    ):
        out[key] = np.empty((M, E, T))
    out["qp_path_dual"] = np.empty((M, E, T), dtype=np.int8)
    out["qp_path_dual_eps"] = np.empty((M, E, T), dtype=np.int8)

    ws_ce = ws_du = ws_de = ws_or = None
    for t in range(T):
        out["x"][:, :, t] = x
        out["theta_hat"][:, :, t] = theta
        out["Sigma"][:, :, t] = Sigma
        Theta = mat(theta, n)
        A_hat, B_hat = Theta[..., :n], Theta[..., n:]
        r_ce = ce.solve_model(x, A_hat, B_hat, warm_start=ws_ce)
        r_du = dual.solve_model(x, A_hat, B_hat, Sigma, warm_start=ws_du)
        r_de = dual.solve_model(x, A_hat, B_hat, (1.0 + spec.eps) * Sigma, warm_start=ws_de)
        r_or = oracle(x, warm_start=ws_or)
        assert r_ce.qp is not None and r_du.qp is not None and r_de.qp is not None and r_or.qp is not None
        ws_ce, ws_du, ws_de, ws_or = r_ce.qp.active, r_du.qp.active, r_de.qp.active, r_or.qp.active
        shadows = {"dual": r_du.u, "ce": r_ce.u, "oracle": r_or.u}
        u = np.stack([shadows[mth][i] for i, mth in enumerate(spec.methods)], axis=0)
        w = noise[:, t][None, :, :]
        x_next = x @ sysm.A.T + u @ sysm.B.T + w

        z = np.concatenate([x, u], axis=-1)
        out["u"][:, :, t] = u
        out["u_ce"][:, :, t] = r_ce.u
        out["u_dual"][:, :, t] = r_du.u
        out["u_dual_eps"][:, :, t] = r_de.u
        out["u_oracle"][:, :, t] = r_or.u
        out["S"][:, :, t] = np.linalg.norm(r_du.u - r_ce.u, axis=-1)
        out["G"][:, :, t] = np.linalg.norm(r_de.u - r_du.u, axis=-1) / (spec.eps * np.linalg.norm(Sigma, axis=(-2, -1)))
        out["E_par"][:, :, t] = np.linalg.norm(theta - theta_star, axis=-1)
        out["M_orc"][:, :, t] = np.linalg.norm(u - r_or.u, axis=-1)
        out["stage_cost"][:, :, t] = np.einsum("...i,ij,...j->...", x, cost.Q, x) + np.einsum(
            "...i,ij,...j->...", u, cost.R, u
        )
        Nmat = s2 * np.eye(n) + _phi_m(_sigma_phi_t(Sigma, z, n), z, n)
        out["info_gain"][:, :, t] = np.linalg.slogdet(Nmat / s2)[1]
        W = _info_weight(Sigma, s2, n)
        out["info_gain_approx"][:, :, t] = np.einsum("...i,...ij,...j->...", z, W, z)
        out["lambda_min_L"][:, :, t] = r_du.lambda_min_L
        out["lambda_min_H"][:, :, t] = r_du.qp.lambda_min
        out["lambda_min_H_eps"][:, :, t] = r_de.qp.lambda_min
        out["kkt_max"][:, :, t] = np.maximum.reduce([r_ce.qp.kkt, r_du.qp.kkt, r_de.qp.kkt, r_or.qp.kkt])
        out["qp_path_dual"][:, :, t] = r_du.qp.path
        out["qp_path_dual_eps"][:, :, t] = r_de.qp.path

        theta, Sigma = _update(theta, Sigma, z, x_next, s2, spec.belief_form)
        x = x_next
        if progress is not None:
            progress(t + 1, T)
    out["x"][:, :, T] = x
    out["theta_hat"][:, :, T] = theta
    out["Sigma"][:, :, T] = Sigma
    out["E_par_final"] = np.linalg.norm(theta - theta_star, axis=-1)
    out["tr_Sigma"] = np.trace(out["Sigma"], axis1=-2, axis2=-1)
    return out


def simulate_post_learning(
    system: LinearSystem, cost: MPCCost, A_models: F64, B_models: F64, x0: F64, noise: F64
) -> dict[str, F64]:
    """Post-learning evaluation (decision 9): CE MPC (alpha = 0) with frozen models, no belief update.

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
    """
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
        stage[:, :, t] = np.einsum("...i,ij,...j->...", x, cost.Q, x) + np.einsum("...i,ij,...j->...", u, cost.R, u)
        x = x @ system.A.T + u @ system.B.T + noise[:, t][None]
    xs[:, :, T] = x
    return {"x": xs, "u": us, "stage_cost": stage}
