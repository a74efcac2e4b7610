"""Exploration baselines that dual control is usually compared with (``D-BASELINES``).

* :class:`ExcitedCEPolicy`: certainty-equivalent MPC (eq. (10)) plus additive Gaussian
  excitation, ``u_t = clip(pi_CE(x_t, theta_hat_t) + e_t, u_min, u_max)`` with
  ``e_t ~ N(0, var_t I_m)``, ``var_t = variance * (t + 1)^(-decay)`` (``decay = 0``: constant
  variance; ``decay = 1/2`` is the rate of the regret analyses of certainty equivalence with
  decaying excitation). The sum is clipped to the input box, so the applied input is feasible.
  With ``constraints`` the CE input is the constrained solve's, and the excited input is also
  clipped to the rate limits around ``u_prev``; the excitation is added *after* the constrained
  solve, so it may push the true state beyond the state bounds (which is what a study's safety
  metrics measure).
* :class:`ThompsonPolicy`: Thompson-sampling MPC: every step, a model is drawn from the
  posterior, ``theta~ = theta_hat_t + C_t xi_t`` with ``C_t C_t' = Sigma_t`` (Cholesky) and
  ``xi_t ~ N(0, I_p)``, and eq. (10) is solved with ``[A~ B~] = mat(theta~)`` (with its
  ``constraints``, predicted with the sampled model).

Both take their randomness as explicit standard-normal draws (``xi``), so that a study can give
every episode its own stream (:func:`dualmpc.study.noise.method_draws`, ``D-NOISE-STREAMS``); the
``__call__`` form of the :class:`~dualmpc.policies.base.Policy` protocol draws them from the
``numpy.random.Generator`` the caller passes as ``rng`` and refuses to run without one. A batched
call draws for its items in batch order, so a batch draws what its items would draw one after
another from the same generator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import NotPositiveDefiniteError
from dualmpc.model.belief import Belief, mat
from dualmpc.policies.base import MPCCost, PolicyResult, check_call, check_cost, require_rng
from dualmpc.policies.constraints import MPCConstraints, check_constraints, check_u_prev
from dualmpc.policies.mpc import CEPolicy

__all__ = ["ExcitedCEPolicy", "ThompsonPolicy", "posterior_sample"]

F64 = NDArray[np.float64]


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
    constraints : MPCConstraints, optional
        Constraints of the CE solve (``D-CONSTRAINTS``); with rate limits the excited input is also
        clipped to ``[u_prev + du_min, u_prev + du_max]``. None (default): the box QP alone.

    Raises
    ------
    InvalidTypeError, OutOfRangeError, NonFiniteError
        A bad option, named in the message.
    """

    cost: MPCCost
    variance: float
    decay: float = 0.0
    constraints: MPCConstraints | None = None
    randomized: ClassVar[bool] = True

    def __post_init__(self) -> None:
        check_cost(self.cost)
        object.__setattr__(self, "variance", v.scalar("variance", self.variance, low=0.0))
        object.__setattr__(self, "decay", v.scalar("decay", self.decay, low=0.0))
        if self.constraints is not None:
            check_constraints(self.constraints, self.cost)

    def std(self, t: int | F64) -> F64:
        """Excitation standard deviation ``sqrt(var_t)`` at step(s) ``t``."""
        return np.asarray(np.sqrt(self.variance * (np.asarray(t, dtype=float) + 1.0) ** (-self.decay)))

    def excite(self, u_ce: F64, xi: F64, t: int | F64, *, u_prev: F64 | None = None) -> F64:
        """``clip(u_ce + std(t) xi, u_min, u_max)`` for CE inputs ``u_ce`` and draws ``xi`` (..., m).

        With rate limits in ``constraints`` and ``u_prev`` (..., m) given, the result is then clipped
        to ``[u_prev + du_min, u_prev + du_max]`` as well (inside the box: ``u_prev`` is in the box and
        ``du_min <= 0 <= du_max``, so the two intervals meet).
        """
        std = self.std(t)
        u = np.clip(u_ce + std[..., None] * xi, self.cost.u_min, self.cost.u_max)
        cons = self.constraints
        if cons is not None and u_prev is not None and cons.rate_limited:
            lo = np.maximum(self.cost.u_min, u_prev + (-np.inf if cons.du_min is None else cons.du_min))
            hi = np.minimum(self.cost.u_max, u_prev + (np.inf if cons.du_max is None else cons.du_max))
            u = np.clip(u, lo, hi)
        return np.asarray(u)

    def __call__(
        self,
        x: ArrayLike,
        belief: Belief,
        *,
        t: int = 0,
        rng: np.random.Generator | None = None,
        u_prev: ArrayLike | None = None,
    ) -> PolicyResult:
        """The excited CE input at step ``t``: the :class:`~dualmpc.policies.base.Policy` call.

        ``t`` sets the variance ``var_t``; ``standard_normal(u.shape)`` is drawn from ``rng``, which
        is required (``None`` raises :class:`~dualmpc.exceptions.InvalidTypeError`; other bad
        arguments raise as in :func:`~dualmpc.policies.base.check_call`). ``u_prev`` is the previous
        input of the rate limits (used only with ``constraints``). The result holds the excited ``u``
        with the ``U``, ``qp`` and ``info`` of the CE plan it perturbs.
        """
        xa, b, step = check_call(self.cost, x, belief, t, rng)
        gen = require_rng(rng, "ExcitedCEPolicy")
        up = None if self.constraints is None else check_u_prev(u_prev, self.constraints, self.cost)
        r = CEPolicy(self.cost, constraints=self.constraints).solve_model(xa, b.A, b.B, u_prev=up, Sigma=b.Sigma)
        xi = gen.standard_normal(r.u.shape)
        return PolicyResult(u=self.excite(r.u, xi, step, u_prev=up), U=r.U, qp=r.qp, info=r.info)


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
    """Thompson-sampling MPC: eq. (10) with a model drawn from the posterior every step (module docstring).

    Parameters
    ----------
    cost : MPCCost
        The problem each sampled model is planned with (an :class:`MPCCost`, else
        :class:`~dualmpc.exceptions.InvalidTypeError`).
    constraints : MPCConstraints, optional
        Constraints of each sampled model's CE solve (``D-CONSTRAINTS``), predicted with the sampled
        model; ``tighten="sigma"`` backs off with the posterior covariance. None (default): the box QP.
    """

    cost: MPCCost
    constraints: MPCConstraints | None = None
    randomized: ClassVar[bool] = True

    def __post_init__(self) -> None:
        check_cost(self.cost)
        if self.constraints is not None:
            check_constraints(self.constraints, self.cost)

    def solve_sample(
        self,
        x: F64,
        theta: F64,
        Sigma: F64,
        xi: F64,
        *,
        warm_start: ArrayLike | None = None,
        u_prev: F64 | None = None,
    ) -> PolicyResult:
        """Eq. (10) with ``mat(posterior_sample(theta, Sigma, xi))`` for each item of the batch (unchecked arrays).

        ``u_prev`` (the previous input of the rate limits) is used only with ``constraints``.
        """
        n = self.cost.n
        Theta = mat(posterior_sample(theta, Sigma, xi), n)
        return CEPolicy(self.cost, constraints=self.constraints).solve_model(
            x, Theta[..., :n], Theta[..., n:], warm_start=warm_start, u_prev=u_prev, Sigma=Sigma
        )

    def __call__(
        self,
        x: ArrayLike,
        belief: Belief,
        *,
        t: int = 0,
        rng: np.random.Generator | None = None,
        u_prev: ArrayLike | None = None,
    ) -> PolicyResult:
        """The input planned with one posterior sample per item: the :class:`~dualmpc.policies.base.Policy` call.

        ``standard_normal((*batch, p))`` is drawn from ``rng``, which is required (``None`` raises
        :class:`~dualmpc.exceptions.InvalidTypeError`); ``t`` is ignored, a model is drawn at every
        call; ``u_prev`` as for :class:`ExcitedCEPolicy`. A covariance without a Cholesky factor raises
        :class:`~dualmpc.exceptions.NotPositiveDefiniteError`, other bad arguments as in
        :func:`~dualmpc.policies.base.check_call`.
        """
        xa, b, _ = check_call(self.cost, x, belief, t, rng)
        gen = require_rng(rng, "ThompsonPolicy")
        up = None if self.constraints is None else check_u_prev(u_prev, self.constraints, self.cost)
        theta = np.asarray(b.theta)
        xi = gen.standard_normal(np.broadcast_shapes(theta.shape, (*xa.shape[:-1], theta.shape[-1])))
        return self.solve_sample(xa, theta, np.asarray(b.Sigma), xi, u_prev=up)
