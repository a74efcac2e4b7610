"""The paper's study: learning phase (Algorithm 1, Monte Carlo) and post-learning evaluation.

Two result forms (docs/results.md):

* **full** (default): every trace of every episode (:func:`dualmpc.results.dataset.build_dataset`);
* **summary** (large studies): episodes are computed in chunks and reduced on the fly to
  per-time statistics over episodes (mean, std, min, max, quantiles; :mod:`dualmpc.results.running`)
  plus one number per episode for each claim of the report, so memory does not grow with the
  number of episodes' traces.

Both give the same numbers for the same seed whatever the chunk size or thread count: every
episode draws its own noise stream and is computed independently.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from dualmpc import _codes as C
from dualmpc import _validate as v
from dualmpc._runtime import Backend, available_memory, resolve_backend
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError
from dualmpc.model.belief import mat
from dualmpc.model.safety import constraint_labels, violating, worst_violation
from dualmpc.results.dataset import build_dataset, build_summary_dataset
from dualmpc.results.episodes import episode_statistics
from dualmpc.results.io import check_attrs_writable
from dualmpc.results.running import RunningSummary
from dualmpc.results.schema import CONSTRAINED_SUMMARY, STEP_SCALARS
from dualmpc.study.closed_loop import simulate_learning
from dualmpc.study.config import StudyConfig, paper_config
from dualmpc.study.kernels import resolve_specialize
from dualmpc.study.noise import EVAL_PHASE, LEARN_PHASE, episode_noise, method_draws, true_model_draws
from dualmpc.study.post_learning import simulate_post_learning
from dualmpc.study.spec import LearningSpec

__all__ = ["run_study", "full_form_bytes", "SUMMARY_THRESHOLD"]

SUMMARY_THRESHOLD = 2000
"""``dualmpc paper`` switches to the summary form above this many episodes (unless told otherwise)."""

_SUMMARISED = tuple(name for name in STEP_SCALARS if name != "E_par")  # E_par is summarised with t = T


def _setup(cfg: StudyConfig) -> tuple[Any, Any, LearningSpec]:
    system = cfg.system.build()
    cost = cfg.cost.build()
    theta0, Sigma0 = cfg.prior.build(system)
    s = cfg.study
    spec = LearningSpec(
        system=system,
        cost=cost,
        theta0=theta0,
        Sigma0=Sigma0,
        x0=np.asarray(s.x0, dtype=float),
        alpha=s.alpha,
        eps=s.eps,
        methods=tuple(s.methods),
        belief_form=s.belief_form,
        nonconvex=s.nonconvex,
        excitation_var=s.excitation_var,
        excitation_decay=s.excitation_decay,
        horizon_max_iter=s.horizon_max_iter,
        horizon_tol=s.horizon_tol,
        divergence_bound=s.divergence_bound,
        true_model=s.true_model,
        node_limit=s.node_limit,
        bayes_policy=_bayes_policy(cfg) if "bayes_optimal" in s.methods else None,
        constraints=None if cfg.constraints is None else cfg.constraints.build(cost),
        u_init=None if cfg.constraints is None else cfg.constraints.initial_input(cost),
    )
    return system, cost, spec


def constraint_coordinate(cfg: StudyConfig) -> list[str] | None:
    """The ``constraint`` coordinate of a constrained study's safety records (None without constraints)."""
    if cfg.constraints is None:
        return None
    c = cfg.constraints.build()
    return constraint_labels(cfg.system.build().n, x_min=c.x_min, x_max=c.x_max, d=c.d)


def _bayes_policy(cfg: StudyConfig) -> Any:
    """The DP policy of ``bayes_optimal`` (solved once per process for a problem and grid: D-BAYES-OPTIMAL)."""
    from dualmpc.policies.bayes import BayesOptimalPolicy
    from dualmpc.study.bayes import bayes_solution

    return BayesOptimalPolicy(bayes_solution(*cfg.bayes_solution_inputs()))


