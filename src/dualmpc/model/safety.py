"""Safety of a closed loop: how far its true states and inputs went beyond the state constraints (``D-SAFETY``).

The one definition of the per-step and per-episode safety metrics of a constrained study
(:class:`~dualmpc.policies.constraints.MPCConstraints` applied to the *true* closed loop, not to the
predictions of an MPC):

* :func:`constraint_labels` names each true-state constraint: ``"x_max[i]"`` / ``"x_min[i]"`` for the
  finite state bounds of state ``i`` and ``"stage[j]"`` for row ``j`` of ``C x + D u <= d``;
* :func:`violations` is the amount by which each of them is exceeded at each time: for a state bound
  ``x_t[i] - x_max[i]`` (or ``x_min[i] - x_t[i]``) at ``t = 1 .. T``, for a stage row
  ``C[j] x_t + D[j] u_t - d[j]`` at ``t = 0 .. T-1``, each clipped below at 0 (0 inside the bound);
  NaN where the constraint does not apply (state bounds at ``t = 0``, whose ``x_0`` no controller
  chose; stage rows at ``t = T``, which has no input) and where the trajectory is NaN;
* :func:`worst_violation` reduces them per time: the largest violation over the constraints (what
  the summary form keeps over episodes, and what the safety figure plots), and :func:`violating`
  flags the times at which it is positive;
* :func:`episode_safety` reduces them per episode: the number of violating times, the largest
  violation and the failure flag (any violation > 0).

The terminal set of the MPC problems constrains a prediction only, never the true closed loop, and
the input-rate limits are always satisfied by the applied inputs of the MPC methods; neither has a
metric here. Works on plain arrays, so the closed loop, the report and the tests share it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["constraint_labels", "episode_safety", "violating", "violations", "worst_violation"]

F64 = NDArray[np.float64]


def _bounds(bound: ArrayLike | None, n: int) -> F64 | None:
    return None if bound is None else np.broadcast_to(np.asarray(bound, dtype=float), (n,))


def constraint_labels(
    n: int,
    *,
    x_min: ArrayLike | None = None,
    x_max: ArrayLike | None = None,
    d: ArrayLike | None = None,
) -> list[str]:
    """The names of the true-state constraints, in the order of :func:`violations`' last axis.

    Per state ``i`` (in order): ``"x_max[i]"`` when ``x_max[i]`` is finite, then ``"x_min[i]"`` when
    ``x_min[i]`` is finite; then ``"stage[j]"`` for each row ``j`` of ``d``.

    Parameters
    ----------
    n : int
        State dimension.
    x_min, x_max : array_like, shape (n,) or scalar, optional
    d : array_like, shape (p,), optional
        The right-hand sides of the stage rows (only their number matters).
    """
    lo, hi = _bounds(x_min, n), _bounds(x_max, n)
    labels: list[str] = []
    for i in range(n):
        if hi is not None and np.isfinite(hi[i]):
            labels.append(f"x_max[{i}]")
        if lo is not None and np.isfinite(lo[i]):
            labels.append(f"x_min[{i}]")
    if d is not None:
        labels += [f"stage[{j}]" for j in range(np.asarray(d).shape[0])]
    return labels


def violations(
    x: ArrayLike,
    u: ArrayLike,
    *,
    x_min: ArrayLike | None = None,
    x_max: ArrayLike | None = None,
    C: ArrayLike | None = None,
    D: ArrayLike | None = None,
    d: ArrayLike | None = None,
) -> F64:
    """The violation of each true-state constraint at each time, shape (..., T + 1, r).

    Parameters
    ----------
    x : array_like, shape (..., T + 1, n)
        The true states ``x_0 .. x_T``.
    u : array_like, shape (..., T, m) or (..., T + 1, m)
        The applied inputs ``u_0 .. u_{T-1}`` (a last entry at ``t = T``, e.g. the NaN padding of a
        results file, is ignored).
    x_min, x_max : array_like, shape (n,) or scalar, optional
        State bounds (``+-inf`` entries bound nothing and have no column).
    C : array_like, shape (p, n), optional
    D : array_like, shape (p, m), optional
    d : array_like, shape (p,), optional
        Stage rows ``C x_t + D u_t <= d`` (a missing ``C`` or ``D`` is zero).

    Returns
    -------
    ndarray, shape (..., T + 1, r)
        Columns as :func:`constraint_labels`. State bounds: ``max(0, x_t[i] - x_max[i])`` and
        ``max(0, x_min[i] - x_t[i])`` for ``t = 1 .. T``, NaN at ``t = 0``. Stage rows:
        ``max(0, (x_t @ C.T + u_t @ D.T)[j] - d[j])`` for ``t = 0 .. T-1``, NaN at ``t = T``. NaN
        entries of ``x`` or ``u`` give NaN.
    """
    xa = np.asarray(x, dtype=float)
    ua = np.asarray(u, dtype=float)
    n, T1 = xa.shape[-1], xa.shape[-2]
    ua = ua[..., : T1 - 1, :]
    lo, hi = _bounds(x_min, n), _bounds(x_max, n)
    cols: list[F64] = []
    with np.errstate(invalid="ignore"):
        for i in range(n):
            for bound, sign in ((hi, 1.0), (lo, -1.0)):
                if bound is None or not np.isfinite(bound[i]):
                    continue
                col = np.maximum(sign * (xa[..., i] - bound[i]), 0.0)
                col[..., 0] = np.nan
                cols.append(col)
        if d is not None:
            da = np.asarray(d, dtype=float)
            p = da.shape[0]
            lhs = np.zeros((*xa.shape[:-2], T1 - 1, p))
            if C is not None:
                lhs = lhs + xa[..., :-1, :] @ np.asarray(C, dtype=float).T
            if D is not None:
                lhs = lhs + ua @ np.asarray(D, dtype=float).T
            stage = np.maximum(lhs - da, 0.0)
            pad = np.full((*stage.shape[:-2], 1, p), np.nan)
            stage = np.concatenate([stage, pad], axis=-2)
            cols += [stage[..., j] for j in range(p)]
    if not cols:
        return np.zeros((*xa.shape[:-1], 0))
    return np.stack(cols, axis=-1)


def episode_safety(violation: ArrayLike) -> dict[str, Any]:
    """Per-episode safety statistics of :func:`violations` (..., T + 1, r).

    Returns
    -------
    dict
        ``steps`` (...): the number of times ``t`` at which some constraint is violated (> 0);
        ``max`` (...): the largest violation over times and constraints (0 when none, NaN entries
        skipped; 0 for an episode without any finite entry); ``failure`` (...): 1.0 where
        ``max > 0``, else 0.0.
    """
    per_time = np.nan_to_num(worst_violation(violation), nan=-np.inf)  # (..., T + 1)
    with np.errstate(invalid="ignore"):
        steps = np.sum(per_time > 0.0, axis=-1).astype(float)
        vmax = np.maximum(np.max(per_time, axis=-1, initial=-np.inf), 0.0)
    return {"steps": steps, "max": vmax, "failure": (vmax > 0.0).astype(float)}


def worst_violation(violation: ArrayLike) -> F64:
    """The largest violation over the constraints at each time, shape (..., T + 1), of :func:`violations`.

    NaN where no constraint applies at that time (or every entry is NaN): ``t = 0`` without stage rows,
    the steps of a stopped episode.
    """
    v = np.asarray(violation, dtype=float)
    with np.errstate(invalid="ignore"):
        worst = np.max(np.where(np.isnan(v), -np.inf, v), axis=-1, initial=-np.inf)
    return np.where(np.isfinite(worst), worst, np.nan)


def violating(worst: ArrayLike) -> F64:
    """Whether some constraint is violated at each time: 1.0 where :func:`worst_violation` is positive.

    0.0 where it is 0, NaN where it is NaN; the mean over episodes is the share of episodes violating at
    each time.
    """
    w = np.asarray(worst, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.where(np.isnan(w), np.nan, (w > 0.0).astype(float))
