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
and beliefs at once. With ``constraints`` (:class:`~dualmpc.policies.constraints.MPCConstraints`:
state bounds, stage rows, a terminal set, input-rate limits; ``D-CONSTRAINTS``) the same condensed QP
gets the constraints' rows and is solved by :func:`~dualmpc.qp.dense.solve_qp`
(:func:`~dualmpc.policies.constraints.solve_constrained`); without, nothing changes. All three are
deterministic: they accept the protocol's ``t`` and ``rng`` (:class:`~dualmpc.policies.base.Policy`)
and ignore them.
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
from dualmpc.policies.constraints import MPCConstraints, check_constraints, check_u_prev, solve_constrained
from dualmpc.qp.box import BoxQPSolution, solve_box_qp
from dualmpc.qp.condense import CondensedQP, condense
from dualmpc.qp.dense import QPSolution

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


def _solve_with_constraints(
    cost: MPCCost,
    constraints: MPCConstraints,
    qp: CondensedQP,
    A: F64,
    B: F64,
    x: F64,
    *,
    u_prev: F64 | None,
    Sigma: F64 | None,
    nonconvex: Literal["global", "raise"],
    warm_start: ArrayLike | None,
    node_limit: int = BNB_NODE_LIMIT,
) -> PolicyResult:
    """The condensed QP with the constraints' rows (``D-CONSTRAINTS``), as a :class:`PolicyResult`."""
    out = solve_constrained(
        qp, cost, constraints, A, B, x, u_prev=u_prev, Sigma=Sigma, nonconvex=nonconvex, node_limit=node_limit,
        warm_start=warm_start,
    )  # fmt: skip
    return PolicyResult(u=out.U[..., 0, :], U=out.U, qp=out.qp, info=out.info)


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
    constraints: MPCConstraints | None
    randomized: ClassVar[bool] = False

    def __post_init__(self) -> None:
        check_cost(self.cost)
        if self.constraints is not None:
            check_constraints(self.constraints, self.cost)

    def __call__(
        self,
        x: ArrayLike,
        belief: Belief,
        *,
        t: int = 0,
        rng: np.random.Generator | None = None,
        warm_start: ArrayLike | None = None,
        u_prev: ArrayLike | None = None,
    ) -> PolicyResult:
        """First input for each state ``x`` (..., n) and belief of the batch: the :class:`~dualmpc.policies.base.Policy` call.

        ``t`` and ``rng`` are ignored (the policy is deterministic and time-invariant);
        ``warm_start`` (int8) is an active set to start the QP solver from, e.g. the previous step's
        ``qp.active`` (shape (..., N m); with constraints (..., k + r) of the constrained QP). ``u_prev``
        (..., m) is the input applied at the previous step, ``u_{-1}`` of the input-rate limits (needed
        when the constraints set them, else ignored). Bad arguments raise as in
        :func:`~dualmpc.policies.base.check_call`; ``u_prev`` as in
        :func:`~dualmpc.policies.constraints.check_u_prev`.
        """
        xa, b, _ = check_call(self.cost, x, belief, t, rng)
        up = None if self.constraints is None else check_u_prev(u_prev, self.constraints, self.cost)
        return self._plan(xa, b, warm_start, up)

    def _plan(self, x: F64, belief: Belief, warm_start: ArrayLike | None, u_prev: F64 | None) -> PolicyResult:
        raise NotImplementedError  # pragma: no cover - every subclass plans


