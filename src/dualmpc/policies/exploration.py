"""Exploration baselines that dual control is usually compared with.

* :class:`ExcitedCEPolicy`: certainty-equivalent MPC (eq:ce_mpc) plus additive Gaussian
  excitation, ``u_t = clip(pi_CE(x_t, theta_hat_t) + e_t, u_min, u_max)`` with
  ``e_t ~ N(0, var_t I_m)``, ``var_t = variance * (t + 1)^(-decay)`` (``decay = 0``: constant
  variance; ``decay = 1/2`` is the rate of the regret analyses of certainty equivalence with
  decaying excitation). The sum is clipped to the input box, so the applied input is feasible.
* :class:`ThompsonPolicy`: Thompson-sampling MPC: every step, a model is drawn from the
  posterior, ``theta~ = theta_hat_t + C_t xi_t`` with ``C_t C_t' = Sigma_t`` (Cholesky) and
  ``xi_t ~ N(0, I_p)``, and eq:ce_mpc is solved with ``[A~ B~] = mat(theta~)``.

Both take their randomness as explicit standard-normal draws (``xi``), so that a study can give
every episode its own stream (:func:`dualmpc.study.closed_loop.method_draws`); used directly, the
``__call__`` form draws them from a ``numpy.random.Generator`` the caller passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError, NotPositiveDefiniteError
from dualmpc.model.belief import Belief, mat
from dualmpc.policies.base import CEPolicy, MPCCost, PolicyResult, check_belief, check_state

__all__ = ["ExcitedCEPolicy", "ThompsonPolicy", "posterior_sample"]

F64 = NDArray[np.float64]


def _rng(rng: object) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise InvalidTypeError(
            f"rng: expected a numpy.random.Generator (e.g. numpy.random.default_rng(seed)), found {type(rng).__name__}"
        )
    return rng


@dataclass(frozen=True, eq=False)
class ExcitedCEPolicy:
    """CE MPC with additive Gaussian excitation, clipped to the input box (module docstring).

    Parameters
    ----------
    cost : MPCCost
    variance : float
        Excitation variance at ``t = 0`` (``>= 0``; 0 gives CE MPC).
    decay : float
        ``var_t = variance * (t + 1)^(-decay)``, ``decay >= 0``.
    """

    cost: MPCCost
    variance: float
    decay: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.cost, MPCCost):
            raise InvalidTypeError(f"cost: expected an MPCCost, found {type(self.cost).__name__}")
        object.__setattr__(self, "variance", v.scalar("variance", self.variance, low=0.0))
        object.__setattr__(self, "decay", v.scalar("decay", self.decay, low=0.0))

    def std(self, t: int | F64) -> F64:
        """Excitation standard deviation ``sqrt(var_t)`` at step(s) ``t``."""
        return np.asarray(np.sqrt(self.variance * (np.asarray(t, dtype=float) + 1.0) ** (-self.decay)))

    def excite(self, u_ce: F64, xi: F64, t: int | F64) -> F64:
        """``clip(u_ce + std(t) xi, u_min, u_max)`` for CE inputs ``u_ce`` and draws ``xi`` (..., m)."""
        std = self.std(t)
        return np.asarray(np.clip(u_ce + std[..., None] * xi, self.cost.u_min, self.cost.u_max))

    def __call__(self, x: ArrayLike, belief: Belief, *, t: int, rng: np.random.Generator) -> PolicyResult:
        """The excited CE input at step ``t``, drawing the excitation from ``rng``."""
        xa = check_state(x, self.cost.n)
        check_belief(belief, self.cost)
        r = CEPolicy(self.cost).solve_model(xa, belief.A, belief.B)
        xi = _rng(rng).standard_normal(r.u.shape)
        return PolicyResult(u=self.excite(r.u, xi, t), U=r.U, qp=r.qp)


def posterior_sample(theta: F64, Sigma: F64, xi: F64) -> F64:
    """``theta + C xi`` with ``C C' = Sigma`` (lower Cholesky factor): a draw from ``N(theta, Sigma)``.

    Parameters
    ----------
    theta : ndarray, shape (..., p)
    Sigma : ndarray, shape (..., p, p)
    xi : ndarray, shape (..., p)
        Standard normal draws.

    Raises
    ------
    NotPositiveDefiniteError
        ``Sigma`` has no Cholesky factor.
    """
    try:
        C = np.linalg.cholesky(Sigma)
    except np.linalg.LinAlgError:
        raise NotPositiveDefiniteError(
            "Sigma: expected a positive definite posterior covariance to sample from, found a failed Cholesky factorisation"
        ) from None
    out: F64 = theta + np.einsum("...ij,...j->...i", C, xi)
    return out


@dataclass(frozen=True, eq=False)
class ThompsonPolicy:
    """Thompson-sampling MPC: eq:ce_mpc with a model drawn from the posterior every step (module docstring)."""

    cost: MPCCost

    def __post_init__(self) -> None:
        if not isinstance(self.cost, MPCCost):
            raise InvalidTypeError(f"cost: expected an MPCCost, found {type(self.cost).__name__}")

    def solve_sample(
        self, x: F64, theta: F64, Sigma: F64, xi: F64, *, warm_start: ArrayLike | None = None
    ) -> PolicyResult:
        """eq:ce_mpc with ``mat(posterior_sample(theta, Sigma, xi))`` for each item of the batch."""
        n = self.cost.n
        Theta = mat(posterior_sample(theta, Sigma, xi), n)
        return CEPolicy(self.cost).solve_model(x, Theta[..., :n], Theta[..., n:], warm_start=warm_start)

    def __call__(self, x: ArrayLike, belief: Belief, *, rng: np.random.Generator) -> PolicyResult:
        """The first input planned with one posterior sample per item, drawn from ``rng``."""
        xa = check_state(x, self.cost.n)
        check_belief(belief, self.cost)
        theta = np.asarray(belief.theta)
        xi = _rng(rng).standard_normal(np.broadcast_shapes(theta.shape, (*xa.shape[:-1], theta.shape[-1])))
        return self.solve_sample(xa, theta, np.asarray(belief.Sigma), xi)
