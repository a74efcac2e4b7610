"""Separation metrics for any controller in closed loop (``D-CUSTOM-METRICS``; Remark 5.1).

:func:`evaluate_policy` runs a user's policy ``(x, belief) -> u`` in the paper's closed loop
(true system, the episodes' noise streams of :func:`dualmpc.study.noise.episode_noise`, the
belief updated every step) and records, at the belief before each update (``D-INDEXING``):

* ``S`` (eq. (24)): ``||pi(x, theta_hat, Sigma) - pi_blind(x, theta_hat)||``, where ``pi_blind`` is
  the policy's covariance-blind counterpart (given by the user; CE MPC by default);
* ``G`` (eq. (25)): ``||pi(x, theta_hat, (1 + eps) Sigma) - pi(x, theta_hat, Sigma)|| / (eps ||Sigma||_F)``
  (``D-G-SCALING``);
* ``M_orc`` (eq. (27)), ``E_par`` (eq. (26)), the stage cost (eq. (4)), ``J_reg`` and ``tr Sigma``.

Every call gets the protocol's keywords (:class:`~dualmpc.policies.base.Policy`): ``t``, the
step, and ``rng``. A randomised policy (:func:`~dualmpc.policies.base.is_randomized`) is called
once per episode, at step ``t`` of episode ``e`` with a generator of
``SeedSequence(seed, spawn_key=(POLICY_STREAM, e, t))`` (:data:`~dualmpc.study.noise.POLICY_STREAM`,
``D-NOISE-STREAMS``): episode ``e``'s numbers then do not depend on the number of episodes or on
``batched``, and the policy, its blind counterpart and the policy at ``(1 + eps) Sigma`` see the
same draws at a step, so ``S`` and ``G`` measure the policy's law, not its noise. A policy that
draws nothing gets ``rng=None``.

Constraints (``config.constraints``, D-CONSTRAINTS, D-SAFETY): the default blind counterpart and the
oracle are then the constrained CE MPC and oracle, and the true closed loop's safety is recorded from its
states and applied inputs (:func:`dualmpc.model.safety.violations`, :func:`~dualmpc.model.safety.episode_safety`),
whatever the policy does with the constraints. Every policy that takes a ``u_prev`` keyword
(:func:`~dualmpc.policies.adapt.takes_u_prev`: the built-in ones but the horizon dual, and a user's
callable naming ``u_prev``) is given the input the evaluated policy applied at the previous step
(``constraints.u_init``, zeros by default, at ``t = 0``), as the study's closed loop gives each method
its own: the policy, its blind counterpart, the policy at ``(1 + eps) Sigma`` and the oracle all see
the evaluated policy's ``u_prev``.

This runs on the numpy path, one call per step for all episodes at once (``batched=True``: the
policy gets ``x`` of shape (E, n) and a Belief with batch shape (E,)) or one call per episode
(``batched=False``, and for randomised policies).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ShapeError
from dualmpc.model.belief import Belief, blr_update_unchecked, mat
from dualmpc.model.safety import constraint_labels, episode_safety, violations
from dualmpc.policies.adapt import as_policy, takes_u_prev
from dualmpc.policies.base import Policy, is_randomized
from dualmpc.policies.mpc import CEPolicy, OraclePolicy
from dualmpc.study.config import StudyConfig, paper_config
from dualmpc.study.divergence import beyond_bound, blank_learning
from dualmpc.study.noise import LEARN_PHASE, POLICY_STREAM, episode_noise, true_model_draws

__all__ = ["BOX_TOL", "evaluate_policy"]

BOX_TOL = 1e-9
"""Inputs within ``BOX_TOL * max(1, |bound|)`` outside the box count as inside (a QP solver's rounding)."""

F64 = NDArray[np.float64]
Streams = Callable[[int], list[np.random.Generator]]


def _step_streams(seed: int, episodes: int) -> Streams:
    """``t -> [Generator of SeedSequence(seed, spawn_key=(POLICY_STREAM, e, t)) for e < episodes]`` (fresh each call)."""

    def at(t: int) -> list[np.random.Generator]:
        return [
            np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(POLICY_STREAM, e, t)))
            for e in range(episodes)
        ]

    return at


