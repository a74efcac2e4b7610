"""Any callable as a policy: :func:`as_policy` passes the built-in policies through and wraps the rest."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError, ShapeError
from dualmpc.policies.base import FunctionPolicy, Policy
from dualmpc.policies.exploration import ExcitedCEPolicy, ThompsonPolicy
from dualmpc.policies.horizon import HorizonDualPolicy
from dualmpc.policies.mpc import CEPolicy, DualPolicy, OraclePolicy

__all__ = ["BUILTIN_POLICIES", "as_policy"]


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
