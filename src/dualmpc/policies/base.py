"""The policy protocol: the MPC cost, what a policy returns, and any callable made a policy.

A policy maps a batch of states ``x`` (..., n) and a :class:`~dualmpc.model.belief.Belief` to a
:class:`PolicyResult` holding the input to apply ``u`` (..., m), optionally the planned sequence,
the QP certificate and diagnostics. Every policy is called as

    ``policy(x, belief, *, t=0, rng=None)``

where ``t`` is the time step and ``rng`` a :class:`numpy.random.Generator`, the one source of a
randomised policy's draws (:class:`Policy`). Any callable ``(x, belief) -> u`` becomes a policy
through :func:`as_policy`. The built-in policies live in :mod:`dualmpc.policies.mpc` (CE, dual,
oracle), :mod:`dualmpc.policies.exploration` and :mod:`dualmpc.policies.horizon`;
:func:`dualmpc.policies.check.check_policy` checks any policy against the protocol.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError, NonFiniteError, OutOfRangeError, ShapeError, UnknownKeywordError
from dualmpc.model.belief import Belief
from dualmpc.model.information import stage_matrix
from dualmpc.qp.box import BoxQPSolution
from dualmpc.qp.dense import QPSolution

__all__ = [
    "FunctionPolicy",
    "MPCCost",
    "PREV_INPUT_KEYWORD",
    "Policy",
    "PolicyResult",
    "check_belief",
    "check_call",
    "check_cost",
    "check_rng",
    "check_state",
    "check_step",
    "is_randomized",
    "names_keyword",
    "require_rng",
]

F64 = NDArray[np.float64]

CALL_KEYWORDS = ("t", "rng")
"""The keywords of the :class:`Policy` protocol, in the order they are documented."""

PREV_INPUT_KEYWORD = "u_prev"
"""The optional keyword of the previous applied input (``u_{-1}`` of input-rate limits), beyond the protocol:
given only to a policy whose call names it (:func:`names_keyword`)."""


@dataclass(frozen=True, eq=False)
class MPCCost:
    """The MPC problem data shared by all policies: the weights and box of eq. (10) and eq. (22).

    Parameters
    ----------
    Q : array_like, shape (n, n)
        State weight, symmetric positive definite.
    R : array_like, shape (m, m)
        Input weight, symmetric positive definite.
    P : array_like, shape (n, n)
        Terminal weight, symmetric positive definite (the paper uses ``P = Q``,
        ``D-STAGE-K0``).
    N : int
        Prediction horizon, ``N >= 1``.
    u_min, u_max : array_like, shape (m,)
        Input bounds, ``u_min <= u_max`` elementwise; a scalar stands for every input. Infinite bounds
        (``u_min = -inf``, ``u_max = inf``: unbounded inputs) are accepted; NaN, ``u_min = +inf`` and
        ``u_max = -inf`` are not. The exact non-convex path of the dual QP needs finite bounds
        (:class:`~dualmpc.policies.mpc.DualPolicy` says so, naming ``cost.u_min``/``cost.u_max``).

    Raises
    ------
    ShapeError, NotSymmetricError, NotPositiveDefiniteError, OutOfRangeError, InvalidTypeError, NonFiniteError
        For an argument of the wrong shape, an asymmetric or indefinite weight, ``N < 1``,
        ``u_min > u_max``, an empty box (``u_min = +inf`` or ``u_max = -inf``), a NaN bound, a string
        where a number is expected.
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
        if n < 1:
            raise ShapeError(f"Q: expected shape (n, n) with n >= 1 states, found {Q.shape}")
        R = v.positive_definite("R", v.array("R", _matrix("R", self.R), (None, None), batch=False))
        m = R.shape[0]
        if m < 1:
            raise ShapeError(f"R: expected shape (m, m) with m >= 1 inputs, found {R.shape}")
        P = v.positive_definite("P", v.array("P", _matrix("P", self.P), (n, n), batch=False))
        N = v.integer("N", self.N, low=1)
        umin = v.array("u_min", _bound("u_min", self.u_min, m), (m,), batch=False, finite=False)
        umax = v.array("u_max", _bound("u_max", self.u_max, m), (m,), batch=False, finite=False)
        for name, val, empty in (("u_min", umin, np.inf), ("u_max", umax, -np.inf)):
            if np.any(np.isnan(val)):
                i = int(np.flatnonzero(np.isnan(val))[0])
                raise NonFiniteError(f"{name}: expected numbers or +-inf, found NaN at index {i}")
            if np.any(val == empty):
                i = int(np.flatnonzero(val == empty)[0])
                raise OutOfRangeError(
                    f"{name}: expected {'u_min < +inf' if empty > 0 else 'u_max > -inf'} (an empty box otherwise), "
                    f"found {name}[{i}] = {val[i]:g}"
                )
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
        """``blkdiag(Q, R)``, the stage matrix of eq. (10) (``L`` of eq. (20) at ``alpha = 0``)."""
        return stage_matrix(self.Q, self.R)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MPCCost:
        """Build from a mapping with keys ``Q, R, P, N, u_min, u_max``.

        Raises
        ------
        UnknownKeywordError
            A key outside these six.
        """
        return cls(**checked_keywords("MPCCost", data, ("Q", "R", "P", "N", "u_min", "u_max")))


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


