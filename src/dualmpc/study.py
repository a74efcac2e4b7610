"""The paper's study: learning phase (Algorithm 1, Monte Carlo) and post-learning evaluation."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import xarray as xr

from .belief import mat
from .closed_loop import (
    EVAL_PHASE,
    LEARN_PHASE,
    Backend,
    LearningSpec,
    episode_noise,
    resolve_backend,
    simulate_learning,
    simulate_post_learning,
)
from .config import StudyConfig, paper_config
from .exceptions import InvalidTypeError
from .results import build_dataset

__all__ = ["run_study"]


def run_study(
    config: StudyConfig | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
    backend: Backend = "auto",
    threads: int | None = None,
) -> xr.Dataset:
    """Run the whole study of ``config`` (default: the paper's) and return the results Dataset.

    Learning phase: every applied method of ``config.study.methods`` in closed loop over
    ``episodes`` episodes of ``steps`` steps with shared noise (Algorithm 1). Post-learning
    (design decision 9): each method's final posterior mean, and the true model, drive CE MPC
    (``alpha = 0``) from ``x0`` for ``steps`` steps with fresh noise shared across models.

    Parameters
    ----------
    config : StudyConfig, optional
    progress : callable, optional
        ``progress(done, total)`` over the time steps of both phases.
    backend : {"auto", "numba", "numpy"}
        Compiled kernels (default when numba is importable) or the numpy reference path; they
        agree to rounding (about 1e-12, checked by the tests).
    threads : int, optional
        Threads for the compiled kernels (default: the usable cores, or ``DUALMPC_THREADS``).

    Returns
    -------
    xarray.Dataset
        See :mod:`dualmpc.results` for the variables.
    """
    cfg = paper_config() if config is None else config
    if not isinstance(cfg, StudyConfig):
        raise InvalidTypeError(f"config: expected a StudyConfig, found {type(cfg).__name__}")
    cfg.validate()
    system = cfg.system.build()
    cost = cfg.cost.build()
    theta0, Sigma0 = cfg.prior.build(system)
    s = cfg.study
    n, m = system.n, system.m
    episodes = np.arange(s.episodes)
    total = s.steps * (2 if s.post_learning else 1)

    def prog(offset: int) -> Callable[[int, int], None] | None:
        if progress is None:
            return None
        return lambda done, _t: progress(offset + done, total)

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
    )
    noise = episode_noise(s.seed, episodes, s.steps, n, system.sigma_w2, phase=LEARN_PHASE)
    used = resolve_backend(backend, belief_form=s.belief_form)
    learn = simulate_learning(spec, noise, progress=prog(0), backend=used, threads=threads)

    post = None
    post_E = None
    models = [*s.methods, "true"]
    if s.post_learning:
        theta_final = learn["theta_final"]  # (M, E, p)
        thetas = np.concatenate([theta_final, np.broadcast_to(system.theta, (1, s.episodes, system.p))], axis=0)
        Theta = mat(thetas, n)
        eval_noise = episode_noise(s.seed, episodes, s.steps, n, system.sigma_w2, phase=EVAL_PHASE)
        post = simulate_post_learning(
            system, cost, Theta[..., :n], Theta[..., n:], spec.x0, eval_noise, backend=used, threads=threads
        )
        post_E = np.linalg.norm(thetas - system.theta, axis=-1)
        if progress is not None:
            progress(total, total)

    from . import __version__

    attrs = {
        "title": "dualmpc study: dual vs certainty-equivalent MPC (Baltussen et al.)",
        "config_toml": cfg.to_toml(),
        "seed": int(s.seed),
        "seed_entropy": str(np.random.SeedSequence(s.seed).entropy),
        "noise_streams": "SeedSequence(seed, spawn_key=(phase, episode)), phase 0 learning, 1 post-learning",
        "dualmpc_version": __version__,
        "system_name": system.name,
        "theta_star": system.theta.tolist(),
        "backend": used,
    }
    return build_dataset(
        learn=learn,
        post=post,
        noise=noise,
        methods=list(s.methods),
        models=models,
        n=n,
        m=m,
        Ts=cfg.system.Ts,
        attrs=attrs,
        post_E_par=post_E,
    )