def full_form_bytes(cfg: StudyConfig, episodes: int | None = None) -> int:
    """An estimate of the bytes the full form of a study holds (its traces, float64), before any is allocated.

    Per applied method, episode and time: the state (n), five inputs (m each), ``theta_hat`` (p),
    ``Sigma`` (p^2) and about 20 scalars; per model of the post-learning evaluation, the state, input and
    two scalars; and the learning noise. The study holds about this much at once while it builds the
    Dataset (a lower bound of its peak).
    """
    system = cfg.system.build()
    s = cfg.study
    E = s.episodes if episodes is None else episodes
    n, m, p, T1 = system.n, system.m, system.p, s.steps + 1
    per_pair = T1 * (n + 5 * m + p + p * p + 20)
    post = (len(s.methods) + 1) * T1 * (n + m + 2) if s.post_learning else 0
    return 8 * E * (len(s.methods) * per_pair + post + T1 * n)


def _check_fits_in_memory(cfg: StudyConfig, episodes: int) -> None:
    need = full_form_bytes(cfg, episodes)
    have = available_memory()
    if have is not None and need > have:
        s = cfg.study
        raise OutOfRangeError(
            f"study.episodes: expected a full-form study that fits in memory, found about {need / 2**30:.3g} GiB "
            f"of traces ({len(s.methods)} methods x {episodes} episodes x {s.steps + 1} times, p = "
            f"{cfg.system.build().p} parameters) against {have / 2**30:.3g} GiB available; use the summary form "
            "(summary=True; dualmpc paper --summary), or fewer episodes"
        )


_Inputs = tuple[NDArray[np.float64], dict[str, NDArray[np.float64]], NDArray[np.float64] | None]


def _episode_inputs(cfg: StudyConfig, spec: LearningSpec, episodes: NDArray[np.int64]) -> _Inputs:
    """The random inputs of the given episodes: learning noise, the methods' draws, post-learning noise."""
    system, s = spec.system, cfg.study
    noise = episode_noise(s.seed, episodes, s.steps, system.n, system.sigma_w2, phase=LEARN_PHASE)
    draws = method_draws(s.seed, episodes, s.steps, system.m, system.p, spec.methods)
    if s.true_model == "prior":
        draws["true_theta"] = true_model_draws(s.seed, episodes, spec.theta0, spec.Sigma0)
    eval_noise = (
        episode_noise(s.seed, episodes, s.steps, system.n, system.sigma_w2, phase=EVAL_PHASE)
        if s.post_learning
        else None
    )
    return noise, draws, eval_noise


def _run_episodes(
    cfg: StudyConfig, spec: LearningSpec, episodes: NDArray[np.int64], *, backend: Backend, threads: int | None,
    store_belief: bool, specialize: bool, inputs: _Inputs | None = None,
) -> tuple[dict[str, Any], NDArray[np.float64], dict[str, Any] | None, NDArray[np.float64] | None]:  # fmt: skip
    """Learning and post-learning for the given episode indices (``inputs``: their :func:`_episode_inputs`)."""
    system, cost, s = spec.system, spec.cost, cfg.study
    n = system.n
    noise, draws, eval_noise = _episode_inputs(cfg, spec, episodes) if inputs is None else inputs
    learn = simulate_learning(
        spec, noise, draws=draws, backend=backend, threads=threads, store_belief=store_belief, specialize=specialize
    )
    if s.true_model == "prior":
        learn["theta_true"] = draws["true_theta"]
    post = post_E = None
    if s.post_learning:
        assert eval_noise is not None
        E = episodes.size
        truth = draws["true_theta"] if s.true_model == "prior" else np.broadcast_to(system.theta, (E, system.p))
        thetas = np.concatenate([learn["theta_final"], truth[None]], axis=0)
        Theta = mat(thetas, n)
        true_models = (Theta[-1, :, :, :n], Theta[-1, :, :, n:]) if s.true_model == "prior" else None
        post = simulate_post_learning(
            system,
            cost,
            Theta[..., :n],
            Theta[..., n:],
            spec.x0,
            eval_noise,
            backend=backend,
            threads=threads,
            specialize=specialize,
            divergence_bound=spec.divergence_bound,
            true_models=true_models,
        )
        post_E = np.linalg.norm(thetas - truth, axis=-1)
    return learn, noise, post, post_E


