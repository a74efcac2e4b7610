"""Information totals: the exact information gain against its trace approximation, per episode.

The results Dataset logs per step the exact one-step information gain (eq. (12)) and the trace
approximation the dual cost is built on (eq. (16)); since ``log det(I + X) <= tr X`` the
approximation never underestimates. :func:`information_totals` gives the totals per method and
episode; :func:`dualmpc.plots.information.fig_information` draws them over time.
"""

from __future__ import annotations

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from dualmpc.exceptions import InvalidTypeError, ResultsError

__all__ = ["check_full_information", "cumulative", "information_totals", "per_step"]

F64 = NDArray[np.float64]

_NEEDED = ("info_gain", "info_gain_approx")


def check_full_information(ds: object, where: str) -> xr.Dataset:
    """Check that ``ds`` is a full-form results Dataset with both information-gain traces (``where`` names the caller)."""
    if not isinstance(ds, xr.Dataset):
        raise InvalidTypeError(f"{where}: ds: expected an xarray.Dataset of results, found {type(ds).__name__}")
    missing = [name for name in _NEEDED if name not in ds.variables]
    if missing:
        raise ResultsError(f"{where}: ds: expected the results variables {list(_NEEDED)}, found {missing} missing")
    checked = ds
    if "stat" in checked.dims:
        raise ResultsError(
            f"{where}: ds: expected the full results form (cumulative sums need every trace), found the summary form"
        )
    return checked


def per_step(ds: xr.Dataset, name: str) -> F64:
    """``ds[name]`` as (method, episode, time) floats."""
    return np.asarray(ds[name].transpose("method", "episode", "time").values, dtype=float)


def cumulative(a: F64) -> F64:
    """Cumulative sum over time of per-step values ``a`` (..., T+1) whose entry at ``t = T`` is NaN."""
    out = np.full_like(a, np.nan)
    out[..., :-1] = np.cumsum(a[..., :-1], axis=-1)
    return out


def information_totals(ds: xr.Dataset) -> xr.Dataset:
    """Total information of each episode: exact, trace approximation, their difference and ratio.

    Returns
    -------
    xarray.Dataset
        Variables over (method, episode): ``I_exact = sum_t info_gain_t = log det(Sigma_0) - log
        det(Sigma_T)``, ``I_approx = sum_t info_gain_approx_t``, ``I_error = I_approx - I_exact``
        (>= 0) and ``I_ratio = I_exact / I_approx`` (in (0, 1]); plus ``step_error_max``, the largest
        per-step error ``info_gain_approx_t - info_gain_t`` of the episode.
    """
    ds = check_full_information(ds, "information_totals")
    exact = per_step(ds, "info_gain")[..., :-1]
    approx = per_step(ds, "info_gain_approx")[..., :-1]
    tot_e, tot_a = exact.sum(axis=-1), approx.sum(axis=-1)
    dims = ("method", "episode")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = tot_e / tot_a
    data = {
        "I_exact": (dims, tot_e, {"description": "sum_t info_gain_t = log det Sigma_0 - log det Sigma_T"}),
        "I_approx": (dims, tot_a, {"description": "sum_t info_gain_approx_t (eq:approx_info_gain)"}),
        "I_error": (dims, tot_a - tot_e, {"description": "I_approx - I_exact (>= 0: log det(I + X) <= tr X)"}),
        "I_ratio": (dims, ratio, {"description": "I_exact / I_approx"}),
        "step_error_max": (
            dims,
            (approx - exact).max(axis=-1),
            {"description": "largest per-step error info_gain_approx_t - info_gain_t"},
        ),
    }
    return xr.Dataset(data, coords={"method": ds["method"].values, "episode": ds["episode"].values})
