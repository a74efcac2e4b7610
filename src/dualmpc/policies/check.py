"""``check_policy``: checks that a policy honours the :class:`~dualmpc.policies.base.Policy` protocol.

In the manner of scikit-learn's ``check_estimator``: :func:`check_policy` calls a policy on a few
states and beliefs built from a seed and raises :class:`~dualmpc.exceptions.PolicyCheckError` at
the first check it fails, naming the check, what it expected and what it found. The checks
(:data:`CHECKS`), in the order they run (``result type`` and ``no mutation`` are checked at every
call, from the first on):

``callable``
    The policy is callable.
``plain call``
    ``policy(x, belief)`` returns; a randomised policy may instead refuse with an
    :class:`~dualmpc.exceptions.InvalidTypeError` whose message names ``rng``.
``keywords``
    ``policy(x, belief, t=..., rng=...)`` returns, for ``t = 0`` and a later step.
``result type``
    Every call returns a :class:`~dualmpc.policies.base.PolicyResult` whose ``u`` is a real
    floating-point ndarray.
``shape``
    ``u`` has shape ``(m,)`` for one state ``(n,)`` and one belief, ``(B, m)`` for a batch of
    states ``(B, n)``, and ``(B, m)`` for a belief batch of shape ``(B,)``.
``finite``
    ``u`` holds no NaN or infinity.
``input box``
    ``u_min <= u <= u_max`` of the cost, to ``1e-12 max(1, |bound|)``. The closed loop applies
    what the policy returns, unclipped, so an input outside the box is a failure, not a warning.
``determinism``
    The same ``rng`` seed gives the same ``u``, bit for bit; a policy that declares
    ``randomized = False`` gives the same ``u`` for different seeds too.
``batch``
    A batch gives the inputs of its items called one by one, to ``1e-12 max(1, |u|)``: for a batch
    of states with one belief, and for a belief batch. The items are called in batch order with
    one generator of the batch call's seed, so a randomised policy that draws in batch order
    (as the protocol asks) passes.
``no mutation``
    No call changes ``x`` or the belief's ``theta`` and ``Sigma``.
``bad input``
    A state of the wrong width is refused with :class:`~dualmpc.exceptions.ShapeError`, a
    non-finite state with :class:`~dualmpc.exceptions.NonFiniteError`, a belief that is not a
    :class:`~dualmpc.model.belief.Belief` with :class:`~dualmpc.exceptions.InvalidTypeError` and
    a belief of another ``m`` with :class:`~dualmpc.exceptions.ShapeError`.

A policy that raises one of :mod:`dualmpc.exceptions`' errors for a belief batch is taken not to
support belief batches, and the belief-batch checks are skipped; any other exception fails.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import (
    DualMPCError,
    InvalidTypeError,
    NonFiniteError,
    PolicyCheckError,
    ShapeError,
)
from dualmpc.model.belief import Belief, vec
from dualmpc.policies.base import MPCCost, PolicyResult, check_belief, check_cost

__all__ = ["CHECKS", "check_policy"]

F64 = NDArray[np.float64]

CHECKS = (
    "callable",
    "plain call",
    "keywords",
    "result type",
    "shape",
    "finite",
    "input box",
    "determinism",
    "batch",
    "no mutation",
    "bad input",
)
"""The names of :func:`check_policy`'s checks, in the order they run (module docstring)."""

BATCH = 4
"""Items of the batches the checks call the policy with."""
TOL = 1e-12
"""Tolerance of the ``input box`` and ``batch`` checks, relative to ``max(1, |value|)``."""
LATER_STEP = 7
"""The later step of the ``keywords`` check (a time-varying law reads it)."""


def _fail(check: str, expected: str, found: str) -> PolicyCheckError:
    return PolicyCheckError(f"check_policy: check {check!r} failed: expected {expected}, found {found}")