def checked_keywords(owner: str, data: Mapping[str, Any], allowed: tuple[str, ...]) -> dict[str, Any]:
    """``dict(data)``, or :class:`UnknownKeywordError` naming the keys outside ``allowed``."""
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise UnknownKeywordError(f"{owner}: expected keywords among {list(allowed)}, found unknown {unknown}")
    return dict(data)


def _no_info() -> Mapping[str, Any]:
    return MappingProxyType({})


@dataclass(frozen=True, eq=False)
class PolicyResult:
    """What a policy returns for a batch of states.

    Attributes
    ----------
    u : ndarray, shape (..., m)
        The input to apply (the first planned input ``u_{0|t}`` for the MPC policies).
    U : ndarray, shape (..., N, m) or None
        The planned input sequence, where the policy plans one.
    qp : BoxQPSolution, QPSolution or None
        The QP solution with its certificate (status, KKT residual, lambda_min(H), path): a
        :class:`~dualmpc.qp.box.BoxQPSolution` for the box QP, a :class:`~dualmpc.qp.dense.QPSolution`
        for a QP with the rows of state or input-rate constraints (``D-CONSTRAINTS``).
    lambda_min_L : ndarray, shape (...) or None
        Smallest eigenvalue of the stage matrix ``L`` of eq. (20) (dual policy).
    alpha : ndarray, shape (...) or None
        The exploration weight actually used (differs from the requested one only with
        ``nonconvex="clip"``, ``D-NONCONVEX``).
    info : mapping of str to any
        Further diagnostics of the policy, read-only (empty by default). The covariance-propagated
        dual MPC puts its SQP diagnostics here (``iterations``, ``status``, ``residual``, ``J``,
        ``J_start``, ``gradient_steps``; :class:`~dualmpc.policies.horizon.HorizonDualPolicy`); a
        policy with constraints puts ``slack``, ``fallback``, ``status``, ``rows`` and ``backoff`` here
        (:class:`~dualmpc.policies.constraints.ConstrainedSolution`).
    """

    u: F64
    U: F64 | None = None
    qp: BoxQPSolution | QPSolution | None = None
    lambda_min_L: F64 | None = None
    alpha: F64 | None = None
    info: Mapping[str, Any] = field(default_factory=_no_info)

    def __post_init__(self) -> None:
        if not isinstance(self.info, Mapping):
            raise InvalidTypeError(f"info: expected a mapping of diagnostics, found {type(self.info).__name__}")
        object.__setattr__(self, "info", MappingProxyType(dict(self.info)))


@runtime_checkable
class Policy(Protocol):
    """Anything that maps ``(x, belief)`` to a :class:`PolicyResult`.

    ``__call__(x, belief, *, t=0, rng=None) -> PolicyResult`` with

    x : array_like, shape (..., n)
        A state or a batch of states.
    belief : Belief
        The belief (batch shape broadcastable with ``x``'s).
    t : int
        The time step (``>= 0``); a policy whose law changes over time (a decaying excitation)
        reads it, the others ignore it.
    rng : numpy.random.Generator or None
        The only source of a randomised policy's draws, so that its numbers follow from explicit
        seeds (``numpy.random.default_rng(numpy.random.SeedSequence(...))``). A randomised policy
        called without one raises :class:`~dualmpc.exceptions.InvalidTypeError`; a batched call
        draws for its items in batch order (C order), so a batch draws what its items would draw
        one after another from the same generator.

    The result's ``u`` has shape ``(*batch, m)``, lies in the cost's input box and does not
    depend on how the states are batched; the call leaves ``x`` and the belief's arrays unchanged
    and rejects bad input with the exceptions of :mod:`dualmpc.exceptions`
    (:func:`~dualmpc.policies.check.check_policy` checks all of this). A policy may declare
    ``randomized = True`` or ``False`` (:func:`is_randomized`).
    """

    def __call__(
        self, x: ArrayLike, belief: Belief, *, t: int = 0, rng: np.random.Generator | None = None
    ) -> PolicyResult:  # pragma: no cover - protocol
        """The first inputs for states ``x`` (shape ``(..., n)``) at ``belief``, at step ``t``, drawing from ``rng``."""
        ...


