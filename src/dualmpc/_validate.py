"""Shared argument checks (shape, finiteness, symmetry, definiteness, ranges).

Each check raises one of the package exceptions with a message of the form
``"<name>: expected <what>, found <what>"``.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc.exceptions import (
    InvalidTypeError,
    NonFiniteError,
    NotPositiveDefiniteError,
    NotSymmetricError,
    OutOfRangeError,
    ShapeError,
)

SYM_RTOL = 1e-10
"""Relative tolerance of the symmetry check: ``max|M - M'| <= SYM_RTOL * max(1, max|M|)``."""


def as_float_array(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """Convert ``value`` to a float64 array, rejecting strings, objects and complex values."""
    if isinstance(value, (str, bytes)):
        raise InvalidTypeError(f"{name}: expected a real number or array, found {type(value).__name__}")
    try:
        arr = np.asarray(value)
    except Exception as exc:  # pragma: no cover - numpy raises many things
        raise InvalidTypeError(f"{name}: expected a real array, found {type(value).__name__}") from exc
    if arr.dtype == object or arr.dtype.kind in "USVMmc":
        raise InvalidTypeError(f"{name}: expected a real array, found dtype {arr.dtype}")
    if arr.dtype.kind == "b":
        raise InvalidTypeError(f"{name}: expected a real array, found dtype bool")
    return np.asarray(arr, dtype=np.float64)


def check_finite(name: str, arr: NDArray[np.float64]) -> None:
    """Raise :class:`NonFiniteError` if ``arr`` holds NaN or infinity."""
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))
        where = tuple(int(i) for i in bad[0]) if arr.ndim else ()
        raise NonFiniteError(
            f"{name}: expected finite values, found {arr[where] if arr.ndim else arr!r} at index {where}"
        )


def array(
    name: str,
    value: ArrayLike,
    trailing: Sequence[int | None] = (),
    *,
    batch: bool = True,
    finite: bool = True,
) -> NDArray[np.float64]:
    """Validate and return a float array whose trailing dimensions are ``trailing``.

    Parameters
    ----------
    name
        Argument name used in error messages.
    value
        The user's value.
    trailing
        Required trailing shape; ``None`` entries match any length.
    batch
        Whether leading batch dimensions are allowed.
    finite
        Whether to reject NaN/Inf.
    """
    arr = as_float_array(name, value)
    k = len(trailing)
    shape_ok = arr.ndim >= k if batch else arr.ndim == k
    if shape_ok:
        tail = arr.shape[arr.ndim - k :] if k else ()
        shape_ok = all(t is None or t == s for t, s in zip(trailing, tail, strict=True))
    if not shape_ok:
        want = "(" + ", ".join("*" if t is None else str(t) for t in trailing) + ("," if k == 1 else "") + ")"
        prefix = "(..., " + want[1:] if batch and k else want
        if batch and not k:
            prefix = "any shape"
        raise ShapeError(f"{name}: expected shape {prefix}, found {arr.shape}")
    if finite:
        check_finite(name, arr)
    return arr


def scalar(
    name: str,
    value: object,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    finite: bool = True,
) -> float:
    """Validate a real scalar within ``[low, high]`` (ends open if asked) and return it as float.

    With ``finite=False`` +-inf pass (to the range check); NaN never does.
    """
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, np.floating, np.integer)):
        if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "fiu":
            value = float(value)
        else:
            raise InvalidTypeError(f"{name}: expected a real number, found {type(value).__name__} {value!r}")
    v = float(value)
    if np.isnan(v) or (finite and not np.isfinite(v)):
        raise NonFiniteError(f"{name}: expected a {'finite ' if finite else ''}number, found {v}")
    if low is not None and (v < low or (low_open and v == low)):
        op = ">" if low_open else ">="
        raise OutOfRangeError(f"{name}: expected a value {op} {low:g}, found {v:g}")
    if high is not None and (v > high or (high_open and v == high)):
        op = "<" if high_open else "<="
        raise OutOfRangeError(f"{name}: expected a value {op} {high:g}, found {v:g}")
    return v


def integer(name: str, value: object, *, low: int | None = None, high: int | None = None) -> int:
    """Validate an integer (not bool) within ``[low, high]`` and return it."""
    if isinstance(value, bool) or not isinstance(value, (numbers.Integral, np.integer)):
        raise InvalidTypeError(f"{name}: expected an integer, found {type(value).__name__} {value!r}")
    v = int(value)
    if low is not None and v < low:
        raise OutOfRangeError(f"{name}: expected an integer >= {low}, found {v}")
    if high is not None and v > high:
        raise OutOfRangeError(f"{name}: expected an integer <= {high}, found {v}")
    return v


def batch_shape(**batches: tuple[int, ...]) -> tuple[int, ...]:
    """The broadcast of the leading (batch) shapes of several arguments, named by keyword.

    Raises
    ------
    ShapeError
        Naming every argument with its batch shape, when they do not broadcast (numpy's own error
        would come from deep inside the computation and name none of them).
    """
    try:
        return np.broadcast_shapes(*batches.values())
    except ValueError:
        names = ", ".join(batches)
        found = ", ".join(f"{k} {tuple(s)}" for k, s in batches.items())
        raise ShapeError(f"{names}: expected batch shapes that broadcast together, found {found}") from None


def symmetric(name: str, arr: NDArray[np.float64]) -> NDArray[np.float64]:
    """Check that the trailing square matrices of ``arr`` are symmetric; return them symmetrised."""
    if arr.ndim < 2 or arr.shape[-1] != arr.shape[-2]:
        raise ShapeError(f"{name}: expected a square matrix (..., k, k), found shape {arr.shape}")
    asym = np.max(np.abs(arr - np.swapaxes(arr, -1, -2)), initial=0.0)
    size = max(1.0, float(np.max(np.abs(arr), initial=0.0)))
    if asym > SYM_RTOL * size:
        raise NotSymmetricError(
            f"{name}: expected a symmetric matrix (max|M - M'| <= {SYM_RTOL:g} * max(1, max|M|)), "
            f"found max|M - M'| = {asym:.3g}"
        )
    return 0.5 * (arr + np.swapaxes(arr, -1, -2))


def positive_definite(name: str, arr: NDArray[np.float64], *, semi: bool = False) -> NDArray[np.float64]:
    """Check symmetry and (semi-)definiteness of the trailing matrices; return them symmetrised."""
    sym = symmetric(name, arr)
    if sym.shape[-1] == 0:
        return sym
    lam = np.linalg.eigvalsh(sym)
    lmin = float(np.min(lam))
    scale = max(1.0, float(np.max(np.abs(lam))))
    bad = lmin < -1e-12 * scale if semi else lmin <= 0.0
    if bad:
        kind = "positive semidefinite" if semi else "positive definite"
        raise NotPositiveDefiniteError(f"{name}: expected a {kind} matrix, found smallest eigenvalue {lmin:.6g}")
    return sym