def _found(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _gen(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


class _Caller:
    """Calls the policy, checking each result's type and that the call leaves its inputs alone."""

    def __init__(self, policy: Callable[..., Any], seed: int) -> None:
        self.policy = policy
        self.seed = seed

    def raw(self, x: F64, belief: Any, **kw: Any) -> Any:
        """The call itself; checks ``no mutation`` of ``x`` and the belief's arrays."""
        arrays = {"x": x}
        if isinstance(belief, Belief):
            arrays.update({"belief.theta": belief.theta, "belief.Sigma": belief.Sigma})
        before = {name: np.array(a, copy=True) for name, a in arrays.items()}
        out = self.policy(x, belief, **kw)
        for name, a in arrays.items():
            if not np.array_equal(a, before[name], equal_nan=True):
                same = (a == before[name]) | (np.isnan(a) & np.isnan(before[name]))
                where = tuple(int(i) for i in np.argwhere(~same)[0])
                raise _fail("no mutation", f"the call to leave {name} unchanged", f"{name}{list(where)} changed")
        return out

    def __call__(self, check: str, x: F64, belief: Belief, *, t: int = 0, key: tuple[int, ...] = ()) -> F64:
        """``u`` of ``policy(x, belief, t=t, rng=<generator of (seed, key)>)``; a failed call fails ``check``."""
        try:
            out = self.raw(x, belief, t=t, rng=_gen(self.seed, *key))
        except PolicyCheckError:
            raise
        except Exception as exc:
            raise _fail(
                check, f"policy(x, belief, t={t}, rng=Generator) to return, x of shape {x.shape}", _found(exc)
            ) from exc
        return _u_of(out)


def _u_of(out: object) -> F64:
    if not isinstance(out, PolicyResult):
        raise _fail("result type", "a PolicyResult", type(out).__name__)
    u = out.u
    if not isinstance(u, np.ndarray) or u.dtype.kind != "f":
        what = f"ndarray of dtype {u.dtype}" if isinstance(u, np.ndarray) else type(u).__name__
        raise _fail("result type", "PolicyResult.u a real floating-point ndarray", what)
    return u


def _check_inputs(u: F64, shape: tuple[int, ...], cost: MPCCost, what: str) -> None:
    """The ``shape``, ``finite`` and ``input box`` checks of one output."""
    if u.shape != shape:
        raise _fail("shape", f"u of shape {shape} for {what}", f"shape {u.shape}")
    if not np.all(np.isfinite(u)):
        raise _fail("finite", f"finite u for {what}", f"{u[~np.isfinite(u)][0]!r}")
    lo = cost.u_min - TOL * np.maximum(1.0, np.abs(cost.u_min))
    hi = cost.u_max + TOL * np.maximum(1.0, np.abs(cost.u_max))
    out = (u < lo) | (u > hi)
    if np.any(out):
        idx = tuple(int(i) for i in np.argwhere(out)[0])
        j = idx[-1]
        raise _fail(
            "input box",
            f"u within [u_min, u_max] of the cost for {what} (u[..., {j}] in [{cost.u_min[j]:g}, {cost.u_max[j]:g}])",
            f"u{list(idx)} = {u[idx]!r}",
        )


def _check_batch(batch: F64, items: list[F64], what: str) -> None:
    one = np.stack(items)
    err = np.abs(batch - one) / np.maximum(1.0, np.abs(one))
    if err.max(initial=0.0) > TOL:
        i = int(np.unravel_index(int(np.argmax(err)), err.shape)[0])
        raise _fail(
            "batch",
            f"the batch ({what}) to give its items' inputs called one by one, to {TOL:g}",
            f"item {i}: {batch[i]!r} in the batch, {one[i]!r} alone",
        )


def _default_belief(cost: MPCCost, rng: np.random.Generator) -> Belief:
    """A belief over a random model near ``A = 0.9 I``, with a small covariance (``1e-4``)."""
    n, m = cost.n, cost.m
    A = 0.9 * np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = 0.5 * rng.standard_normal((n, m))
    p = n * (n + m)
    return Belief(vec(np.concatenate([A, B], axis=1)), 1e-4 * np.eye(p), n)


def _belief_batch(belief: Belief, rng: np.random.Generator) -> Belief:
    """``BATCH`` beliefs around ``belief``: means moved by ``1e-2``, covariances scaled by 0.1 .. 2."""
    theta = belief.theta + 1e-2 * rng.standard_normal((BATCH, belief.p))
    scale = np.array([1.0, 0.1, 2.0, 0.5])[:BATCH]
    return Belief(theta, scale[:, None, None] * belief.Sigma, belief.n)


def _item(belief: Belief, i: int) -> Belief:
    return Belief(belief.theta[i], belief.Sigma[i], belief.n)


def _expect_error(caller: _Caller, x: Any, belief: Any, error: type[Exception], what: str) -> None:
    try:
        caller.raw(x, belief, t=0, rng=_gen(caller.seed))
    except PolicyCheckError:
        raise
    except error:
        return
    except Exception as exc:
        raise _fail("bad input", f"{error.__name__} for {what}", _found(exc)) from exc
    raise _fail("bad input", f"{error.__name__} for {what}", "no error")


def check_policy(policy: Callable[..., Any], cost: MPCCost, *, belief: Belief | None = None, seed: int = 0) -> None:
    """Check that ``policy`` honours the :class:`~dualmpc.policies.base.Policy` protocol.

    Runs the checks of :data:`CHECKS` (module docstring) in order and stops at the first that
    fails. The states are ``B = 4`` draws of magnitude 0.1 to 30 (so that inputs reach the box),
    the beliefs a random model near ``A = 0.9 I`` with covariance ``1e-4 I`` unless ``belief`` is
    given; all of it, and every generator the policy is given, follows from ``seed``.

    Parameters
    ----------
    policy : Policy
        The policy, e.g. a built-in one or :func:`~dualmpc.policies.adapt.as_policy` of a function.
    cost : MPCCost
        Its cost: gives ``n``, ``m`` and the input box.
    belief : Belief, optional
        The belief to check at, of the cost's ``n`` and ``m``, with batch shape ``()`` (the belief
        batch is made around it) or ``(B,)`` (its items are the belief batch, the first the single
        belief).
    seed : int
        Seed of the states, the default belief and the generators (``>= 0``).

    Raises
    ------
    PolicyCheckError
        A check failed; the message names it, what it expected and what it found.
    InvalidTypeError, ShapeError, OutOfRangeError
        Bad arguments of ``check_policy`` itself.
    """
    cost = check_cost(cost)
    seed = v.integer("seed", seed, low=0)
    rng = _gen(seed, 0)
    if belief is None:
        belief = _default_belief(cost, rng)
    belief = check_belief(belief, cost)
    if belief.batch_shape == ():
        one, batch_belief = belief, _belief_batch(belief, rng)
    elif len(belief.batch_shape) == 1 and belief.batch_shape[0] >= 1:
        tb = np.broadcast_to(belief.theta, (*belief.batch_shape, belief.p))
        Sb = np.broadcast_to(belief.Sigma, (*belief.batch_shape, belief.p, belief.p))
        batch_belief = Belief(tb, Sb, belief.n)
        one = _item(batch_belief, 0)
    else:
        raise ShapeError(f"belief: expected batch shape () or (B,), found {belief.batch_shape}")
    if not callable(policy):
        raise _fail("callable", "a callable policy(x, belief, *, t, rng)", type(policy).__name__)
    n, m = cost.n, cost.m
    X = rng.standard_normal((BATCH, n)) * np.array([0.1, 1.0, 3.0, 30.0])[:BATCH, None]
    x = X[0].copy()
    call = _Caller(policy, seed)

    # plain call: returns, or (a randomised policy) refuses with an InvalidTypeError naming rng
    try:
        out = call.raw(x.copy(), one)
    except PolicyCheckError:
        raise
    except InvalidTypeError as exc:
        if "rng" not in str(exc):
            raise _fail("plain call", "policy(x, belief) to return (or to ask for rng)", _found(exc)) from exc
    except Exception as exc:
        raise _fail("plain call", "policy(x, belief) to return (or to ask for rng)", _found(exc)) from exc
    else:
        _check_inputs(_u_of(out), (m,), cost, "policy(x, belief)")

    u1 = call("keywords", x.copy(), one)
    call("keywords", x.copy(), one, t=LATER_STEP)
    _check_inputs(u1, (m,), cost, f"one state of shape ({n},)")
    uB = call("shape", X.copy(), one, key=(1,))
    _check_inputs(uB, (BATCH, m), cost, f"a batch of states of shape ({BATCH}, {n})")
    nb = batch_belief.batch_shape[0]
    XB = np.resize(X, (nb, n))
    try:
        uBB: F64 | None = _u_of(call.raw(XB.copy(), batch_belief, t=0, rng=_gen(seed, 2)))
    except PolicyCheckError:
        raise
    except DualMPCError:
        uBB = None  # no belief batches: their checks are skipped (module docstring)
    except Exception as exc:
        raise _fail("shape", f"policy(x, belief) to return for a belief batch of shape ({nb},)", _found(exc)) from exc
    if uBB is not None:
        _check_inputs(uBB, (nb, m), cost, f"a belief batch of shape ({nb},)")

    first = call("determinism", X.copy(), one, t=3, key=(3,))
    again = call("determinism", X.copy(), one, t=3, key=(3,))
    if not np.array_equal(first, again):
        raise _fail("determinism", "the same u for the same rng seed", f"{first!r}, then {again!r}")
    if getattr(policy, "randomized", None) is False:
        other = call("determinism", X.copy(), one, t=3, key=(4,))
        if not np.array_equal(first, other):
            raise _fail(
                "determinism",
                "the same u for any rng seed (the policy declares randomized = False)",
                f"{first!r}, then {other!r}",
            )

    _check_batch_items(call, uB, X, [one] * BATCH, key=(1,), what="states")
    if uBB is not None:
        _check_batch_items(call, uBB, XB, [_item(batch_belief, i) for i in range(nb)], key=(2,), what="beliefs")

    _expect_error(call, np.zeros(n + 1), one, ShapeError, f"x of shape ({n + 1},) with n = {n}")
    _expect_error(call, np.full(n, np.nan), one, NonFiniteError, "x holding NaN")
    _expect_error(call, x.copy(), one.theta, InvalidTypeError, "a belief that is not a Belief (its theta array)")
    wide = Belief(np.zeros(n * (n + m + 1)), np.eye(n * (n + m + 1)), n)
    _expect_error(call, x.copy(), wide, ShapeError, f"a belief with m = {m + 1} inputs (the cost has m = {m})")


def _check_batch_items(
    call: _Caller, u: F64, X: F64, beliefs: list[Belief], *, key: tuple[int, ...], what: str
) -> None:
    """``batch``: the items one by one, in order, drawing from one generator of the batch call's seed."""
    gen = _gen(call.seed, *key)
    items = []
    for x, b in zip(X, beliefs, strict=True):
        try:
            items.append(_u_of(call.raw(x.copy(), b, t=0, rng=gen)))
        except PolicyCheckError:
            raise
        except Exception as exc:
            raise _fail("batch", f"policy(x, belief) to return for item {len(items)}", _found(exc)) from exc
    _check_batch(u, items, what)
