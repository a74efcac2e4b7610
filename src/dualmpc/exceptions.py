"""Exception classes of :mod:`dualmpc`.

Every error raised for bad user input is a :class:`DualMPCError` that also
subclasses the matching builtin (:class:`ValueError` or :class:`TypeError`), so
``except ValueError`` keeps working for callers who do not know the package.
Messages name the argument, what was expected and what was found.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DualMPCError",
    "InfeasibleError",
    "InvalidTypeError",
    "NonConvexError",
    "NonFiniteError",
    "NotPositiveDefiniteError",
    "NotSymmetricError",
    "OutOfRangeError",
    "PolicyCheckError",
    "ProblemTooLargeError",
    "ResultsError",
    "ShapeError",
    "SweepConfigChangedError",
    "SweepError",
    "SweepIncompleteError",
    "SweepVersionChangedError",
    "Terminated",
    "UncertifiedSolutionError",
    "UnknownKeywordError",
]


class DualMPCError(Exception):
    """Base class of every exception raised by :mod:`dualmpc`."""


class ShapeError(DualMPCError, ValueError):
    """An array argument has the wrong shape or number of dimensions."""


class NonFiniteError(DualMPCError, ValueError):
    """An argument contains NaN or infinity."""


class NotSymmetricError(DualMPCError, ValueError):
    """A matrix that must be symmetric is not (to a relative tolerance)."""


class NotPositiveDefiniteError(DualMPCError, ValueError):
    """A matrix that must be positive definite is not."""


class OutOfRangeError(DualMPCError, ValueError):
    """A scalar or array argument lies outside its admissible range."""


class InvalidTypeError(DualMPCError, TypeError):
    """An argument has the wrong type (e.g. a string where a number is expected)."""


class UnknownKeywordError(DualMPCError, TypeError):
    """A keyword (or configuration key) that the callee does not know."""


class ConfigError(DualMPCError, ValueError):
    """A configuration file or mapping is malformed."""


class NonConvexError(DualMPCError, ValueError):
    """A QP is not convex and the caller asked for an error in that case."""


class ProblemTooLargeError(DualMPCError, ValueError):
    """A non-convex QP is too large for the exact global (face enumeration) path."""


class InfeasibleError(DualMPCError, ValueError):
    """A hard-constrained problem has no feasible point and the caller asked for an error in that case."""


class UncertifiedSolutionError(DualMPCError, ArithmeticError):
    """A QP solution could not be certified by its KKT residuals.

    Raised instead of handing back an answer whose optimality is not shown.
    """


class PolicyCheckError(DualMPCError, ValueError):
    """A policy does not honour the :class:`~dualmpc.policies.base.Policy` protocol.

    Raised by :func:`~dualmpc.policies.check.check_policy`; the message names the check that failed,
    what it expected and what it found.
    """


class ResultsError(DualMPCError, ValueError):
    """A results file is missing, unreadable or not a dualmpc results file."""


class SweepError(DualMPCError, ValueError):
    """A sweep cannot run or be collected (a failed unit, a locked or foreign output folder)."""


class SweepConfigChangedError(SweepError):
    """The output folder holds a sweep of another configuration; the message lists what changed."""


class SweepVersionChangedError(SweepError):
    """The output folder's units were computed by other versions of dualmpc, numpy, numba or Python.

    Resuming would mix units of different code; ``dualmpc sweep --allow-version-change`` (or
    ``run_sweep(..., allow_version_change=True)``) accepts it, and the manifest records it.
    """


class SweepIncompleteError(SweepError):
    """Units are missing and a partial result was not asked for."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised by the ``dualmpc`` command's handler (exit code 143).

    A subclass of :class:`KeyboardInterrupt`, so that every clean-up that runs on Ctrl-C (stopping
    worker pools and threads, removing temporary files) runs on SIGTERM too.
    """