def _summarise_chunk(
    cfg: StudyConfig,
    spec: LearningSpec,
    idx: NDArray[np.int64],
    inputs: _Inputs,
    acc: dict[str, RunningSummary],
    ep_stats: dict[str, list[NDArray[np.float64]]],
    post_E_all: list[NDArray[np.float64]],
    post_J_all: list[NDArray[np.float64]],
    post_div_all: list[NDArray[np.int32]],
    t_seconds: NDArray[np.float64],
    *,
    backend: Backend,
    threads: int | None,
    specialize: bool,
    done: int,
) -> int:
    """Run the episodes ``idx`` and merge them into the running summaries; return the episodes done."""
    T = cfg.study.steps
    learn, _noise, post, post_E = _run_episodes(
        cfg, spec, idx, backend=backend, threads=threads, store_belief=False, specialize=specialize, inputs=inputs
    )
    E_par = np.concatenate([learn["E_par"], learn["E_par_final"][..., None]], axis=-1)
    per_step = {
        "x": learn["x"],
        "u": learn["u"],
        "E_par": E_par,
        "tr_Sigma": learn["tr_Sigma"],
        "J_reg": np.cumsum(learn["stage_cost"], axis=-1),
        # NaN for the steps of stopped episodes (path -1), which are no QP at all
        "nonconvex_dual": np.where(
            learn["qp_path_dual"] < 0, np.nan, np.isin(learn["qp_path_dual"], C.NONCONVEX_PATHS)
        ),
        "unproved_dual": np.where(learn["qp_status_dual"] < 0, np.nan, learn["qp_status_dual"] == C.STATUS_GAP),
    }
    for name in _SUMMARISED:
        per_step[name] = learn[name]
    if "violation" in learn:
        worst = worst_violation(learn["violation"])
        per_step["violation_worst"] = worst
        per_step["violating"] = violating(worst)
        per_step["slack_max"] = learn["slack_max"]
        per_step["fallback"] = np.where(learn["fallback"] < 0, np.nan, learn["fallback"]).astype(np.float64)
    if post is not None:
        per_step["post_x"] = post["x"]
        per_step["post_u"] = post["u"]
        per_step["post_stage_cost"] = post["stage_cost"]
        post_J = np.cumsum(post["stage_cost"], axis=-1)
        per_step["post_J_reg"] = post_J
        post_J_all.append(post_J[..., T - 1])
        post_div_all.append(post["diverged_step"])
        assert post_E is not None
        post_E_all.append(post_E)
    for name, arr in per_step.items():
        acc[name].update(arr, episode_axis=1)  # (methods | models, episodes, ...) as it is
    for key, val in episode_statistics(learn, t_seconds).items():
        ep_stats.setdefault(key, []).append(val)
    return done + idx.size


