"""The Bayes-optimal yardstick in studies (decision D-BAYES-OPTIMAL): the method ``bayes_optimal``.

A study of a scalar system ``x+ = a x + b u + w`` whose prior knows ``a`` (a variance of ``a`` at most
:data:`KNOWN_A_RATIO` times that of ``b``, no covariance, the prior mean of ``a`` the true one) poses the
scalar unknown-gain problem of :mod:`dualmpc.model.bayes`: gain prior ``N(theta_hat_0[1], Sigma_0[1, 1])``,
``q = Q``, ``r = R``, the input box, horizon ``T = study.steps`` and **no terminal weight** (``q_T = 0``), so
that the DP minimises exactly the study's cost of an episode, ``J_reg`` at ``t = T - 1``. Its solution drives
the applied method ``bayes_optimal`` (:class:`~dualmpc.policies.bayes.BayesOptimalPolicy`, on the numpy path),
beside every other method with the same noise; with ``study.true_model = "prior"`` (D-TRUE-MODEL) the mean cost
over episodes estimates each method's Bayes risk, which no method can beat beyond its confidence interval.

The DP's grid is the ``[bayes]`` table of the config (:class:`BayesGridConfig`); keys left out follow
:func:`default_grid`. Solutions are cached in the process (:func:`bayes_solution`), keyed by the problem and
the grid, so a sweep over ``alpha`` solves the DP once per worker.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from dualmpc.exceptions import ConfigError
from dualmpc.model.bayes import BayesDPSolution, DPGrid, ScalarGainProblem, solve_bayes_dp
from dualmpc.model.systems import LinearSystem
from dualmpc.policies.base import MPCCost

__all__ = [
    "KNOWN_A_RATIO",
    "BayesGridConfig",
    "bayes_problem",
    "bayes_solution",
    "check_bayes_study",
    "default_grid",
]

F64 = NDArray[np.float64]

KNOWN_A_RATIO = 1e-8
"""``bayes_optimal`` needs ``Sigma_0[0, 0] <= KNOWN_A_RATIO * Sigma_0[1, 1]``: the prior knows ``a``."""


@dataclass(frozen=True)
class BayesGridConfig:
    """The ``[bayes]`` table: the DP grid of ``bayes_optimal`` (:class:`~dualmpc.model.bayes.DPGrid`).

    Every key left out (None) takes :func:`default_grid`'s value.
    """

    x_max: float | None = None
    n_x: int | None = None
    mu_min: float | None = None
    mu_max: float | None = None
    n_mu: int | None = None
    s2_min: float | None = None
    s2_max: float | None = None
    n_s2: int | None = None
    n_u: int | None = None
    n_quad: int | None = None
    u_tol: float | None = None

    def build(self, problem: ScalarGainProblem, mu0: float, s2_0: float, x0: float) -> DPGrid:
        """The grid: these keys over :func:`default_grid` (``ConfigError`` naming ``bayes.KEY`` when invalid)."""
        base = default_grid(problem, mu0, s2_0, x0)
        values = {f.name: getattr(base, f.name) for f in fields(DPGrid)}
        values.update({k: v for k, v in ((f.name, getattr(self, f.name)) for f in fields(self)) if v is not None})
        try:
            return DPGrid(**values)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"bayes.{exc}") from exc


def default_grid(problem: ScalarGainProblem, mu0: float, s2_0: float, x0: float) -> DPGrid:
    """The default DP grid for a gain prior ``N(mu0, s2_0)`` and initial state ``x0``.

    ``mu`` over ``mu0 +- 3.5 sqrt(s2_0)`` (61 nodes), ``s2`` over ``[s2_0 / 500, s2_0]`` (11 nodes, log),
    ``x`` over ``+-5 max(1, |x0|)`` (21 nodes), 41 inputs, 14 Gauss-Hermite nodes, ``u_tol = 1e-6``:
    the grid whose refinement differences are measured in docs/bayes.md (``V_0`` within about 0.6 % of
    the finer grids' on the ``scalar_gain`` preset, about 25 s on 2 cores). ``problem`` is not read yet;
    it is the argument so that a rule that depends on it can come without a change of signature.
    """
    half = 3.5 * math.sqrt(s2_0)
    return DPGrid(
        x_max=5.0 * max(1.0, abs(x0)),
        n_x=21,
        mu_min=mu0 - half,
        mu_max=mu0 + half,
        n_mu=61,
        s2_min=s2_0 / 500.0,
        s2_max=s2_0,
        n_s2=11,
        n_u=41,
        n_quad=14,
        u_tol=1e-6,
    )


def check_bayes_study(system: LinearSystem, cost: MPCCost, theta0: F64, Sigma0: F64) -> None:
    """Refuse a study that does not pose the scalar unknown-gain problem (``ConfigError`` naming the key)."""
    if (system.n, system.m) != (1, 1):
        raise ConfigError(
            f"study.methods: expected a scalar system (n = m = 1) for 'bayes_optimal', found n = {system.n}, "
            f"m = {system.m}"
        )
    if not (np.all(np.isfinite(cost.u_min)) and np.all(np.isfinite(cost.u_max))):
        raise ConfigError("cost.u_min, cost.u_max: expected finite input bounds for 'bayes_optimal', found inf")
    s_a, s_ab, s_b = float(Sigma0[0, 0]), float(Sigma0[0, 1]), float(Sigma0[1, 1])
    if s_ab != 0.0 or s_a > KNOWN_A_RATIO * s_b:
        raise ConfigError(
            f"prior.Sigma0: expected a prior that knows a for 'bayes_optimal' (Sigma0[0, 1] = 0 and Sigma0[0, 0] <= "
            f"{KNOWN_A_RATIO:g} * Sigma0[1, 1]), found Sigma0[0, 0] = {s_a:g}, Sigma0[0, 1] = {s_ab:g}, "
            f"Sigma0[1, 1] = {s_b:g}"
        )
    a = float(system.A[0, 0])
    if abs(float(theta0[0]) - a) > 1e-12 * max(1.0, abs(a)):
        raise ConfigError(
            f"prior.A_offset: expected the prior mean of a to be the true a = {a:g} for 'bayes_optimal' (a known), "
            f"found {float(theta0[0]):g}"
        )


def bayes_problem(system: LinearSystem, cost: MPCCost, steps: int) -> ScalarGainProblem:
    """The scalar unknown-gain problem of a study (module docstring): ``q_T = 0``, ``T = steps``."""
    return ScalarGainProblem(
        a=float(system.A[0, 0]),
        sigma_w2=float(system.sigma_w2),
        q=float(cost.Q[0, 0]),
        r=float(cost.R[0, 0]),
        q_T=0.0,
        u_min=float(cost.u_min[0]),
        u_max=float(cost.u_max[0]),
        T=int(steps),
    )


@functools.lru_cache(maxsize=4)
def bayes_solution(problem: ScalarGainProblem, grid: DPGrid) -> BayesDPSolution:
    """:func:`~dualmpc.model.bayes.solve_bayes_dp`, cached in the process by ``(problem, grid)``."""
    return solve_bayes_dp(problem, grid)
