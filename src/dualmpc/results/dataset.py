"""Building a study's ``xarray.Dataset`` (the full and the summary form) from the closed-loop arrays.

The names, dims and meanings of every variable come from :mod:`dualmpc.results.schema`. Dimensions:
``method`` (applied controller), ``episode``, ``time`` (``0..T``; per-step quantities hold NaN, or -1 for
integer codes, at ``t = T``), ``state``, ``input``, ``param`` and ``param_`` (the two axes of ``Sigma``),
and ``model`` for the post-learning evaluation. The Dataset's attributes hold the full configuration as
TOML (``config_toml``), the seed and its entropy, the package version and the schema version, so a file
alone says how it was made.
"""

from __future__ import annotations

import sys
from datetime import UTC, datetime
from typing import Any

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from dualmpc.results.schema import (
    QP_INT_DTYPES,
    QP_INT_STEPS,
    SCHEMA_VERSION,
    STATS,
    STEP_SCALARS,
    SUMMARY_VARIABLES,
    VARIABLES,
)

__all__ = ["build_dataset", "build_summary_dataset"]


def _pad(a: NDArray[Any], axis: int, fill: float) -> NDArray[Any]:
    """Append one entry of ``fill`` along ``axis`` (per-step arrays onto the T + 1 time axis)."""
    shape = list(a.shape)
    shape[axis] = 1
    return np.concatenate([a, np.full(shape, fill, dtype=a.dtype)], axis=axis)


def _provenance(ds: xr.Dataset) -> None:
    """Schema version, creation time and the Python and numpy versions, unless already set."""
    ds.attrs.setdefault("schema_version", SCHEMA_VERSION)
    ds.attrs.setdefault("created", datetime.now(UTC).isoformat(timespec="seconds"))
    ds.attrs.setdefault("python", sys.version.split()[0])
    ds.attrs.setdefault("numpy", np.__version__)


def build_dataset(
    *,
    learn: dict[str, NDArray[Any]],
    post: dict[str, NDArray[Any]] | None,
    noise: NDArray[np.float64],
    methods: list[str],
    models: list[str],
    n: int,
    m: int,
    Ts: float,
    attrs: dict[str, Any],
    post_E_par: NDArray[np.float64] | None = None,
    episode_stats: dict[str, NDArray[np.float64]] | None = None,
    constraint_labels: list[str] | None = None,
) -> xr.Dataset:
    """Assemble the Dataset of section 4 (the full form) from the closed-loop traces.

    ``constraint_labels``: the ``constraint`` coordinate of a constrained study, whose ``learn`` then
    holds ``violation``, ``slack_max`` and ``fallback`` (D-SAFETY); they are added, their per-episode
    statistics come with ``episode_stats`` (:func:`~dualmpc.results.episodes.episode_statistics`).
    """
    E = noise.shape[0]
    T = noise.shape[1]
    p = n * (n + m)
    data: dict[str, Any] = {}

    def put(name: str, arr: NDArray[Any]) -> None:
        var = VARIABLES[name]
        data[name] = xr.Variable(var.dims, arr, attrs=var.attrs())

    for name in ("x", "theta_hat", "Sigma", "tr_Sigma"):
        put(name, learn[name])
    for name in ("u", "u_ce", "u_dual", "u_dual_eps", "u_oracle"):
        put(name, _pad(learn[name], 2, np.nan))
    for name in (v for v in STEP_SCALARS if v != "E_par"):  # E_par: with its value at t = T, below
        put(name, _pad(learn[name], 2, np.nan))
    put("E_par", np.concatenate([learn["E_par"], learn["E_par_final"][..., None]], axis=2))
    put("J_reg", _pad(np.cumsum(learn["stage_cost"], axis=2), 2, np.nan))
    for name in QP_INT_STEPS:
        put(name, _pad(learn[name].astype(QP_INT_DTYPES[name]), 2, -1))
    put("sqp_status", _pad(learn["sqp_status"].astype(np.int8), 2, -1))
    put("sqp_iterations", _pad(learn["sqp_iterations"].astype(np.int32), 2, -1))
    put("sqp_residual", _pad(learn["sqp_residual"], 2, np.nan))
    put("w", _pad(noise, 1, np.nan))
    if "theta_true" in learn:
        put("theta_true", learn["theta_true"])
    coords: dict[str, Any] = {
        "method": methods,
        "episode": np.arange(E),
        "time": np.arange(T + 1),
        "t_seconds": ("time", Ts * np.arange(T + 1), {"long_name": "time", "units": "s"}),
        "state": [f"x{i + 1}" for i in range(n)],
        "input": [f"u{i + 1}" for i in range(m)],
        "param": [f"Theta[{i},{j}]" for j in range(n + m) for i in range(n)],
        "param_": [f"Theta[{i},{j}]" for j in range(n + m) for i in range(n)],
    }
    if post is not None:
        coords["model"] = models
        put("post_x", post["x"])
        put("post_u", _pad(post["u"], 2, np.nan))
        put("post_stage_cost", _pad(post["stage_cost"], 2, np.nan))
        put("post_J_reg", _pad(np.cumsum(post["stage_cost"], axis=2), 2, np.nan))
        if post_E_par is not None:
            put("post_E_par", post_E_par)
        put("ep_post_J_final", np.cumsum(post["stage_cost"], axis=2)[:, :, T - 1])
        put("post_diverged_step", post["diverged_step"].astype(np.int32))
    for name, arr in (episode_stats or {}).items():
        put(name, arr)
    if "violation" in learn:  # its per-episode statistics come with episode_stats
        assert constraint_labels is not None
        coords["constraint"] = list(constraint_labels)
        put("violation", learn["violation"])
        put("slack_max", _pad(learn["slack_max"], 2, np.nan))
        put("fallback", _pad(learn["fallback"].astype(np.int8), 2, -1))
    assert data["theta_hat"].shape[-1] == p
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update(attrs)
    _provenance(ds)
    return ds