def run_study(
    config: StudyConfig | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
    backend: Backend = "auto",
    threads: int | None = None,
    summary: bool = False,
    chunk_episodes: int = 4096,
    episode_range: tuple[int, int] | None = None,
    specialize: bool | None = None,
) -> xr.Dataset:
    """Run the whole study of ``config`` (default: the paper's) and return the results Dataset.

    Learning phase: every applied method of ``config.study.methods`` in closed loop over
    ``episodes`` episodes of ``steps`` steps with shared noise (Algorithm 1). Post-learning
    (D-POST-LEARNING): each method's final posterior mean, and the true model, drive CE MPC
    (``alpha = 0``) from ``x0`` for ``steps`` steps with fresh noise shared across models.

    With a ``[constraints]`` section (``config.constraints``) the learning phase solves the constrained
    problems on the numpy path (``backend="numba"`` raises, ``"auto"`` takes numpy) and the results add
    the safety records (D-SAFETY); the post-learning evaluation stays unconstrained (it measures the
    learned models), and the summary form is refused.

    Parameters
    ----------
    config : StudyConfig, optional
    progress : callable, optional
        ``progress(done, total)`` over episodes.
    backend : {"auto", "numba", "numpy"}
        Compiled kernels or the numpy reference path; they agree to rounding (about 1e-12,
        checked by the tests). ``"auto"`` uses numpy for studies of fewer than
        :data:`dualmpc._runtime.SMALL_WORK` item-steps (methods x episodes x steps; the paper's
        study is 6,000) and the compiled kernels above.
    threads : int, optional
        Threads for the compiled kernels (default: the usable cores, or ``DUALMPC_THREADS``).
    summary : bool
        Return the summary form (statistics over episodes per time, computed chunk by chunk)
        instead of every trace.
    chunk_episodes : int
        Episodes per chunk in the summary form (memory ~ chunk size, not total episodes).
    episode_range : (int, int), optional
        Compute only episodes ``a .. b-1`` of the study (``0 <= a < b <= episodes``; default all).
        Episode ``e`` has the same numbers whatever range it is computed in (its own noise
        stream), so a study can be split into ranges and recombined (:mod:`dualmpc.sweep`).
        The result's ``episode`` dimension then has ``b - a`` entries.
    specialize : bool, optional
        Run the compiled kernels built for this system's sizes (the same numbers, 1.6-1.7x
        faster per step, one compilation of about 35 s per size the first time;
        :data:`dualmpc.study.closed_loop.SPECIALIZE_WORK`). Default: when the whole study (not a
        chunk or range of it) has at least ``SPECIALIZE_WORK`` item-steps.

    Returns
    -------
    xarray.Dataset
        See :mod:`dualmpc.results.dataset` for the variables of both forms.
    """
    cfg = paper_config() if config is None else config
    if not isinstance(cfg, StudyConfig):
        raise InvalidTypeError(f"config: expected a StudyConfig, found {type(cfg).__name__}")
    cfg.validate()
    chunk = v.integer("chunk_episodes", chunk_episodes, low=1)
    if threads is not None:
        v.integer("threads", threads, low=1)
    ep_lo, ep_hi = (0, cfg.study.episodes) if episode_range is None else episode_range
    ep_lo = v.integer("episode_range[0]", ep_lo, low=0)
    ep_hi = v.integer("episode_range[1]", ep_hi, low=ep_lo + 1, high=cfg.study.episodes)
    system, _cost, spec = _setup(cfg)
    s = cfg.study
    n, m = system.n, system.m
    work = len(s.methods) * s.episodes * s.steps
    constrained = cfg.constraints is not None
    used: Backend = resolve_backend(backend, belief_form=s.belief_form, work=work, constrained=constrained)
    if s.true_model == "prior":  # per-episode true models: the numpy path whatever is asked (D-TRUE-MODEL)
        used = "numpy"
    spz = resolve_specialize(specialize, work)
    t_seconds = np.asarray(cfg.system.Ts * np.arange(s.steps + 1), dtype=np.float64)
    methods = list(s.methods)
    models = [*methods, "true"]

    from dualmpc._version import __version__

    attrs: dict[str, Any] = {
        "title": "dualmpc study: dual vs certainty-equivalent MPC (Baltussen et al.)",
        "config_toml": cfg.to_toml(),
        "seed": int(s.seed),
        "seed_entropy": str(np.random.SeedSequence(s.seed).entropy),
        "noise_streams": "SeedSequence(seed, spawn_key=(phase, episode)), phase 0 learning, 1 post-learning; "
        "2 excitation of ce_excite, 3 posterior samples of thompson"
        + ("; 6 the episode's true model, drawn from the prior" if s.true_model == "prior" else ""),
        "dualmpc_version": __version__,
        "system_name": system.name,
        "theta_star": system.theta.tolist(),
        "backend": used,
        "divergence_bound": float(s.divergence_bound),
        "true_model": s.true_model,
        "node_limit": int(s.node_limit),
    }

    check_attrs_writable({**attrs, "form": "summary", "chunk_episodes": chunk}, names={"seed": "study.seed"})
    if summary and s.sensitivity:
        raise OutOfRangeError(
            "study.sensitivity: expected the full form (G_exact is computed at every logged belief, which the "
            "summary form does not keep), found summary=True; run the full form (dualmpc paper --full) or "
            "set study.sensitivity = false"
        )
    if not summary:
        _check_fits_in_memory(cfg, ep_hi - ep_lo)
        episodes = np.arange(ep_lo, ep_hi)
        learn, noise, post, post_E = _run_episodes(
            cfg, spec, episodes, backend=used, threads=threads, store_belief=True, specialize=spz
        )
        if progress is not None:
            progress(episodes.size, episodes.size)
        attrs["form"] = "full"
        ds = build_dataset(
            learn=learn,
            post=post,
            noise=noise,
            methods=methods,
            models=models,
            n=n,
            m=m,
            Ts=cfg.system.Ts,
            attrs=attrs,
            post_E_par=post_E,
            episode_stats=episode_statistics(learn, t_seconds),
            constraint_labels=constraint_coordinate(cfg),
        )
        if s.sensitivity:
            from dualmpc.study.sensitivity import add_exact_sensitivity

            ds = add_exact_sensitivity(ds, cfg, backend=used)
        return ds

    M, T = len(methods), s.steps
    acc: dict[str, RunningSummary] = {
        "x": RunningSummary((M, T + 1, n)),
        "u": RunningSummary((M, T, m)),
        "E_par": RunningSummary((M, T + 1)),
        "tr_Sigma": RunningSummary((M, T + 1)),
        "J_reg": RunningSummary((M, T)),
        "nonconvex_dual": RunningSummary((M, T)),
        "unproved_dual": RunningSummary((M, T)),
    }
    for name in _SUMMARISED:
        acc[name] = RunningSummary((M, T))
    if constrained:  # the safety of the true closed loop, per time over episodes (D-SAFETY)
        for name in CONSTRAINED_SUMMARY:
            acc[name] = RunningSummary((M, T + 1) if name in ("violation_worst", "violating") else (M, T))
    if s.post_learning:
        K = len(models)
        acc["post_x"] = RunningSummary((K, T + 1, n))
        acc["post_u"] = RunningSummary((K, T, m))
        acc["post_stage_cost"] = RunningSummary((K, T))
        acc["post_J_reg"] = RunningSummary((K, T))
    ep_stats: dict[str, list[NDArray[np.float64]]] = {}
    post_E_all: list[NDArray[np.float64]] = []
    post_J_all: list[NDArray[np.float64]] = []
    post_div_all: list[NDArray[np.int32]] = []
    done = 0
    starts = list(range(ep_lo, ep_hi, chunk))

    def chunk_idx(start: int) -> NDArray[np.int64]:
        return np.arange(start, min(ep_hi, start + chunk))

    # The next chunk's noise is drawn on a second thread while this chunk runs: drawing holds
    # the GIL, the kernels do not, so it fills the cores' idle moments (the numbers are the
    # same, each episode has its own stream).
    prefetch = ThreadPoolExecutor(max_workers=1)
    try:
        pending = prefetch.submit(_episode_inputs, cfg, spec, chunk_idx(starts[0]))
        for ci, start in enumerate(starts):
            idx = chunk_idx(start)
            inputs = pending.result()
            if ci + 1 < len(starts):
                pending = prefetch.submit(_episode_inputs, cfg, spec, chunk_idx(starts[ci + 1]))
            done = _summarise_chunk(
                cfg, spec, idx, inputs, acc, ep_stats, post_E_all, post_J_all, post_div_all, t_seconds,
                backend=used, threads=threads, specialize=spz, done=done,
            )  # fmt: skip
            if progress is not None:
                progress(done, ep_hi - ep_lo)
    finally:
        prefetch.shutdown(wait=True, cancel_futures=True)
    attrs["form"] = "summary"
    attrs["chunk_episodes"] = chunk
    return build_summary_dataset(
        stats={name: a.result() for name, a in acc.items()},
        episode_stats={k: np.concatenate(vals, axis=-1) for k, vals in ep_stats.items()},
        post_E_par=np.concatenate(post_E_all, axis=-1) if post_E_all else None,
        post_J_final=np.concatenate(post_J_all, axis=-1) if post_J_all else None,
        post_diverged_step=np.concatenate(post_div_all, axis=-1) if post_div_all else None,
        methods=methods,
        models=models,
        n=n,
        m=m,
        episodes=ep_hi - ep_lo,
        Ts=cfg.system.Ts,
        attrs=attrs,
    )
