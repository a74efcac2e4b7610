"""Per-episode random streams: the process noise and the draws of the randomised methods (decision D-NOISE-STREAMS).

Episode ``e`` of phase ``k`` (0 learning, 1 post-learning) draws from
``numpy.random.default_rng(SeedSequence(seed, spawn_key=(k, e)))`` the array
``sqrt(sigma_w2) * standard_normal((T, n))``, so episode ``e`` has the same noise whatever the number
of episodes, the batch or the chunk it is computed in. The excitation of ``ce_excite`` and the
posterior samples of ``thompson`` come from streams of their own (``spawn_key = (2, e)`` and
``(3, e)``), so adding a method changes no other method's numbers. With ``study.true_model = "prior"``
episode ``e``'s true parameters are drawn from the prior by a stream of their own, ``(6, e)``
(:func:`true_model_draws`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "EVAL_PHASE",
    "EXCITE_STREAM",
    "LEARN_PHASE",
    "POLICY_STREAM",
    "THOMPSON_STREAM",
    "TRUE_MODEL_STREAM",
    "episode_noise",
    "method_draws",
    "true_model_draws",
]

F64 = NDArray[np.float64]

LEARN_PHASE = 0
EVAL_PHASE = 1
EXCITE_STREAM = 2
"""``spawn_key`` prefix of the excitation draws of ``ce_excite``."""
THOMPSON_STREAM = 3
"""``spawn_key`` prefix of the posterior-sample draws of ``thompson``."""
POLICY_STREAM = 4
"""``spawn_key`` prefix of the draws of a randomised policy in :func:`~dualmpc.study.evaluate.evaluate_policy`.

Episode ``e`` has ``SeedSequence(seed, spawn_key=(4, e))``; its step ``t`` draws from the ``t``-th
child, ``SeedSequence(seed, spawn_key=(4, e, t))``, so the policy, its covariance-blind counterpart
and the policy at ``(1 + eps) Sigma`` see the same draws at a step (common random numbers).
"""


TRUE_MODEL_STREAM = 6
"""``spawn_key`` prefix of the true parameters of an episode drawn from the prior (``study.true_model = "prior"``).

5 is :data:`dualmpc.model.systems.RANDOM_SYSTEM_STREAM` (the random systems of a many-systems sweep); every
prefix names one stream only (a test holds them distinct).
"""


def episode_noise(
    seed: int, episodes: Sequence[int] | NDArray[np.integer], steps: int, n: int, sigma_w2: float, *, phase: int
) -> F64:
    """Process noise ``w`` of shape (len(episodes), steps, n) for the given episode indices (D-NOISE-STREAMS)."""
    out = np.empty((len(episodes), steps, n))
    scale = np.sqrt(sigma_w2)
    for i, e in enumerate(episodes):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(phase, int(e))))
        out[i] = scale * rng.standard_normal((steps, n))
    return out


def method_draws(
    seed: int, episodes: Sequence[int] | NDArray[np.integer], steps: int, m: int, p: int, methods: Sequence[str]
) -> dict[str, F64]:
    """The standard-normal draws of the randomised methods among ``methods`` (module docstring).

    Returns ``{"excite": (E, T, m)}`` when ``ce_excite`` is among them and
    ``{"thompson": (E, T, p)}`` when ``thompson`` is.
    """
    out: dict[str, F64] = {}
    for name, method, stream, width in (
        ("excite", "ce_excite", EXCITE_STREAM, m),
        ("thompson", "thompson", THOMPSON_STREAM, p),
    ):
        if method in methods:
            arr = np.empty((len(episodes), steps, width))
            for i, e in enumerate(episodes):
                rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(stream, int(e))))
                arr[i] = rng.standard_normal((steps, width))
            out[name] = arr
    return out


def true_model_draws(seed: int, episodes: Sequence[int] | NDArray[np.integer], theta0: F64, Sigma0: F64) -> F64:
    """Each episode's true ``theta = vec([A B])`` drawn from the prior ``N(theta0, Sigma0)``, shape (E, p).

    Episode ``e`` draws ``theta0 + C xi`` with ``Sigma0 = C C'`` (Cholesky) and ``xi`` the
    ``standard_normal(p)`` of ``SeedSequence(seed, spawn_key=(TRUE_MODEL_STREAM, e))``.
    """
    C = np.linalg.cholesky(np.asarray(Sigma0, dtype=float))
    out = np.empty((len(episodes), theta0.shape[-1]))
    for i, e in enumerate(episodes):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(TRUE_MODEL_STREAM, int(e))))
        out[i] = theta0 + C @ rng.standard_normal(theta0.shape[-1])
    return out
