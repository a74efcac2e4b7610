"""The paper's policies: certainty-equivalent, information-weighted dual and oracle MPC, batched.

* :class:`CEPolicy`: eq. (10) (``eq:ce_mpc``) with the posterior-mean model
  ``mat(theta_hat) = [A_hat B_hat]`` (eq. (9));
* :class:`DualPolicy`: eq. (22) (``eq:dual_mpc``), the stage cost eq. (19) (``eq:ldual``) with the
  stage matrix ``L(Sigma) = blkdiag(Q, R) - alpha W(Sigma)`` of eq. (20), ``W`` of eq. (18), fixed
  over the horizon and summed from ``k = 0`` (``D-STAGE-K0``); a non-convex QP is solved exactly
  (``D-NONCONVEX``);
* :class:`OraclePolicy`: eq. (10) with the true ``[A* B*]`` (Section IV-E).

Each condenses its problem (:func:`~dualmpc.qp.condense.condense`) and solves the box QP with a
certificate (:func:`~dualmpc.qp.box.solve_box_qp`, ``D-CERTIFIED``), for a whole batch of states
and beliefs at once. All three are deterministic: they accept the protocol's ``t`` and ``rng``
(:class:`~dualmpc.policies.base.Policy`) and ignore them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc._codes import BNB_NODE_LIMIT
from dualmpc.exceptions import InvalidTypeError, NonConvexError, OutOfRangeError, ShapeError
from dualmpc.model.belief import Belief
from dualmpc.model.information import info_weight_unchecked, max_alpha_pencil
from dualmpc.model.systems import LinearSystem
from dualmpc.policies.base import (
    MPCCost,
    PolicyResult,
    check_belief,
    check_call,
    check_cost,
    check_rng,
    check_state,
    check_step,
    checked_keywords,
)
from dualmpc.qp.box import BoxQPSolution, solve_box_qp
from dualmpc.qp.condense import CondensedQP, condense

__all__ = ["CEPolicy", "DualPolicy", "OraclePolicy", "make_policy"]

F64 = NDArray[np.float64]
NonConvexMode = Literal["global", "raise", "clip"]


def _solve_mpc(
    cost: MPCCost, x: F64, A: F64, B: F64, L: F64, *, nonconvex: str, warm_start: ArrayLike | None
) -> tuple[PolicyResult, BoxQPSolution]:
    return _solve_condensed(cost, condense(A, B, x, L, cost.P, cost.N), nonconvex=nonconvex, warm_start=warm_start)


def _solve_condensed(
    cost: MPCCost, qp: CondensedQP, *, nonconvex: str, warm_start: ArrayLike | None, node_limit: int = BNB_NODE_LIMIT
) -> tuple[PolicyResult, BoxQPSolution]:
    sol = solve_box_qp(
        qp.H,
        qp.f,
        cost.lb,
        cost.ub,
        nonconvex="raise" if nonconvex == "raise" else "global",
        warm_start=warm_start,
        validate=False,
        node_limit=node_limit,
    )
    U = sol.u.reshape(*sol.u.shape[:-1], cost.N, cost.m)
    return PolicyResult(u=U[..., 0, :], U=U, qp=sol), sol


@dataclass(frozen=True, eq=False)
class _DualProblem:
    """The condensed dual QP of eq. (22) and what built it: ``L`` (eq. (20)), ``W`` (eq. (18)), the ``alpha`` used."""

    qp: CondensedQP
    L: F64
    W: F64
    alpha: F64


def _dual_problem(
    cost: MPCCost,
    x: F64,
    A: F64,
    B: F64,
    Sigma: F64,
    *,
    alpha: float,
    sigma_w2: float,
    clip_fraction: float | None = None,
) -> _DualProblem:
    """Eq. (22)'s condensed QP for (unchecked) arrays: the one construction of :class:`DualPolicy` and ``dual_qp``.

    ``L = blkdiag(Q, R) - alpha W(Sigma)`` at every stage, ``P`` terminal; with ``clip_fraction``
    (``nonconvex="clip"``) ``alpha`` is first clipped to that fraction of the largest alpha that keeps
    the condensed Hessian positive definite.
    """
    W = info_weight_unchecked(Sigma, sigma_w2, cost.n)
    M = cost.stage
    alphas = np.full(W.shape[:-2], alpha)
    if clip_fraction is not None and alpha > 0.0:
        qp_ce = condense(A, B, np.zeros(cost.n), M, cost.P, cost.N)
        qp_w = condense(A, B, np.zeros(cost.n), W, np.zeros_like(cost.P), cost.N)
        amax = max_alpha_pencil(qp_ce.H, qp_w.H)
        alphas = np.minimum(alphas, clip_fraction * amax)
    L = M - alphas[..., None, None] * W
    return _DualProblem(qp=condense(A, B, x, L, cost.P, cost.N), L=L, W=W, alpha=alphas)


class _PlansWithTheBelief:
    """The :class:`~dualmpc.policies.base.Policy` call of CE and dual MPC: check, then plan with the belief."""

    cost: MPCCost
    randomized: ClassVar[bool] = False

    def __post_init__(self) -> None:
        check_cost(self.cost)

    def __call__(
        self,
        x: ArrayLike,
        belief: Belief,
        *,
        t: int = 0,
        rng: np.random.Generator | None = None,
        warm_start: ArrayLike | None = None,
    ) -> PolicyResult:
        """First input for each state ``x`` (..., n) and belief of the batch: the :class:`~dualmpc.policies.base.Policy` call.

        ``t`` and ``rng`` are ignored (the policy is deterministic and time-invariant);
        ``warm_start`` (int8, shape (..., N m)) is an active set to start the QP solver from, e.g.
        the previous step's ``qp.active``. Bad arguments raise as in
        :func:`~dualmpc.policies.base.check_call`.
        """
        xa, b, _ = check_call(self.cost, x, belief, t, rng)
        return self._plan(xa, b, warm_start)

    def _plan(self, x: F64, belief: Belief, warm_start: ArrayLike | None) -> PolicyResult:
        raise NotImplementedError  # pragma: no cover - every subclass plans


@dataclass(frozen=True, eq=False)
class CEPolicy(_PlansWithTheBelief):
    """Certainty-equivalent MPC, eq. (10): plans with the posterior mean ``[A_hat B_hat] = mat(theta_hat)`` (eq. (9)).

    Called as a :class:`~dualmpc.policies.base.Policy`, it returns the first input ``u``, the
    plan ``U`` and the QP solution ``qp``; the belief's covariance never enters.

    Parameters
    ----------
    cost : MPCCost
        Weights, horizon and input box (an :class:`MPCCost`, else
        :class:`~dualmpc.exceptions.InvalidTypeError`).
    """

    cost: MPCCost

    def _plan(self, x: F64, belief: Belief, warm_start: ArrayLike | None) -> PolicyResult:
        return self.solve_model(x, belief.A, belief.B, warm_start=warm_start)

    def solve_model(self, x: F64, A: F64, B: F64, *, warm_start: ArrayLike | None = None) -> PolicyResult:
        """Eq. (10) for given (unchecked) model matrices ``A`` (..., n, n), ``B`` (..., n, m)."""
        res, _ = _solve_mpc(self.cost, x, A, B, self.cost.stage, nonconvex="global", warm_start=warm_start)
        return res


@dataclass(frozen=True, eq=False)
class DualPolicy(_PlansWithTheBelief):
    """Information-weighted dual MPC, eq. (22), with stage matrix ``L(Sigma) = blkdiag(Q, R) - alpha W(Sigma)`` (eq. (20)).

    The stage cost is eq. (19), ``z' L(Sigma_t) z`` with ``z = [x; u]`` and ``W`` of eq. (18), the
    same ``L(Sigma_t)`` at every prediction step ``k = 0 .. N-1`` and the terminal cost
    ``x_N' P x_N`` (``D-STAGE-K0``). Called as a :class:`~dualmpc.policies.base.Policy`, it plans
    with the belief's mean and weighs with its covariance, and returns ``u``, ``U``, ``qp``,
    ``lambda_min_L`` (the smallest eigenvalue of ``L``) and the ``alpha`` used; with
    ``nonconvex="raise"`` a non-convex QP raises :class:`~dualmpc.exceptions.NonConvexError`.

    Parameters
    ----------
    cost : MPCCost
    alpha : float
        Exploration weight, ``alpha >= 0`` (the paper uses 1).
    sigma_w2 : float
        Noise variance in ``W`` (eq. (18)), ``> 0`` (``D-FILTER-NOISE``).
    nonconvex : {"global", "raise", "clip"}
        When the condensed Hessian is not positive definite (``D-NONCONVEX``): the global
        minimiser over the box (default; exact face enumeration up to 12 decision variables,
        branch and bound with a certified gap above, ``D-GLOBAL-BNB``); raise
        :class:`~dualmpc.exceptions.NonConvexError` naming alpha, lambda_min and the largest safe
        alpha; or ``"clip"`` alpha to ``clip_fraction`` times the largest alpha that keeps the
        Hessian positive definite.
    clip_fraction : float
        In (0, 1); used with ``nonconvex="clip"``.
    node_limit : int
        Largest number of branch-and-bound nodes per QP (``>= 1``); a QP that reaches it returns
        its best point with status ``gap`` (``qp.status``, ``qp.lower_bound``).

    Raises
    ------
    InvalidTypeError, OutOfRangeError, NonFiniteError
        ``cost`` not an :class:`MPCCost`, ``alpha < 0``, ``sigma_w2 <= 0``, an unknown ``nonconvex``,
        ``clip_fraction`` outside (0, 1).
    """

    cost: MPCCost
    alpha: float
    sigma_w2: float
    nonconvex: NonConvexMode = "global"
    clip_fraction: float = 0.9
    node_limit: int = BNB_NODE_LIMIT
    _alpha: float = field(init=False, repr=False, default=0.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "alpha", v.scalar("alpha", self.alpha, low=0.0))
        object.__setattr__(self, "sigma_w2", v.scalar("sigma_w2", self.sigma_w2, low=0.0, low_open=True))
        if self.nonconvex not in ("global", "raise", "clip"):
            raise OutOfRangeError(f"nonconvex: expected 'global', 'raise' or 'clip', found {self.nonconvex!r}")
        v.scalar("clip_fraction", self.clip_fraction, low=0.0, high=1.0, low_open=True, high_open=True)
        object.__setattr__(self, "node_limit", v.integer("node_limit", self.node_limit, low=1))

    def _plan(self, x: F64, belief: Belief, warm_start: ArrayLike | None) -> PolicyResult:
        return self.solve_model(x, belief.A, belief.B, belief.Sigma, warm_start=warm_start)

    def solve_model(self, x: F64, A: F64, B: F64, Sigma: F64, *, warm_start: ArrayLike | None = None) -> PolicyResult:
        """Eq. (22) for (unchecked) model matrices ``A``, ``B`` and covariance ``Sigma`` (..., p, p)."""
        cost = self.cost
        problem = _dual_problem(
            cost,
            x,
            A,
            B,
            Sigma,
            alpha=self.alpha,
            sigma_w2=self.sigma_w2,
            clip_fraction=self.clip_fraction if self.nonconvex == "clip" else None,
        )
        W, M, alpha = problem.W, cost.stage, problem.alpha
        lam_L: F64 = np.asarray(np.linalg.eigvalsh(problem.L)[..., 0], dtype=np.float64)
        mode = "raise" if self.nonconvex == "raise" else "global"
        try:
            res, sol = _solve_condensed(
                cost, problem.qp, nonconvex=mode, warm_start=warm_start, node_limit=self.node_limit
            )
        except NonConvexError as exc:
            if mode == "global":  # the exact non-convex path refused an infinite bound
                raise NonConvexError(
                    "cost.u_min, cost.u_max: expected finite input bounds for a non-convex dual QP (its global "
                    f"solution searches the box), found an infinite bound with alpha = "
                    f"{self.alpha:g} and lambda_min(L) = {np.min(lam_L):.6g}; give finite bounds, or "
                    "nonconvex='clip' (alpha clipped to keep the QP convex)"
                ) from None
            qp_ce = condense(A, B, np.zeros(cost.n), M, cost.P, cost.N)
            qp_w = condense(A, B, np.zeros(cost.n), W, np.zeros_like(cost.P), cost.N)
            safe = float(np.min(max_alpha_pencil(qp_ce.H, qp_w.H)))
            raise NonConvexError(
                f"alpha: expected alpha below the largest value that keeps the dual QP convex "
                f"(nonconvex='raise'), found alpha = {self.alpha:g} with lambda_min(L) = {np.min(lam_L):.6g}; "
                f"largest safe alpha for this batch: {safe:.6g}. ({exc})"
            ) from None
        return PolicyResult(u=res.u, U=res.U, qp=sol, lambda_min_L=lam_L, alpha=alpha)


@dataclass(frozen=True, eq=False)
class OraclePolicy:
    """Oracle MPC (Section IV-E): eq. (10) with the true ``[A* B*]``, ``u^orc = pi_CE(x, theta*)``.

    Parameters
    ----------
    cost : MPCCost
    system : LinearSystem
        The true system, of the cost's ``n`` and ``m``.

    Raises
    ------
    InvalidTypeError, ShapeError
    """

    cost: MPCCost
    system: LinearSystem
    randomized: ClassVar[bool] = False

    def __post_init__(self) -> None:
        check_cost(self.cost)
        if not isinstance(self.system, LinearSystem):
            raise InvalidTypeError(f"system: expected a LinearSystem, found {type(self.system).__name__}")
        if (self.system.n, self.system.m) != (self.cost.n, self.cost.m):
            raise ShapeError(
                f"system: expected n = {self.cost.n}, m = {self.cost.m} to match the cost, "
                f"found n = {self.system.n}, m = {self.system.m}"
            )

    def __call__(
        self,
        x: ArrayLike,
        belief: Belief | None = None,
        *,
        t: int = 0,
        rng: np.random.Generator | None = None,
        warm_start: ArrayLike | None = None,
    ) -> PolicyResult:
        """First input of eq. (10) with the true model for each state: the :class:`~dualmpc.policies.base.Policy` call.

        The belief is not used, only checked when given (so that a wrong one is not passed
        unnoticed); ``t`` and ``rng`` are ignored; ``warm_start`` as for :class:`CEPolicy`. Bad
        arguments raise as in :func:`~dualmpc.policies.base.check_call`.
        """
        xa = check_state(x, self.cost.n)
        if belief is not None:
            check_belief(belief, self.cost)
        check_step(t)
        check_rng(rng)
        res, _ = _solve_mpc(
            self.cost, xa, self.system.A, self.system.B, self.cost.stage, nonconvex="global", warm_start=warm_start
        )
        return res


def make_policy(kind: str, **options: Any) -> CEPolicy | DualPolicy | OraclePolicy:
    """Build a built-in policy by name.

    Parameters
    ----------
    kind : {"ce", "dual", "oracle"}
    **options
        The keywords of :class:`CEPolicy`, :class:`DualPolicy` or :class:`OraclePolicy`.

    Raises
    ------
    OutOfRangeError
        An unknown ``kind``.
    UnknownKeywordError
        A keyword the policy does not take; the message lists the valid ones.
    """
    table: dict[str, tuple[type, tuple[str, ...]]] = {
        "ce": (CEPolicy, ("cost",)),
        "dual": (DualPolicy, ("cost", "alpha", "sigma_w2", "nonconvex", "clip_fraction", "node_limit")),
        "oracle": (OraclePolicy, ("cost", "system")),
    }
    if kind not in table:
        raise OutOfRangeError(f"kind: expected one of {sorted(table)}, found {kind!r}")
    cls, allowed = table[kind]
    policy: CEPolicy | DualPolicy | OraclePolicy = cls(**checked_keywords(f"make_policy({kind!r})", options, allowed))
    return policy
