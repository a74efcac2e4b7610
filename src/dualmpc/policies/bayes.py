"""The Bayes-optimal dual controller of the scalar unknown-gain problem as a :class:`~dualmpc.policies.base.Policy`.

:class:`BayesOptimalPolicy` wraps a solved dynamic program (:func:`dualmpc.model.bayes.solve_bayes_dp`) for
``n = m = 1``. The package's belief is over ``theta = vec([A B]) = [a, b]``; the policy reads the gain's mean
``mu = theta[..., 1]`` and variance ``s2 = Sigma[..., 1, 1]`` and takes ``a`` as known (the problem's; the
belief's ``theta[..., 0]`` and the rest of ``Sigma`` are not read). Its input at step ``t`` is
:meth:`dualmpc.model.bayes.BayesDPSolution.policy`, which exists for ``0 <= t <= T - 1``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError
from dualmpc.model.bayes import BayesDPSolution
from dualmpc.model.belief import Belief
from dualmpc.policies.base import MPCCost, PolicyResult, check_call

__all__ = ["BayesOptimalPolicy"]

F64 = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class BayesOptimalPolicy:
    """The DP's Bayes-optimal input for a scalar system with an unknown input gain (module docstring).

    Parameters
    ----------
    solution : BayesDPSolution
        The solved DP.
    threads : int, optional
        Worker threads of the policy's minimisation (default: ``DUALMPC_THREADS`` or the usable cores).

    Raises
    ------
    InvalidTypeError
        ``solution`` is not a :class:`~dualmpc.model.bayes.BayesDPSolution`.
    """

    solution: BayesDPSolution
    threads: int | None = None
    randomized: ClassVar[bool] = False
    _cost: MPCCost | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        if not isinstance(self.solution, BayesDPSolution):
            raise InvalidTypeError(f"solution: expected a BayesDPSolution, found {type(self.solution).__name__}")
        if self.threads is not None:
            object.__setattr__(self, "threads", v.integer("threads", self.threads, low=1))
        p = self.solution.problem
        one = np.ones((1, 1))
        cost = MPCCost(
            Q=max(p.q, 1e-12) * one,
            R=p.r * one,
            P=max(p.q_T, 1e-12) * one,
            N=p.T,
            u_min=np.array([p.u_min]),
            u_max=np.array([p.u_max]),
        )
        object.__setattr__(self, "_cost", cost)

    @property
    def cost(self) -> MPCCost:
        """The problem as an :class:`~dualmpc.policies.base.MPCCost`: ``Q = q``, ``R = r``, ``P = q_T``, ``N = T``, the box.

        A zero weight ``q`` or ``q_T`` is given as ``1e-12`` (an :class:`MPCCost` needs positive definite weights);
        the policy's call reads only ``n``, ``m`` and the box of it.
        """
        assert self._cost is not None  # set in __post_init__
        return self._cost

    def __call__(
        self, x: ArrayLike, belief: Belief, *, t: int = 0, rng: np.random.Generator | None = None
    ) -> PolicyResult:
        """The Bayes-optimal input at step ``t``: the :class:`~dualmpc.policies.base.Policy` call.

        Parameters
        ----------
        x : array_like, shape (..., 1)
        belief : Belief
            Over ``[a, b]`` (``n = m = 1``), batch shape broadcastable with ``x``'s.
        t : int
            Step, ``0 <= t <= T - 1``.
        rng : numpy.random.Generator or None
            Not used (the policy is deterministic).

        Returns
        -------
        PolicyResult
            ``u`` of shape ``(*batch, 1)``; ``info`` holds the Bellman value ``J`` at the state (``(*batch,)``).

        Raises
        ------
        OutOfRangeError
            ``t >= T`` (the DP has no stage beyond ``T - 1``) or ``t < 0``.
        ShapeError, NonFiniteError, InvalidTypeError
            A bad ``x`` or belief, as in :func:`~dualmpc.policies.base.check_call`.
        """
        xa, b, step = check_call(self.cost, x, belief, t, rng)
        v.integer("t", step, high=self.solution.problem.T - 1)
        mu = np.asarray(b.theta)[..., 1]
        s2 = np.asarray(b.Sigma)[..., 1, 1]
        u, j = self.solution.bellman(step, xa[..., 0], mu, s2, threads=self.threads)
        return PolicyResult(u=u[..., None], info={"J": j})
