"""Separation metrics for any controller in closed loop (issue "beyond the paper", item 3).

:func:`evaluate_policy` runs a user's policy ``(x, belief) -> u`` in the paper's closed loop
(true system, the episodes' noise streams of :func:`dualmpc.study.closed_loop.episode_noise`, the
belief updated every step) and records, at the belief before each update (design decision 6):

* ``S`` (eq:St): ``||pi(x, theta_hat, Sigma) - pi_blind(x, theta_hat)||``, where ``pi_blind`` is the
  policy's covariance-blind counterpart (given by the user; CE MPC by default);
* ``G`` (eq:Gt): ``||pi(x, theta_hat, (1 + eps) Sigma) - pi(x, theta_hat, Sigma)|| / (eps ||Sigma||_F)``;
* ``M_orc`` (eq:Morc), ``E_par`` (eq:Ecr), the stage cost, ``J_reg`` and ``tr Sigma``.

This runs on the numpy path, one policy call per step for all episodes at once (``batched=True``:
the policy gets ``x`` of shape (E, n) and a Belief with batch shape (E,)) or one call per episode
(``batched=False``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError, ShapeError
from dualmpc.model.belief import Belief, blr_update_unchecked
from dualmpc.policies.base import PolicyResult, as_policy
from dualmpc.policies.mpc import CEPolicy, OraclePolicy
from dualmpc.study.config import StudyConfig, paper_config
from dualmpc.study.noise import LEARN_PHASE, episode_noise

__all__ = ["evaluate_policy"]

F64 = NDArray[np.float64]


def _call(policy: Any, x: F64, belief: Belief, m: int, batched: bool, name: str) -> F64:
    if batched:
        out = policy(x, belief)
        u = out.u if isinstance(out, PolicyResult) else out
        u = v.array(f"{name} output u", u, (m,))
        if u.shape != (*x.shape[:-1], m):
            raise ShapeError(f"{name} output u: expected shape {(*x.shape[:-1], m)}, found {u.shape}")
        return u
    rows = []
    for e in range(x.shape[0]):
        b = Belief(belief.theta[e], belief.Sigma[e], belief.n, validate=False)
        out = policy(x[e], b)
        u = out.u if isinstance(out, PolicyResult) else out
        rows.append(v.array(f"{name} output u", np.reshape(u, (m,)), (m,), batch=False))
    return np.stack(rows)


def evaluate_policy(
    policy: Callable[[F64, Belief], Any],
    *,
    config: StudyConfig | None = None,
    blind: Callable[[F64, Belief], Any] | None = None,
    batched: bool = True,
) -> xr.Dataset:
    """Run ``policy`` in closed loop and compute its separation and validation metrics.

    Parameters
    ----------
    policy : callable
        ``policy(x, belief) -> u`` (or a :class:`~dualmpc.policies.base.PolicyResult`); any built-in policy too.
    config : StudyConfig, optional
        System, prior, cost (for the oracle, the default blind counterpart and the stage cost),
        ``x0``, ``steps``, ``episodes``, ``seed``, ``eps`` and ``belief_form``; the paper's by default.
    blind : callable, optional
        The policy's covariance-blind counterpart for ``S_t``; CE MPC (eq:ce_mpc) by default.
    batched : bool
        Call the policies once per step for all episodes (default) or once per episode.

    Returns
    -------
    xarray.Dataset
        ``x`` (episode, time, state), ``u``, ``u_blind``, ``u_eps``, ``u_oracle`` (episode, time, input),
        ``S``, ``G``, ``M_orc``, ``E_par``, ``stage_cost``, ``J_reg``, ``tr_Sigma`` (episode, time), on the
        time axis ``0..T`` with NaN at ``t = T`` for per-step quantities (as in the study results).
    """
    if not callable(policy):
        raise InvalidTypeError(f"policy: expected a callable (x, belief) -> u, found {type(policy).__name__}")
    if blind is not None and not callable(blind):
        raise InvalidTypeError(f"blind: expected a callable (x, belief) -> u, found {type(blind).__name__}")
    cfg = paper_config() if config is None else config
    if not isinstance(cfg, StudyConfig):
        raise InvalidTypeError(f"config: expected a StudyConfig, found {type(cfg).__name__}")
    cfg.validate()
    system, cost = cfg.system.build(), cfg.cost.build()
    theta0, Sigma0 = cfg.prior.build(system)
    s = cfg.study
    n, m, p, E, T = system.n, system.m, system.p, s.episodes, s.steps
    pol = as_policy(policy, m=m)
    blind_pol = CEPolicy(cost) if blind is None else as_policy(blind, m=m)
    oracle = OraclePolicy(cost, system)
    noise = episode_noise(s.seed, np.arange(E), T, n, system.sigma_w2, phase=LEARN_PHASE)

    x = np.broadcast_to(np.asarray(s.x0, dtype=float), (E, n)).copy()
    theta = np.broadcast_to(theta0, (E, p)).copy()
    Sigma = np.broadcast_to(Sigma0, (E, p, p)).copy()
    nan = np.nan
    xs = np.full((E, T + 1, n), nan)
    per_input = {k: np.full((E, T + 1, m), nan) for k in ("u", "u_blind", "u_eps", "u_oracle")}
    scal = {k: np.full((E, T + 1), nan) for k in ("S", "G", "M_orc", "stage_cost")}
    E_par = np.empty((E, T + 1))
    trS = np.empty((E, T + 1))
    theta_star = system.theta
    for t in range(T + 1):
        xs[:, t] = x
        E_par[:, t] = np.linalg.norm(theta - theta_star, axis=-1)
        trS[:, t] = np.trace(Sigma, axis1=-2, axis2=-1)
        if t == T:
            break
        belief = Belief(theta, Sigma, n, validate=False)
        u = _call(pol, x, belief, m, batched, "policy")
        u_b = _call(blind_pol, x, belief, m, batched, "blind")
        u_e = _call(pol, x, belief.scaled(1.0 + s.eps), m, batched, "policy")
        u_o = oracle(x).u
        for key, val in (("u", u), ("u_blind", u_b), ("u_eps", u_e), ("u_oracle", u_o)):
            per_input[key][:, t] = val
        scal["S"][:, t] = np.linalg.norm(u - u_b, axis=-1)  # eq:St
        scal["G"][:, t] = np.linalg.norm(u_e - u, axis=-1) / (s.eps * np.linalg.norm(Sigma, axis=(-2, -1)))  # eq:Gt
        scal["M_orc"][:, t] = np.linalg.norm(u - u_o, axis=-1)  # eq:Morc
        scal["stage_cost"][:, t] = np.einsum("ei,ij,ej->e", x, cost.Q, x) + np.einsum("ei,ij,ej->e", u, cost.R, u)
        x_next = x @ system.A.T + u @ system.B.T + noise[:, t]
        theta, Sigma = blr_update_unchecked(
            theta, Sigma, np.concatenate([x, u], axis=-1), x_next, system.sigma_w2, s.belief_form
        )
        x = x_next
    J = np.cumsum(np.nan_to_num(scal["stage_cost"]), axis=-1)
    J[:, T] = nan
    dims = ("episode", "time")
    data: dict[str, Any] = {
        "x": ((*dims, "state"), xs),
        "E_par": (dims, E_par),
        "tr_Sigma": (dims, trS),
        "J_reg": (dims, J),
    }
    data.update({k: ((*dims, "input"), val) for k, val in per_input.items()})
    data.update({k: (dims, val) for k, val in scal.items()})
    ds = xr.Dataset(
        data,
        coords={
            "episode": np.arange(E),
            "time": np.arange(T + 1),
            "t_seconds": ("time", cfg.system.Ts * np.arange(T + 1)),
            "state": [f"x{i + 1}" for i in range(n)],
            "input": [f"u{i + 1}" for i in range(m)],
        },
    )
    ds.attrs.update({"config_toml": cfg.to_toml(), "seed": int(s.seed), "blind": "CE MPC" if blind is None else "user"})
    return ds