def _call(
    policy: Policy,
    x: F64,
    belief: Belief,
    m: int,
    batched: bool,
    name: str,
    t: int,
    rngs: Streams,
    u_prev: F64 | None = None,
) -> F64:
    """``u`` (E, m) of ``policy`` for every episode at step ``t``; a randomised policy per episode.

    ``u_prev`` (E, m), when given, is passed as the ``u_prev`` keyword (row ``e`` to episode ``e``).
    """
    randomized = is_randomized(policy)
    if batched and not randomized:
        extra = {} if u_prev is None else {"u_prev": u_prev}
        u = v.array(f"{name} output u", policy(x, belief, t=t, rng=None, **extra).u, (m,))
        if u.shape != (*x.shape[:-1], m):
            raise ShapeError(f"{name} output u: expected shape {(*x.shape[:-1], m)}, found {u.shape}")
        return u
    gens = rngs(t) if randomized else None
    rows = []
    for e in range(x.shape[0]):
        b = Belief(belief.theta[e], belief.Sigma[e], belief.n, validate=False)
        extra = {} if u_prev is None else {"u_prev": u_prev[e]}
        u = policy(x[e], b, t=t, rng=None if gens is None else gens[e], **extra).u
        rows.append(v.array(f"{name} output u", np.reshape(u, (m,)), (m,), batch=False))
    return np.stack(rows)


def _outside(u: F64, lo: F64, hi: F64) -> NDArray[np.bool_]:
    """Which rows of ``u`` (E, m) lie outside the box beyond :data:`BOX_TOL`."""
    tol_lo = BOX_TOL * np.maximum(1.0, np.abs(np.where(np.isfinite(lo), lo, 0.0)))
    tol_hi = BOX_TOL * np.maximum(1.0, np.abs(np.where(np.isfinite(hi), hi, 0.0)))
    return np.any((u < lo - tol_lo) | (u > hi + tol_hi), axis=-1)


def _in_box(u: F64, cost: Any, mode: str, name: str, t: int) -> tuple[F64, NDArray[np.bool_]]:
    """``u`` checked against the input box: refused (``"raise"``) or clipped (``"clip"``), with the rows outside."""
    out = _outside(u, cost.u_min, cost.u_max)
    if mode == "raise" and np.any(out):
        e = int(np.flatnonzero(out)[0])
        row = u[e]
        j = int(np.flatnonzero((row < cost.u_min) | (row > cost.u_max))[0])
        raise OutOfRangeError(
            f"{name}: expected inputs within the box cost.u_min <= u <= cost.u_max "
            f"([{cost.u_min[j]:g}, {cost.u_max[j]:g}] for input {j}), found u[{j}] = {row[j]:g} at step t = {t}, "
            f"episode {e}; pass out_of_box='clip' to clip such inputs to the box and count them"
        )
    return (np.clip(u, cost.u_min, cost.u_max) if np.any(out) else u), out


