"""CE, dual and oracle MPC as batched policies, and the :class:`Policy` protocol.

A policy maps a batch of states ``x`` (..., n) and a :class:`~dualmpc.model.belief.Belief`
to a :class:`PolicyResult` holding the first input ``u_0`` (..., m), the planned
sequence and the QP diagnostics. Any callable ``(x, belief) -> u`` becomes a policy
through :func:`as_policy`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import (
    InvalidTypeError,
    NonConvexError,
    OutOfRangeError,
    ShapeError,
    UnknownKeywordError,
)
from dualmpc.model.belief import Belief
from dualmpc.model.information import info_weight_unchecked, max_alpha_pencil, stage_matrix
from dualmpc.model.systems import LinearSystem
from dualmpc.qp.box import BoxQPSolution, solve_box_qp
from dualmpc.qp.condense import condense

__all__ = [
    "CEPolicy",
    "DualPolicy",
    "FunctionPolicy",
    "MPCCost",
    "OraclePolicy",
    "Policy",
    "PolicyResult",
    "as_policy",
    "make_policy",
]

F64 = NDArray[np.float64]
NonConvexMode = Literal["global", "raise", "clip"]


@dataclass(frozen=True, eq=False)
class MPCCost:
    """The MPC problem data shared by all policies (eq:ce_mpc, eq:dual_mpc).

    Parameters
    ----------
    Q : array_like, shape (n, n)
        State weight, symmetric positive definite.
    R : array_like, shape (m, m)
        Input weight, symmetric positive definite.
    P : array_like, shape (n, n)
        Terminal weight, symmetric positive definite (the paper uses ``P = Q``).
    N : int
        Prediction horizon, ``N >= 1``.
    u_min, u_max : array_like, shape (m,)
        Input bounds, ``u_min <= u_max`` elementwise (finite).
    """

    Q: F64
    R: F64
    P: F64
    N: int
    u_min: F64
    u_max: F64

    def __post_init__(self) -> None:
        Q = v.positive_definite("Q", v.array("Q", _matrix("Q", self.Q), (None, None), batch=False))
        n = Q.shape[0]
        R = v.positive_definite("R", v.array("R", _matrix("R", self.R), (None, None), batch=False))
        m = R.shape[0]
        P = v.positive_definite("P", v.array("P", _matrix("P", self.P), (n, n), batch=False))
        N = v.integer("N", self.N, low=1)
        umin = v.array("u_min", _bound("u_min", self.u_min, m), (m,), batch=False)
        umax = v.array("u_max", _bound("u_max", self.u_max, m), (m,), batch=False)
        if np.any(umin > umax):
            i = int(np.flatnonzero(umin > umax)[0])
            raise OutOfRangeError(
                f"u_min, u_max: expected u_min <= u_max, found u_min[{i}] = {umin[i]:g} > u_max[{i}] = {umax[i]:g}"
            )
        for name, val in (("Q", Q), ("R", R), ("P", P), ("u_min", umin), ("u_max", umax)):
            val = np.array(val)
            val.setflags(write=False)
            object.__setattr__(self, name, val)
        object.__setattr__(self, "N", N)

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.Q.shape[0])

    @property
    def m(self) -> int:
        """Input dimension."""
        return int(self.R.shape[0])

    @property
    def lb(self) -> F64:
        """Lower bounds of the stacked inputs ``U`` (N m,)."""
        return np.tile(self.u_min, self.N)

    @property
    def ub(self) -> F64:
        """Upper bounds of the stacked inputs ``U`` (N m,)."""
        return np.tile(self.u_max, self.N)

    @property
    def stage(self) -> F64:
        """``blkdiag(Q, R)``."""
        return stage_matrix(self.Q, self.R)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MPCCost:
        """Build from a mapping with keys ``Q, R, P, N, u_min, u_max``; unknown keys raise."""
        return cls(**_checked_keywords("MPCCost", data, ("Q", "R", "P", "N", "u_min", "u_max")))


def _matrix(name: str, value: Any) -> F64:
    """A scalar weight stands for a 1 x 1 matrix."""
    arr = _num(value, name)
    return arr.reshape(1, 1) if arr.ndim == 0 else arr


def _bound(name: str, value: object, m: int) -> F64:
    """An input bound broadcast to shape (m,); a shape that does not broadcast raises :class:`ShapeError`."""
    arr = _num(value, name)
    try:
        return np.broadcast_to(arr, (m,))
    except ValueError:
        raise ShapeError(f"{name}: expected a scalar or shape ({m},), found {arr.shape}") from None


def _num(value: Any, name: str) -> F64:
    if isinstance(value, (str, bytes)):
        raise InvalidTypeError(f"{name}: expected a real number or array, found {type(value).__name__}")
    return v.as_float_array(name, value)


def _checked_keywords(owner: str, data: Mapping[str, Any], allowed: tuple[str, ...]) -> dict[str, Any]:
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise UnknownKeywordError(f"{owner}: expected keywords among {list(allowed)}, found unknown {unknown}")
    return dict(data)


@dataclass(frozen=True, eq=False)
class PolicyResult:
    """What a policy returns for a batch of states.

    Attributes
    ----------
    u : ndarray, shape (..., m)
        The input to apply (the first planned input ``u_{0|t}``).
    U : ndarray, shape (..., N, m) or None
        The planned input sequence, where the policy plans one.
    qp : BoxQPSolution or None
        The QP solution with its certificate (status, KKT residual, lambda_min(H), path).
    lambda_min_L : ndarray, shape (...) or None
        Smallest eigenvalue of the stage matrix ``L`` (dual policy).
    alpha : ndarray, shape (...) or None
        The exploration weight actually used (differs from the requested one only with
        ``nonconvex="clip"``).
    """

    u: F64
    U: F64 | None = None
    qp: BoxQPSolution | None = None
    lambda_min_L: F64 | None = None
    alpha: F64 | None = None


@runtime_checkable
class Policy(Protocol):
    """Anything that maps ``(x, belief)`` to a :class:`PolicyResult`."""

    def __call__(self, x: F64, belief: Belief) -> PolicyResult:  # pragma: no cover - protocol
        ...


def check_state(x: ArrayLike, n: int) -> F64:
    return v.array("x", x, (n,))


def _solve_mpc(
    cost: MPCCost, x: F64, A: F64, B: F64, L: F64, *, nonconvex: str, warm_start: ArrayLike | None
) -> tuple[PolicyResult, BoxQPSolution]:
    qp = condense(A, B, x, L, cost.P, cost.N)
    sol = solve_box_qp(
        qp.H,
        qp.f,
        cost.lb,
        cost.ub,
        nonconvex="raise" if nonconvex == "raise" else "global",
        warm_start=warm_start,
        validate=False,
    )
    U = sol.u.reshape(*sol.u.shape[:-1], cost.N, cost.m)
    return PolicyResult(u=U[..., 0, :], U=U, qp=sol), sol


@dataclass(frozen=True, eq=False)
class CEPolicy:
    """Certainty-equivalent MPC (eq:ce_mpc): plans with the posterior mean ``mat(theta_hat) = [A_hat B_hat]``.

    Parameters
    ----------
    cost : MPCCost
    """

    cost: MPCCost

    def __post_init__(self) -> None:
        if not isinstance(self.cost, MPCCost):
            raise InvalidTypeError(f"cost: expected an MPCCost, found {type(self.cost).__name__}")

    def __call__(self, x: ArrayLike, belief: Belief, *, warm_start: ArrayLike | None = None) -> PolicyResult:
        """First input of eq:ce_mpc for each state and belief of the batch."""
        xa = check_state(x, self.cost.n)
        check_belief(belief, self.cost)
        return self.solve_model(xa, belief.A, belief.B, warm_start=warm_start)

    def solve_model(self, x: F64, A: F64, B: F64, *, warm_start: ArrayLike | None = None) -> PolicyResult:
        """eq:ce_mpc for given model matrices ``A`` (..., n, n), ``B`` (..., n, m)."""
        res, _ = _solve_mpc(self.cost, x, A, B, self.cost.stage, nonconvex="global", warm_start=warm_start)
        return res


@dataclass(frozen=True, eq=False)
class DualPolicy:
    """Information-weighted dual MPC (eq:dual_mpc) with stage matrix ``L(Sigma) = blkdiag(Q, R) - alpha W(Sigma)``.

    Parameters
    ----------
    cost : MPCCost
    alpha : float
        Exploration weight, ``alpha >= 0`` (the paper uses 1).
    sigma_w2 : float
        Noise variance in ``W`` (eq:W), ``> 0``.
    nonconvex : {"global", "raise", "clip"}
        When the condensed Hessian is not positive definite: the exact global minimiser
        over the box (default, design decision 4); raise :class:`NonConvexError` naming
        alpha, lambda_min and the largest safe alpha; or ``"clip"`` alpha to
        ``clip_fraction`` times the largest alpha that keeps the Hessian positive definite.
    clip_fraction : float
        In (0, 1); used with ``nonconvex="clip"``.
    """

    cost: MPCCost
    alpha: float
    sigma_w2: float
    nonconvex: NonConvexMode = "global"
    clip_fraction: float = 0.9
    _alpha: float = field(init=False, repr=False, default=0.0)

    def __post_init__(self) -> None:
        if not isinstance(self.cost, MPCCost):
            raise InvalidTypeError(f"cost: expected an MPCCost, found {type(self.cost).__name__}")
        object.__setattr__(self, "alpha", v.scalar("alpha", self.alpha, low=0.0))
        object.__setattr__(self, "sigma_w2", v.scalar("sigma_w2", self.sigma_w2, low=0.0, low_open=True))
        if self.nonconvex not in ("global", "raise", "clip"):
            raise OutOfRangeError(f"nonconvex: expected 'global', 'raise' or 'clip', found {self.nonconvex!r}")
        v.scalar("clip_fraction", self.clip_fraction, low=0.0, high=1.0, low_open=True, high_open=True)

    def __call__(self, x: ArrayLike, belief: Belief, *, warm_start: ArrayLike | None = None) -> PolicyResult:
        """First input of eq:dual_mpc for each state and belief of the batch."""
        xa = check_state(x, self.cost.n)
        check_belief(belief, self.cost)
        return self.solve_model(xa, belief.A, belief.B, belief.Sigma, warm_start=warm_start)

    def solve_model(self, x: F64, A: F64, B: F64, Sigma: F64, *, warm_start: ArrayLike | None = None) -> PolicyResult:
        """eq:dual_mpc for model matrices ``A``, ``B`` and covariance ``Sigma`` (..., p, p)."""
        cost = self.cost
        W = info_weight_unchecked(Sigma, self.sigma_w2, cost.n)
        M = cost.stage
        alpha = np.full(W.shape[:-2], self.alpha)
        if self.nonconvex == "clip" and self.alpha > 0.0:
            qp_ce = condense(A, B, np.zeros(cost.n), M, cost.P, cost.N)
            qp_w = condense(A, B, np.zeros(cost.n), W, np.zeros_like(cost.P), cost.N)
            amax = max_alpha_pencil(qp_ce.H, qp_w.H)
            alpha = np.minimum(alpha, self.clip_fraction * amax)
        L = M - alpha[..., None, None] * W
        lam_L: F64 = np.asarray(np.linalg.eigvalsh(L)[..., 0], dtype=np.float64)
        mode = "raise" if self.nonconvex == "raise" else "global"
        try:
            res, sol = _solve_mpc(cost, x, A, B, L, nonconvex=mode, warm_start=warm_start)
        except NonConvexError as exc:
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
    """Oracle MPC: eq:ce_mpc with the true ``[A* B*]`` (``u^orc = pi_CE(x, theta*)``); ignores the belief."""

    cost: MPCCost
    system: LinearSystem

    def __post_init__(self) -> None:
        if not isinstance(self.cost, MPCCost):
            raise InvalidTypeError(f"cost: expected an MPCCost, found {type(self.cost).__name__}")
        if not isinstance(self.system, LinearSystem):
            raise InvalidTypeError(f"system: expected a LinearSystem, found {type(self.system).__name__}")
        if (self.system.n, self.system.m) != (self.cost.n, self.cost.m):
            raise ShapeError(
                f"system: expected n = {self.cost.n}, m = {self.cost.m} to match the cost, "
                f"found n = {self.system.n}, m = {self.system.m}"
            )

    def __call__(
        self, x: ArrayLike, belief: Belief | None = None, *, warm_start: ArrayLike | None = None
    ) -> PolicyResult:
        """First input of eq:ce_mpc with the true model."""
        xa = check_state(x, self.cost.n)
        res, _ = _solve_mpc(
            self.cost, xa, self.system.A, self.system.B, self.cost.stage, nonconvex="global", warm_start=warm_start
        )
        return res


@dataclass(frozen=True, eq=False)
class FunctionPolicy:
    """Wraps a user's callable ``fn(x, belief) -> u`` (or ``-> PolicyResult``) as a :class:`Policy`."""

    fn: Callable[[F64, Belief], Any]
    m: int

    def __call__(self, x: ArrayLike, belief: Belief) -> PolicyResult:
        """Call the wrapped function and check the shape of its input."""
        xa = v.array("x", x, (None,))
        out = self.fn(xa, belief)
        if isinstance(out, PolicyResult):
            return out
        u = v.array("policy output u", out, (self.m,))
        batch = np.broadcast_shapes(xa.shape[:-1], belief.batch_shape)
        if u.shape[:-1] != batch:
            try:
                u = np.broadcast_to(u, (*batch, self.m)).copy()
            except ValueError:
                raise ShapeError(f"policy output u: expected shape {(*batch, self.m)}, found {u.shape}") from None
        return PolicyResult(u=u)


