"""Figures of a constrained study's safety (D-SAFETY): the true states against their bounds, the violations over time.

Written by ``dualmpc paper`` (:func:`dualmpc.plots.paper.save_figures`) when the results hold the safety
records (a study with a ``[constraints]`` section):

* :func:`fig_safety_states`: one row per applied method, one column per state; every episode's true
  state trajectory (up to :data:`~dualmpc.plots.paper.MAX_DRAWN`), the state bounds dashed;
* :func:`fig_violations`: per applied method, (a) the largest violation over the constraints at each
  time, mean over episodes with the largest over episodes, and (b) the share of episodes that violate
  some constraint at each time.
"""

from __future__ import annotations

import tomllib
import warnings

import numpy as np
import xarray as xr
from matplotlib.figure import Figure

from dualmpc.plots.paper import (
    _METHOD_LABELS,
    MAX_DRAWN,
    _check_dataset,
    _color,
    _figure_legend,
    _finish,
    _grid,
    _names,
    _new_figure,
    _time_axis,
)

__all__ = ["SAFETY_FIGURES", "fig_safety_states", "fig_violations"]

SAFETY_FIGURES = ("fig_safety_states", "fig_violations")
"""The figures of this module, in the order ``save_figures`` writes them."""


def _state_bounds(ds: xr.Dataset, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(x_min, x_max)`` (each (n,), +-inf where unbounded) from the configuration stored in the Dataset."""
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    text = ds.attrs.get("config_toml")
    if isinstance(text, str):
        try:
            cons = tomllib.loads(text).get("constraints", {})
        except tomllib.TOMLDecodeError:
            cons = {}
        if "x_min" in cons:
            lo = np.broadcast_to(np.asarray(cons["x_min"], dtype=float), (n,))
        if "x_max" in cons:
            hi = np.broadcast_to(np.asarray(cons["x_max"], dtype=float), (n,))
    return lo, hi


def fig_safety_states(ds: xr.Dataset) -> Figure:
    """The true state trajectories of every applied method against the state bounds.

    One row per applied method, one column per state; each episode's trajectory (the first
    :data:`~dualmpc.plots.paper.MAX_DRAWN`) as a thin line, the bounds ``x_min``, ``x_max`` of the
    study's ``[constraints]`` dashed, the region beyond them shaded.

    Parameters
    ----------
    ds : xarray.Dataset
        A full-form results Dataset of a constrained study.

    Returns
    -------
    matplotlib.figure.Figure
    """
    _check_dataset(ds, ("x", "violation"), "fig_safety_states")
    t, tlabel = _time_axis(ds)
    methods = _names(ds, "method")
    states = _names(ds, "state")
    n = len(states)
    lo, hi = _state_bounds(ds, n)
    x = np.asarray(ds["x"].transpose("method", "episode", "time", "state").values, dtype=float)
    E = min(ds.sizes["episode"], MAX_DRAWN)
    fig = _new_figure(len(methods), n, width=4.6 * n, height=2.6 * len(methods) + 0.6)
    axes = _grid(fig, len(methods) * n, n)
    for i, mth in enumerate(methods):
        color = _color(mth, methods)
        for j, name in enumerate(states):
            ax = axes[i * n + j]
            for e in range(E):
                ax.plot(t, x[i, e, :, j], color=color, lw=0.7, alpha=0.45)
            for bound, side in ((hi[j], 1.0), (lo[j], -1.0)):
                if np.isfinite(bound):
                    ax.axhline(bound, color="tab:red", ls="--", lw=1.0)
                    top = max(float(np.nanmax(np.abs(x[:, :, :, j]))), abs(float(bound))) * 1.05 * side
                    ax.axhspan(bound, top, color="tab:red", alpha=0.06, lw=0)
            _finish(
                ax,
                title=f"{_METHOD_LABELS.get(mth, mth)}: state {name}",
                xlabel=tlabel,
                ylabel=f"${name[0]}_{{{name[1:]}}}$ [-]",
            )
    fig.suptitle(f"True states against the state bounds (dashed), {E} episode{'s' * (E != 1)} per method")
    return fig


def fig_violations(ds: xr.Dataset) -> Figure:
    """The violation of the state constraints over time, per applied method.

    (a) The largest violation over the constraints at each time: mean over episodes (line) and the
    largest over episodes (dotted). (b) The share of episodes violating some constraint at each time.

    Parameters
    ----------
    ds : xarray.Dataset
        A full-form results Dataset of a constrained study.

    Returns
    -------
    matplotlib.figure.Figure
    """
    _check_dataset(ds, ("violation",), "fig_violations")
    t, tlabel = _time_axis(ds)
    methods = _names(ds, "method")
    v = np.asarray(ds["violation"].transpose("method", "episode", "time", "constraint").values, dtype=float)
    with np.errstate(invalid="ignore"):
        per_time = np.max(np.where(np.isnan(v), -np.inf, v), axis=-1, initial=-np.inf)  # (M, E, T + 1)
    defined = np.isfinite(per_time)
    per_time = np.where(defined, per_time, np.nan)
    fig = _new_figure(1, 2, width=2 * 5.6, height=3.9)
    ax_a, ax_b = _grid(fig, 2, 2)
    for i, mth in enumerate(methods):
        color = _color(mth, methods)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN time (t = 0 without stage rows)
            mean = np.nanmean(per_time[i], axis=0)
            worst = np.nanmax(per_time[i], axis=0)
            share = np.nanmean(np.where(defined[i], per_time[i] > 0.0, np.nan), axis=0)
        ax_a.plot(t, mean, color=color, lw=1.6)
        ax_a.plot(t, worst, color=color, lw=0.9, ls=":")
        ax_b.plot(t, share, color=color, lw=1.6)
    _finish(
        ax_a,
        title="(a) largest violation over the constraints",
        xlabel=tlabel,
        ylabel="violation [-] (mean; dotted: max over episodes)",
    )
    _finish(ax_b, title="(b) share of episodes violating", xlabel=tlabel, ylabel="share [-]")
    ax_b.set_ylim(-0.02, 1.02)
    E = ds.sizes["episode"]
    fig.suptitle(f"Violation of the state constraints by the true closed loop, {E} episode{'s' * (E != 1)}")
    _figure_legend(fig, methods, {m: _METHOD_LABELS.get(m, m) for m in methods})
    return fig
