"""The Bayes-optimal policy against CE and dual MPC (decision D-BAYES-OPTIMAL): where optimal probing happens.

Draws :func:`dualmpc.analysis.yardstick.policy_curves` (no computation here): one panel per gain variance,
the first input of each controller over the state. Written atomically, as the paper's figures.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import xarray as xr
from matplotlib.figure import Figure

from dualmpc.plots.paper import _color, _grid, _new_figure, _output_target, write_figure

__all__ = ["BAYES_FIGURE", "fig_bayes_policy", "save_bayes_figure"]

BAYES_FIGURE = "fig_bayes_policy"
"""File stem written by :func:`save_bayes_figure`."""

_LABELS = {"bayes_optimal": "Bayes-optimal (DP)", "ce": "CE-MPC", "dual": "dual MPC"}


def fig_bayes_policy(curves: xr.Dataset) -> Figure:
    """The controllers' first inputs over the state, one panel per gain variance ``s2`` (``policy_curves``)."""
    s2s = curves["s2"].values
    fig = _new_figure(1, len(s2s))
    names = [str(c) for c in curves["controller"].values]
    for ax, s2 in zip(_grid(fig, len(s2s), len(s2s)), s2s, strict=True):
        for name in names:
            style = "-" if name == "bayes_optimal" else "--"
            u = curves["u"].sel(controller=name, s2=s2).values
            ax.plot(curves["x"].values, u, style, color=_color(name, names), label=_LABELS.get(name, name), lw=1.6)
        ax.axhline(0.0, color="0.7", lw=0.6)
        ax.set_title(f"gain b ~ N({curves.attrs['mu']:.3g}, {s2:.3g})")
        ax.set_xlabel("state x")
        ax.set_ylabel(f"input u at t = {curves.attrs['t']}")
        ax.grid(alpha=0.3)
    fig.axes[0].legend(loc="best", fontsize="small")
    fig.suptitle(f"Bayes-optimal probing against CE and dual MPC (alpha = {curves.attrs['alpha']:g})")
    return fig


def save_bayes_figure(
    curves: xr.Dataset, out_dir: str | Path, *, formats: Sequence[str] = ("png", "pdf")
) -> list[Path]:
    """Write :func:`fig_bayes_policy` as ``fig_bayes_policy.<fmt>`` into ``out_dir``, atomically, per format."""
    folder, fmts = _output_target(out_dir, formats)
    return write_figure(fig_bayes_policy(curves), folder, BAYES_FIGURE, fmts)