def as_policy(fn: Callable[[F64, Belief], Any] | Policy, *, m: int) -> Policy:
    """Make any callable ``(x, belief) -> u`` a :class:`Policy`; built-in policies pass through."""
    if isinstance(fn, (CEPolicy, DualPolicy, OraclePolicy, FunctionPolicy)):
        return fn
    if not callable(fn):
        raise InvalidTypeError(f"fn: expected a callable (x, belief) -> u, found {type(fn).__name__}")
    return FunctionPolicy(fn=fn, m=v.integer("m", m, low=1))


def make_policy(kind: str, **options: Any) -> CEPolicy | DualPolicy | OraclePolicy:
    """Build a built-in policy by name: ``"ce"``, ``"dual"`` or ``"oracle"``.

    Keywords are those of :class:`CEPolicy`, :class:`DualPolicy` or :class:`OraclePolicy`;
    an unknown keyword raises :class:`UnknownKeywordError` listing the valid ones.
    """
    table: dict[str, tuple[type, tuple[str, ...]]] = {
        "ce": (CEPolicy, ("cost",)),
        "dual": (DualPolicy, ("cost", "alpha", "sigma_w2", "nonconvex", "clip_fraction")),
        "oracle": (OraclePolicy, ("cost", "system")),
    }
    if kind not in table:
        raise OutOfRangeError(f"kind: expected one of {sorted(table)}, found {kind!r}")
    cls, allowed = table[kind]
    policy: CEPolicy | DualPolicy | OraclePolicy = cls(**_checked_keywords(f"make_policy({kind!r})", options, allowed))
    return policy


def check_belief(belief: Belief, cost: MPCCost) -> None:
    if not isinstance(belief, Belief):
        raise InvalidTypeError(f"belief: expected a Belief, found {type(belief).__name__}")
    if belief.n != cost.n or belief.m != cost.m:
        raise ShapeError(
            f"belief: expected n = {cost.n}, m = {cost.m} (from the cost), found n = {belief.n}, m = {belief.m}"
        )