def evaluate_policy(
    policy: Callable[..., Any],
    *,
    config: StudyConfig | None = None,
    blind: Callable[..., Any] | None = None,
    batched: bool = True,
    out_of_box: str = "raise",
) -> xr.Dataset:
    """Run ``policy`` in closed loop and compute its separation and validation metrics.

    Parameters
    ----------
    policy : callable
        ``policy(x, belief) -> u`` (or a :class:`~dualmpc.policies.base.PolicyResult`), given ``t=`` and
        ``rng=`` where it accepts them (:func:`~dualmpc.policies.adapt.as_policy`); any built-in policy too,
        the randomised ones (:class:`~dualmpc.policies.exploration.ExcitedCEPolicy`,
        :class:`~dualmpc.policies.exploration.ThompsonPolicy`) included.
    config : StudyConfig, optional
        System, prior, cost (for the oracle, the default blind counterpart and the stage cost),
        ``x0``, ``steps``, ``episodes``, ``seed``, ``eps``, ``belief_form`` and ``constraints`` (the
        ``[constraints]`` section: the constrained oracle and default blind counterpart, ``u_init``, and
        the safety records of the result); the paper's by default.
    blind : callable, optional
        The policy's covariance-blind counterpart for ``S_t``; CE MPC (eq. (10)) by default, with
        ``config.constraints`` when the config has them.
    batched : bool
        Call the policies once per step for all episodes (default) or once per episode. A randomised
        policy is called once per episode either way (module docstring), so both give the same numbers.
    out_of_box : {"raise", "clip"}
        What an input outside the box ``cost.u_min <= u <= cost.u_max`` gets (beyond :data:`BOX_TOL`), from
        the policy, its blind counterpart or the policy at ``(1 + eps) Sigma``: ``"raise"`` (default) refuses
        it with :class:`~dualmpc.exceptions.OutOfRangeError` naming the step, episode and value; ``"clip"``
        clips it to the box (the true system gets the clipped input, as an actuator would) and records
        the variable ``u_clipped`` (episode, time; 1 where the policy's applied input was clipped) and the
        attributes ``u_clipped_count`` (applied inputs clipped) and ``u_other_clipped_count`` (the blind
        counterpart's and the perturbed policy's).

    Returns
    -------
    xarray.Dataset
        ``x`` (episode, time, state), ``u``, ``u_blind``, ``u_eps``, ``u_oracle`` (episode, time, input),
        ``S``, ``G``, ``M_orc``, ``E_par``, ``stage_cost``, ``J_reg``, ``tr_Sigma`` (episode, time), on the
        time axis ``0..T`` with NaN at ``t = T`` for per-step quantities (as in the study results), and
        ``diverged_step`` (episode): the step at which an episode's state passed
        ``config.study.divergence_bound`` or was not finite, -1 if none; such an episode is stopped there,
        its later entries NaN, as in a study (D-DIVERGENCE; the policy is still called for it with
        ``x0`` and the prior as placeholders while other episodes run).
        With ``config.constraints`` also the safety records of the true closed loop (D-SAFETY), named as
        in a study: ``violation`` (episode, time, constraint) of :func:`dualmpc.model.safety.violations`,
        with the ``constraint`` coordinate of :func:`~dualmpc.model.safety.constraint_labels`, and per
        episode ``ep_violation_steps``, ``ep_violation_max`` and ``ep_failure``
        (:func:`~dualmpc.model.safety.episode_safety`).

    Raises
    ------
    InvalidTypeError
        ``policy`` or ``blind`` is not callable, ``config`` is not a :class:`StudyConfig`.
    ShapeError
        A policy's output is not of shape ``(m,)`` per episode.
    OutOfRangeError
        An input outside the box with ``out_of_box="raise"``, or an unknown ``out_of_box``.
    """
    if out_of_box not in ("raise", "clip"):
        raise OutOfRangeError(f"out_of_box: expected 'raise' or 'clip', found {out_of_box!r}")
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
    cons = None if cfg.constraints is None else cfg.constraints.build(cost)
    u_init = np.zeros(m) if cfg.constraints is None else cfg.constraints.initial_input(cost)
    pol = as_policy(policy, m=m)
    blind_pol = CEPolicy(cost, constraints=cons) if blind is None else as_policy(blind, m=m)
    oracle = OraclePolicy(cost, system, constraints=cons)
    pol_prev, blind_prev = takes_u_prev(pol), takes_u_prev(blind_pol)
    noise = episode_noise(s.seed, np.arange(E), T, n, system.sigma_w2, phase=LEARN_PHASE)
    rngs = _step_streams(s.seed, E)

    x = np.broadcast_to(np.asarray(s.x0, dtype=float), (E, n)).copy()
    theta = np.broadcast_to(theta0, (E, p)).copy()
    Sigma = np.broadcast_to(Sigma0, (E, p, p)).copy()
    nan = np.nan
    xs = np.full((E, T + 1, n), nan)
    per_input = {k: np.full((E, T + 1, m), nan) for k in ("u", "u_blind", "u_eps", "u_oracle")}
    scal = {k: np.full((E, T + 1), nan) for k in ("S", "G", "M_orc", "stage_cost")}
    E_par = np.empty((E, T + 1))
    trS = np.empty((E, T + 1))
    if s.true_model == "prior":  # each episode's own true model (D-TRUE-MODEL)
        theta_star = true_model_draws(s.seed, np.arange(E), theta0, Sigma0)
        Th_true = mat(theta_star, n)
        A_true, B_true = Th_true[..., :n], Th_true[..., n:]
        # the oracle knows the model: it does not back off (as in the study's closed loop)
        ce_true = CEPolicy(cost, constraints=None if cons is None else dataclasses.replace(cons, tighten="none"))
    else:
        theta_star = system.theta
    clipped = np.zeros((E, T + 1), dtype=bool)
    other_clipped = 0
    x0, div = x[0].copy(), np.full(E, -1, dtype=np.int32)
    u_prev = np.broadcast_to(u_init, (E, m)).copy()  # the input the policy applied at the previous step
    for t in range(T + 1):
        xs[:, t] = x
        E_par[:, t] = np.linalg.norm(theta - theta_star, axis=-1)
        trS[:, t] = np.trace(Sigma, axis1=-2, axis2=-1)
        div[beyond_bound(x, s.divergence_bound) & (div < 0)] = t  # D-DIVERGENCE
        stopped = div >= 0
        if t == T or np.all(stopped):
            break
        if np.any(stopped):  # placeholders, blanked below (the policy sees x0 and the prior there)
            x = np.where(stopped[:, None], x0, x)
            theta = np.where(stopped[:, None], theta0, theta)
            Sigma = np.where(stopped[:, None, None], Sigma0, Sigma)
            u_prev = np.where(stopped[:, None], u_init, u_prev)
        belief = Belief(theta, Sigma, n, validate=False)
        up_pol = u_prev if pol_prev else None
        u = _call(pol, x, belief, m, batched, "policy", t, rngs, up_pol)
        u_b = _call(blind_pol, x, belief, m, batched, "blind", t, rngs, u_prev if blind_prev else None)
        u_e = _call(pol, x, belief.scaled(1.0 + s.eps), m, batched, "policy", t, rngs, up_pol)
        up_or = None if cons is None else u_prev
        if s.true_model == "prior":
            u_o = ce_true.solve_model(x, A_true, B_true, u_prev=up_or).u
        else:
            u_o = oracle(x, u_prev=up_or).u
        u, clipped[:, t] = _in_box(u, cost, out_of_box, "policy output u", t)
        u_b, out_b = _in_box(u_b, cost, out_of_box, "blind output u", t)
        u_e, out_e = _in_box(u_e, cost, out_of_box, "policy output u at (1 + eps) Sigma", t)
        other_clipped += int(out_b.sum() + out_e.sum())
        for key, val in (("u", u), ("u_blind", u_b), ("u_eps", u_e), ("u_oracle", u_o)):
            per_input[key][:, t] = val
        scal["S"][:, t] = np.linalg.norm(u - u_b, axis=-1)  # eq. (24)
        scal["G"][:, t] = np.linalg.norm(u_e - u, axis=-1) / (s.eps * np.linalg.norm(Sigma, axis=(-2, -1)))  # eq. (25)
        scal["M_orc"][:, t] = np.linalg.norm(u - u_o, axis=-1)  # eq. (27)
        scal["stage_cost"][:, t] = np.einsum("ei,ij,ej->e", x, cost.Q, x) + np.einsum("ei,ij,ej->e", u, cost.R, u)
        if s.true_model == "prior":
            x_next = np.einsum("eij,ej->ei", A_true, x) + np.einsum("eij,ej->ei", B_true, u) + noise[:, t]
        else:
            x_next = x @ system.A.T + u @ system.B.T + noise[:, t]
        theta, Sigma = blr_update_unchecked(
            theta, Sigma, np.concatenate([x, u], axis=-1), x_next, system.sigma_w2, s.belief_form
        )
        x = x_next
        u_prev = u
    J = np.cumsum(np.nan_to_num(scal["stage_cost"]), axis=-1)
    J[:, T] = nan
    blank_learning({"x": xs, "tr_Sigma": trS, "E_par": E_par, "J_reg": J, **per_input, **scal}, div)
    if np.any(div >= 0):
        clipped[np.arange(T + 1)[None, :] >= np.where(div >= 0, div, T + 1)[:, None]] = False
    dims = ("episode", "time")
    data: dict[str, Any] = {
        "x": ((*dims, "state"), xs),
        "E_par": (dims, E_par),
        "tr_Sigma": (dims, trS),
        "J_reg": (dims, J),
        "diverged_step": ("episode", div),
    }
    data.update({k: ((*dims, "input"), val) for k, val in per_input.items()})
    data.update({k: (dims, val) for k, val in scal.items()})
    coords: dict[str, Any] = {
        "episode": np.arange(E),
        "time": np.arange(T + 1),
        "t_seconds": ("time", cfg.system.Ts * np.arange(T + 1)),
        "state": [f"x{i + 1}" for i in range(n)],
        "input": [f"u{i + 1}" for i in range(m)],
    }
    if cons is not None:  # the safety of the true closed loop (D-SAFETY), from its blanked trajectories
        viol = violations(xs, per_input["u"], x_min=cons.x_min, x_max=cons.x_max, C=cons.C, D=cons.D, d=cons.d)
        coords["constraint"] = constraint_labels(n, x_min=cons.x_min, x_max=cons.x_max, d=cons.d)
        ep = episode_safety(viol)
        data["violation"] = ((*dims, "constraint"), viol)
        data["ep_violation_steps"] = ("episode", ep["steps"])
        data["ep_violation_max"] = ("episode", ep["max"])
        data["ep_failure"] = ("episode", ep["failure"])
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update({"config_toml": cfg.to_toml(), "seed": int(s.seed), "blind": "CE MPC" if blind is None else "user"})
    ds.attrs["true_model"] = s.true_model
    if s.true_model == "prior":
        ds["theta_true"] = (("episode", "param"), theta_star)
    ds.attrs["out_of_box"] = out_of_box
    if out_of_box == "clip":
        ds["u_clipped"] = (dims, clipped.astype(np.int8))
        ds["u_clipped"].attrs["long_name"] = "1 where the policy's input was outside the box and clipped to it"
        ds.attrs["u_clipped_count"] = int(clipped.sum())
        ds.attrs["u_other_clipped_count"] = other_clipped
    return ds