def check_cost(cost: object) -> MPCCost:
    """``cost`` if it is an :class:`MPCCost`.

    Raises
    ------
    InvalidTypeError
        Anything else.
    """
    if not isinstance(cost, MPCCost):
        raise InvalidTypeError(f"cost: expected an MPCCost, found {type(cost).__name__}")
    return cost


def check_state(x: ArrayLike, n: int) -> F64:
    """``x`` as a float array of shape (..., n), finite.

    Raises
    ------
    ShapeError, NonFiniteError, InvalidTypeError
    """
    return v.array("x", x, (n,))


def check_belief(belief: object, cost: MPCCost) -> Belief:
    """``belief`` if it is a :class:`Belief` with the cost's ``n`` and ``m``.

    Raises
    ------
    InvalidTypeError
        Not a :class:`Belief`.
    ShapeError
        Another ``n`` or ``m`` than the cost's.
    """
    return _belief_of_size(belief, cost.n, cost.m, "from the cost")


def _belief_of_size(belief: object, n: int | None, m: int, source: str) -> Belief:
    if not isinstance(belief, Belief):
        raise InvalidTypeError(f"belief: expected a Belief, found {type(belief).__name__}")
    if (n is not None and belief.n != n) or belief.m != m:
        want = f"n = {n}, m = {m}" if n is not None else f"m = {m}"
        raise ShapeError(f"belief: expected {want} ({source}), found n = {belief.n}, m = {belief.m}")
    return belief


def check_step(t: object) -> int:
    """The time step ``t`` of the :class:`Policy` protocol: an integer ``>= 0``.

    Raises
    ------
    InvalidTypeError, OutOfRangeError
    """
    return v.integer("t", t, low=0)


def check_rng(rng: object) -> np.random.Generator | None:
    """The ``rng`` of the :class:`Policy` protocol for a policy that draws nothing: a generator or ``None``.

    Raises
    ------
    InvalidTypeError
        Anything else.
    """
    if rng is None:
        return None
    return require_rng(rng)