@dataclass(frozen=True, eq=False)
class CEPolicy(_PlansWithTheBelief):
    """Certainty-equivalent MPC, eq. (10): plans with the posterior mean ``[A_hat B_hat] = mat(theta_hat)`` (eq. (9)).

    Called as a :class:`~dualmpc.policies.base.Policy`, it returns the first input ``u``, the
    plan ``U`` and the QP solution ``qp``; the belief's covariance never enters the cost (only the
    back-off of ``constraints.tighten="sigma"``).

    Parameters
    ----------
    cost : MPCCost
        Weights, horizon and input box (an :class:`MPCCost`, else
        :class:`~dualmpc.exceptions.InvalidTypeError`).
    constraints : MPCConstraints, optional
        State and input-rate constraints (``D-CONSTRAINTS``), predicted with the posterior mean
        ``A_hat``, ``B_hat``; ``qp`` is then a :class:`~dualmpc.qp.dense.QPSolution` and ``info`` holds
        ``slack``, ``fallback``, ``status``, ``rows`` (and ``backoff`` when tightened;
        :class:`~dualmpc.policies.constraints.ConstrainedSolution`). None (default): the box QP alone.
    """

    cost: MPCCost
    constraints: MPCConstraints | None = None

    def _plan(self, x: F64, belief: Belief, warm_start: ArrayLike | None, u_prev: F64 | None) -> PolicyResult:
        return self.solve_model(x, belief.A, belief.B, warm_start=warm_start, u_prev=u_prev, Sigma=belief.Sigma)

    def solve_model(
        self,
        x: F64,
        A: F64,
        B: F64,
        *,
        warm_start: ArrayLike | None = None,
        u_prev: F64 | None = None,
        Sigma: F64 | None = None,
    ) -> PolicyResult:
        """Eq. (10) for given (unchecked) model matrices ``A`` (..., n, n), ``B`` (..., n, m).

        ``u_prev`` and ``Sigma`` (the covariance of the back-off) are used only with ``constraints``.
        """
        cost = self.cost
        if self.constraints is None:
            res, _ = _solve_mpc(cost, x, A, B, cost.stage, nonconvex="global", warm_start=warm_start)
            return res
        qp = condense(A, B, x, cost.stage, cost.P, cost.N)
        return _solve_with_constraints(
            cost, self.constraints, qp, A, B, x, u_prev=u_prev, Sigma=Sigma, nonconvex="global", warm_start=warm_start
        )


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
    constraints : MPCConstraints, optional
        State and input-rate constraints (``D-CONSTRAINTS``), predicted with the posterior mean; the
        constrained QP, non-convex or not, is solved by :func:`~dualmpc.qp.dense.solve_qp` (branch and
        bound for a non-convex one), ``qp`` is then a :class:`~dualmpc.qp.dense.QPSolution` and ``info``
        holds the constraints' diagnostics (as for :class:`CEPolicy`). None (default): the box QP alone.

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
    constraints: MPCConstraints | None = None
    _alpha: float = field(init=False, repr=False, default=0.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "alpha", v.scalar("alpha", self.alpha, low=0.0))
        object.__setattr__(self, "sigma_w2", v.scalar("sigma_w2", self.sigma_w2, low=0.0, low_open=True))
        if self.nonconvex not in ("global", "raise", "clip"):
            raise OutOfRangeError(f"nonconvex: expected 'global', 'raise' or 'clip', found {self.nonconvex!r}")
        v.scalar("clip_fraction", self.clip_fraction, low=0.0, high=1.0, low_open=True, high_open=True)
        object.__setattr__(self, "node_limit", v.integer("node_limit", self.node_limit, low=1))

    def _plan(self, x: F64, belief: Belief, warm_start: ArrayLike | None, u_prev: F64 | None) -> PolicyResult:
        return self.solve_model(x, belief.A, belief.B, belief.Sigma, warm_start=warm_start, u_prev=u_prev)

    def solve_model(
        self,
        x: F64,
        A: F64,
        B: F64,
        Sigma: F64,
        *,
        warm_start: ArrayLike | None = None,
        u_prev: F64 | None = None,
    ) -> PolicyResult:
        """Eq. (22) for (unchecked) model matrices ``A``, ``B`` and covariance ``Sigma`` (..., p, p).

        ``u_prev`` (the previous input of the rate limits) is used only with ``constraints``.
        """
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
        mode: Literal["global", "raise"] = "raise" if self.nonconvex == "raise" else "global"
        sol: BoxQPSolution | QPSolution | None
        try:
            if self.constraints is None:
                res, sol = _solve_condensed(
                    cost, problem.qp, nonconvex=mode, warm_start=warm_start, node_limit=self.node_limit
                )
            else:
                res = _solve_with_constraints(
                    cost, self.constraints, problem.qp, A, B, x, u_prev=u_prev, Sigma=Sigma, nonconvex=mode,
                    warm_start=warm_start, node_limit=self.node_limit,
                )  # fmt: skip
                sol = res.qp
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
        return PolicyResult(u=res.u, U=res.U, qp=sol, lambda_min_L=lam_L, alpha=alpha, info=res.info)


@dataclass(frozen=True, eq=False)
class OraclePolicy:
    """Oracle MPC (Section IV-E): eq. (10) with the true ``[A* B*]``, ``u^orc = pi_CE(x, theta*)``.

    Parameters
    ----------
    cost : MPCCost
    system : LinearSystem
        The true system, of the cost's ``n`` and ``m``.
    constraints : MPCConstraints, optional
        State and input-rate constraints (``D-CONSTRAINTS``), predicted with the true model. The oracle
        has no parameter covariance, so ``tighten="sigma"`` backs nothing off. None (default): the box
        QP alone.

    Raises
    ------
    InvalidTypeError, ShapeError
    """

    cost: MPCCost
    system: LinearSystem
    constraints: MPCConstraints | None = None
    randomized: ClassVar[bool] = False

    def __post_init__(self) -> None:
        check_cost(self.cost)
        if self.constraints is not None:
            check_constraints(self.constraints, self.cost)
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
        u_prev: ArrayLike | None = None,
    ) -> PolicyResult:
        """First input of eq. (10) with the true model for each state: the :class:`~dualmpc.policies.base.Policy` call.

        The belief is not used, only checked when given (so that a wrong one is not passed
        unnoticed); ``t`` and ``rng`` are ignored; ``warm_start`` and ``u_prev`` as for
        :class:`CEPolicy`. Bad arguments raise as in :func:`~dualmpc.policies.base.check_call`.
        """
        xa = check_state(x, self.cost.n)
        if belief is not None:
            check_belief(belief, self.cost)
        check_step(t)
        check_rng(rng)
        cost, A, B = self.cost, self.system.A, self.system.B
        if self.constraints is None:
            res, _ = _solve_mpc(cost, xa, A, B, cost.stage, nonconvex="global", warm_start=warm_start)
            return res
        up = check_u_prev(u_prev, self.constraints, cost)
        qp = condense(A, B, xa, cost.stage, cost.P, cost.N)
        return _solve_with_constraints(
            cost, self.constraints, qp, A, B, xa, u_prev=up, Sigma=None, nonconvex="global", warm_start=warm_start
        )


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
        "ce": (CEPolicy, ("cost", "constraints")),
        "dual": (
            DualPolicy,
            ("cost", "alpha", "sigma_w2", "nonconvex", "clip_fraction", "node_limit", "constraints"),
        ),
        "oracle": (OraclePolicy, ("cost", "system", "constraints")),
    }
    if kind not in table:
        raise OutOfRangeError(f"kind: expected one of {sorted(table)}, found {kind!r}")
    cls, allowed = table[kind]
    policy: CEPolicy | DualPolicy | OraclePolicy = cls(**checked_keywords(f"make_policy({kind!r})", options, allowed))
    return policy
