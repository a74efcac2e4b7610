"""Diverging episodes (decision D-DIVERGENCE): detected, stopped, flagged, and their later outputs blanked.

An episode diverges at the first time ``t`` whose state has an entry that is not finite or has
``|x_t[i]| > divergence_bound``. It is stopped there: ``x_t`` and the belief at ``t`` are kept (the
evidence), every output of the steps ``t .. T-1`` and every state and belief after ``t`` is NaN (integer
codes -1), and its final model is NaN, so its post-learning episodes are not run
(:data:`dualmpc._codes.DIVERGED_NOT_RUN`). Its step is recorded in ``diverged_step`` (-1: did not
diverge). The other episodes are untouched: every episode is computed on its own.

Both backends stop at the same step and blank the same entries; the numpy path keeps the batch
stepping together by giving stopped episodes harmless placeholder values (``x0`` and the prior)
whose outputs are then blanked here.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dualmpc._codes import DIVERGED_NOT_RUN
from dualmpc.results.schema import QP_INT_STEPS

__all__ = ["beyond_bound", "blank_learning", "blank_post_learning", "breakdown_hint"]

F64 = NDArray[np.float64]

_STATE_TIMES = ("x", "tr_Sigma", "theta_hat", "Sigma")
"""Learning outputs over the times ``0 .. T``: kept up to and including the step of divergence."""
_INT_STEPS = (*QP_INT_STEPS, "sqp_iterations", "sqp_status", "fallback")
"""Per-step integer codes: -1 from the step of divergence on."""
_FINAL = ("E_par_final", "theta_final")


def beyond_bound(x: F64, bound: float) -> NDArray[np.bool_]:
    """Whether each state of ``x`` (..., n) has an entry beyond ``bound`` in magnitude or not finite."""
    a = np.abs(x)
    return ~np.all(a <= bound, axis=-1) | ~np.all(np.isfinite(x), axis=-1)


def breakdown_hint(x: F64) -> str:
    """The end of an arithmetic failure's message: the largest state ``x`` holds, and the key that stops it earlier."""
    with np.errstate(invalid="ignore"):
        big = float(np.nanmax(np.abs(x), initial=0.0)) if np.size(x) else 0.0
    return (
        f" (the episodes had reached max |x_t[i]| = {big:.3g}; if they diverge, a lower "
        "study.divergence_bound stops them before the arithmetic breaks down)"
    )


def _blank(out: dict[str, Any], div: NDArray[Any], state_keys: tuple[str, ...], final: bool) -> None:
    stopped = div >= 0
    if not np.any(stopped):
        return
    first = np.where(stopped, div.astype(np.int64), np.iinfo(np.int64).max)[..., None]  # (.., E, 1), int64
    for key, arr in out.items():
        if key in _FINAL:
            if final:
                arr[stopped] = np.nan
            continue
        if not isinstance(arr, np.ndarray) or arr.ndim < div.ndim + 1 or arr.shape[: div.ndim] != div.shape:
            continue
        t = np.arange(arr.shape[div.ndim])
        later = t > first if key in state_keys else t >= first  # (.., E, time)
        arr[later] = -1 if key in _INT_STEPS else np.nan


def blank_learning(out: dict[str, Any], div: NDArray[Any]) -> None:
    """Blank, in place, the learning outputs of the episodes that diverged (``div`` (M, E), -1 for none)."""
    _blank(out, div, _STATE_TIMES, final=True)


def blank_post_learning(out: dict[str, Any], div: NDArray[Any]) -> None:
    """Blank, in place, the post-learning outputs (``x``, ``u``, ``stage_cost``) of stopped episodes.

    ``div`` (K, E): the step of divergence, -1 for none, or :data:`DIVERGED_NOT_RUN` for an episode
    that was not run (its model is not finite), whose every entry is blanked.
    """
    _blank(out, np.where(div == DIVERGED_NOT_RUN, 0, div), ("x",), final=False)
    if np.any(div == DIVERGED_NOT_RUN):
        out["x"][div == DIVERGED_NOT_RUN] = np.nan