def require_rng(rng: object, owner: str | None = None) -> np.random.Generator:
    """The ``rng`` of a randomised policy: a :class:`numpy.random.Generator`, ``None`` refused.

    Parameters
    ----------
    rng : numpy.random.Generator
    owner : str, optional
        The randomised policy, named in the message.

    Raises
    ------
    InvalidTypeError
        ``rng`` is not a :class:`numpy.random.Generator`; the message says how to make one.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    why = f" ({owner} draws random numbers, only from a generator it is given)" if owner else ""
    raise InvalidTypeError(
        "rng: expected a numpy.random.Generator, e.g. numpy.random.default_rng(numpy.random.SeedSequence(seed))"
        f"{why}, found {type(rng).__name__}"
    )


def check_call(cost: MPCCost, x: ArrayLike, belief: object, t: object, rng: object) -> tuple[F64, Belief, int]:
    """The checked arguments of a built-in policy's call: ``x`` (..., n), the belief and ``t``.

    ``rng`` is checked to be a generator or ``None``; a randomised policy then asks for one
    with :func:`require_rng`.

    Raises
    ------
    ShapeError, NonFiniteError, InvalidTypeError, OutOfRangeError
        From :func:`check_state`, :func:`check_belief`, :func:`check_step` and :func:`check_rng`.
    """
    xa = check_state(x, cost.n)
    b = check_belief(belief, cost)
    v.batch_shape(x=xa.shape[:-1], belief=b.batch_shape)
    step = check_step(t)
    check_rng(rng)
    return xa, b, step


def call_keywords(fn: object) -> frozenset[str]:
    """Which of the protocol's keywords (``t``, ``rng``) ``fn`` accepts, from its signature.

    A ``**kwargs`` parameter accepts both; a callable without an inspectable signature, neither.
    """
    try:
        params = inspect.signature(fn).parameters.values()  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return frozenset()
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return frozenset(CALL_KEYWORDS)
    named = (p.name for p in params if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD))
    return frozenset(name for name in named if name in CALL_KEYWORDS)


def names_keyword(fn: object, name: str) -> bool:
    """Whether ``fn``'s signature names a parameter ``name`` that can be passed by keyword.

    A ``**kwargs`` parameter does not count (unlike :func:`call_keywords`): an optional keyword beyond the
    protocol goes only to a callable that asks for it by name. A callable without an inspectable signature
    names nothing.
    """
    try:
        params = inspect.signature(fn).parameters.values()  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False
    return any(p.name == name and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params)


def is_randomized(policy: object) -> bool:
    """Whether ``policy`` draws random numbers from the ``rng`` it is given.

    Its ``randomized`` attribute where it has a boolean one (every built-in policy does);
    otherwise whether it accepts an ``rng`` keyword. :func:`~dualmpc.study.evaluate.evaluate_policy`
    calls a randomised policy once per episode, each with the episode's own generator.
    """
    flag = getattr(policy, "randomized", None)
    if isinstance(flag, bool):
        return flag
    return "rng" in call_keywords(policy)


@dataclass(frozen=True, eq=False)
class FunctionPolicy:
    """A user's callable ``fn(x, belief) -> u`` (or ``-> PolicyResult``) as a :class:`Policy`.

    Parameters
    ----------
    fn : callable
        ``fn(x, belief)``, given the checked ``x`` (..., n) and the belief; it is also given ``t=``
        and ``rng=`` where its signature accepts them (a named parameter or ``**kwargs``), so a
        plain function of ``(x, belief)`` keeps working.
    m : int
        Input dimension; the output is checked against it and broadcast to the batch.
    """

    fn: Callable[..., Any]
    m: int
    _keywords: frozenset[str] = field(init=False, repr=False, default=frozenset())
    _takes_u_prev: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        if not callable(self.fn):
            raise InvalidTypeError(f"fn: expected a callable (x, belief) -> u, found {type(self.fn).__name__}")
        object.__setattr__(self, "m", v.integer("m", self.m, low=1))
        object.__setattr__(self, "_keywords", call_keywords(self.fn))
        object.__setattr__(self, "_takes_u_prev", names_keyword(self.fn, PREV_INPUT_KEYWORD))

    @property
    def takes_u_prev(self) -> bool:
        """Whether the wrapped callable names a ``u_prev`` parameter (then it is given the previous input)."""
        return self._takes_u_prev

    @property
    def randomized(self) -> bool:
        """Whether the wrapped callable draws random numbers (:func:`is_randomized` of ``fn``)."""
        return is_randomized(self.fn)

    def __call__(
        self,
        x: ArrayLike,
        belief: Belief,
        *,
        t: int = 0,
        rng: np.random.Generator | None = None,
        u_prev: ArrayLike | None = None,
    ) -> PolicyResult:
        """Call the wrapped function and check its output.

        ``u_prev`` (the input applied at the previous step, shape (..., m)) is passed on only to a
        callable that names a ``u_prev`` parameter (:attr:`takes_u_prev`), and only when given.

        Returns
        -------
        PolicyResult
            The function's own, or one holding its output ``u`` broadcast to the batch ``(..., m)``.

        Raises
        ------
        InvalidTypeError
            ``belief`` is not a :class:`Belief`, a bad ``t`` or ``rng``.
        ShapeError
            ``x`` not of the belief's width ``n``, a belief of another ``m``, or an output that does
            not broadcast to ``(*batch, m)``.
        """
        b = _belief_of_size(belief, None, self.m, "the policy's input width")
        xa = check_state(x, b.n)
        v.batch_shape(x=xa.shape[:-1], belief=b.batch_shape)
        given = {"t": check_step(t), "rng": check_rng(rng)}
        kwargs: dict[str, Any] = {k: val for k, val in given.items() if k in self._keywords}
        if self._takes_u_prev and u_prev is not None:
            kwargs[PREV_INPUT_KEYWORD] = u_prev
        out = self.fn(xa, b, **kwargs)
        if isinstance(out, PolicyResult):
            return out
        u = v.array("policy output u", out, (self.m,))
        batch = np.broadcast_shapes(xa.shape[:-1], b.batch_shape)
        if u.shape[:-1] != batch:
            try:
                u = np.broadcast_to(u, (*batch, self.m)).copy()
            except ValueError:
                raise ShapeError(f"policy output u: expected shape {(*batch, self.m)}, found {u.shape}") from None
        return PolicyResult(u=u)
