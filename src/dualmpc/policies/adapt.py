"""Any callable as a policy: :func:`as_policy` passes the built-in policies through and wraps the rest.

:func:`takes_u_prev` says which policies are given the previous applied input ``u_prev`` (the
``u_{-1}`` of input-rate limits) by a closed loop such as :func:`~dualmpc.study.evaluate.evaluate_policy`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError, ShapeError
from dualmpc.policies.base import PREV_INPUT_KEYWORD, FunctionPolicy, Policy, names_keyword
from dualmpc.policies.exploration import ExcitedCEPolicy, ThompsonPolicy
from dualmpc.policies.horizon import HorizonDualPolicy
from dualmpc.policies.mpc import CEPolicy, DualPolicy, OraclePolicy

__all__ = ["BUILTIN_POLICIES", "as_policy", "takes_u_prev"]


BUILTIN_POLICIES: tuple[type, ...] = (
    CEPolicy,
    DualPolicy,
    OraclePolicy,
    ExcitedCEPolicy,
    ThompsonPolicy,
    HorizonDualPolicy,
)
"""The built-in policy classes: :func:`as_policy` passes them through."""


def as_policy(fn: Callable[..., Any] | Policy, *, m: int) -> Policy:
    """Make any callable ``(x, belief) -> u`` a :class:`Policy`.

    Parameters
    ----------
    fn : callable or Policy
        A built-in policy or a :class:`FunctionPolicy` passes through unchanged; anything else
        callable is wrapped in a :class:`FunctionPolicy`.
    m : int
        Input dimension.

    Raises
    ------
    InvalidTypeError
        ``fn`` is not callable.
    ShapeError
        A built-in policy whose cost has another input dimension than ``m``.
    """
    m = v.integer("m", m, low=1)
    if isinstance(fn, BUILTIN_POLICIES):
        cost = fn.cost  # type: ignore[union-attr]
        if cost.m != m:
            raise ShapeError(
                f"fn: expected a policy with m = {m} inputs, found a {type(fn).__name__} with m = {cost.m}"
            )
        return fn
    if isinstance(fn, FunctionPolicy):
        return fn
    if not callable(fn):
        raise InvalidTypeError(f"fn: expected a callable (x, belief) -> u, found {type(fn).__name__}")
    return FunctionPolicy(fn=fn, m=m)


def takes_u_prev(policy: Policy) -> bool:
    """Whether a closed loop should call ``policy`` with ``u_prev=`` (the input it applied at the previous step).

    Like ``t=`` and ``rng=`` (:func:`as_policy`), ``u_prev=`` is passed only where it is accepted: a
    built-in policy whose call names it (CE, dual, oracle, excited CE, Thompson; not
    :class:`~dualmpc.policies.horizon.HorizonDualPolicy`), or a :class:`FunctionPolicy` whose wrapped
    callable names a ``u_prev`` parameter (``**kwargs`` alone does not count).

    Parameters
    ----------
    policy : Policy
        A policy as returned by :func:`as_policy`.

    Returns
    -------
    bool
    """
    if isinstance(policy, FunctionPolicy):
        return policy.takes_u_prev
    return names_keyword(policy, PREV_INPUT_KEYWORD)