def build_summary_dataset(
    *,
    stats: dict[str, NDArray[np.float64]],
    episode_stats: dict[str, NDArray[np.float64]],
    post_E_par: NDArray[np.float64] | None,
    post_J_final: NDArray[np.float64] | None,
    post_diverged_step: NDArray[np.int32] | None = None,
    methods: list[str],
    models: list[str],
    n: int,
    m: int,
    episodes: int,
    Ts: float,
    attrs: dict[str, Any],
) -> xr.Dataset:
    """Assemble the summary form: statistics over episodes per time plus per-episode claim statistics."""
    T = stats["S"].shape[-1]
    data: dict[str, Any] = {}
    for name, arr in stats.items():
        svar = SUMMARY_VARIABLES[name]
        if arr.shape[2] == T:  # per-step statistics: pad t = T with NaN
            pad = np.full((*arr.shape[:2], 1, *arr.shape[3:]), np.nan)
            arr = np.concatenate([arr, pad], axis=2)
        data[name] = xr.Variable(
            svar.dims, arr, attrs={"long_name": name, "description": svar.meaning + " (statistics over episodes)"}
        )
    for name, arr in episode_stats.items():
        var = VARIABLES[name]
        data[name] = xr.Variable(var.dims, arr, attrs=var.attrs())
    for name, value in (
        ("post_E_par", post_E_par),
        ("ep_post_J_final", post_J_final),
        ("post_diverged_step", post_diverged_step),
    ):
        if value is not None:
            data[name] = xr.Variable(VARIABLES[name].dims, value, attrs=VARIABLES[name].attrs())
    coords: dict[str, Any] = {
        "stat": list(STATS),
        "method": methods,
        "episode": np.arange(episodes),
        "time": np.arange(T + 1),
        "t_seconds": ("time", Ts * np.arange(T + 1), {"long_name": "time", "units": "s"}),
        "state": [f"x{i + 1}" for i in range(n)],
        "input": [f"u{i + 1}" for i in range(m)],
    }
    if "post_J_reg" in stats:
        coords["model"] = models
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update(attrs)
    _provenance(ds)
    ds.attrs["quantiles"] = "histogram estimates, 40 log bins per decade (relative error within one bin, ~6%)"
    return ds
