"""Exact information gain and its trace approximation (beyond the paper: how good is eq:approx_info_gain?).

The results Dataset logs, per step, the exact one-step information gain (eq:exact_info_gain)

    info_gain_t = log det(Sigma_{t+1}^{-1}) - log det(Sigma_t^{-1}) = log det(N_t / sigma_w^2)

(computed by the determinant lemma from the ``n x n`` innovation matrix ``N_t`` of eq:S) and the
first-order approximation the dual MPC's stage cost is built on (eq:approx_info_gain)

    info_gain_approx_t = tr(Sigma_t (z_t z_t' kron I_n)) / sigma_w^2 = z_t' W(Sigma_t) z_t.

``X = Sigma_t (z_t z_t' kron I_n) / sigma_w^2`` has real eigenvalues ``lambda_i >= 0`` (it is similar
to a positive semidefinite matrix), and ``log(1 + lambda) <= lambda``, so
``log det(I + X) <= tr X``: the approximation never underestimates, and its error
``info_gain_approx - info_gain = sum_i (lambda_i - log(1 + lambda_i)) >= 0`` is small only while
``lambda_i << 1``, i.e. while a step adds little information compared with what is already known.
With the paper's ``Sigma_0 = I`` and ``sigma_w^2 = 5e-4`` the first steps have ``lambda`` in the
thousands and the approximation overstates the information by orders of magnitude.

:func:`fig_information` draws the cumulative exact information ``sum_{i<=t} info_gain_i =
log det(Sigma_0) - log det(Sigma_{t+1})`` and the cumulative trace approximation per applied
method, the per-step approximation error and the per-step ratio exact / approximation;
:func:`dualmpc.analysis.information.information_totals` gives the totals per method and episode; :func:`save_information_figure`
writes the figure atomically (as :func:`dualmpc.plots.paper.save_figures`, whose helpers it reuses).
Full-form Datasets only (cumulative sums need every trace).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import xarray as xr
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from numpy.typing import NDArray

from dualmpc.analysis.information import check_full_information, cumulative, per_step
from dualmpc.plots.paper import (
    _BAND_ALPHA,
    _METHOD_LABELS,
    _color,
    _episode_stats,
    _figure_legend,
    _finish,
    _grid,
    _log_floor,
    _names,
    _new_figure,
    _output_target,
    _time_axis,
    _time_series,
    _valid_steps,
    write_figure,
)

__all__ = ["INFORMATION_FIGURE", "fig_information", "save_information_figure"]

F64 = NDArray[np.float64]

INFORMATION_FIGURE = "fig_information"
"""File stem written by :func:`save_information_figure`."""


def _band_line(
    ax: Axes, t: F64, a: F64, *, color: str, ls: str | tuple[int, tuple[int, int]], floor: float | None
) -> None:
    """Mean over episodes (line) and one std (band) of ``a: (E, T+1)``, clipped at ``floor`` on a log axis."""
    keep = _valid_steps(a)
    s = _episode_stats(a[:, keep])
    mean, lo, hi = s["mean"], s["mean"] - s["std"], s["mean"] + s["std"]
    if floor is not None:
        mean, lo, hi = np.maximum(mean, floor), np.maximum(lo, floor), np.maximum(hi, floor)
    ax.fill_between(t[keep], lo, hi, color=color, alpha=_BAND_ALPHA, lw=0)
    ax.plot(t[keep], mean, color=color, ls=ls, lw=1.6)


def fig_information(ds: xr.Dataset) -> Figure:
    """Exact information gain vs its trace approximation over time, per applied method.

    Three panels, each the mean over episodes (line) and one standard deviation (band):

    (a) cumulative information ``sum_{i<=t} info_gain_i`` (exact, eq:exact_info_gain; solid) and
        ``sum_{i<=t} info_gain_approx_i`` (trace approximation, eq:approx_info_gain; dashed), log y;
    (b) the per-step approximation error ``info_gain_approx_t - info_gain_t`` (>= 0), log y;
    (c) the per-step ratio ``info_gain_t / info_gain_approx_t`` in (0, 1] (1: the approximation is exact), log y.

    Parameters
    ----------
    ds : xarray.Dataset
        A full-form results Dataset.

    Returns
    -------
    matplotlib.figure.Figure
    """
    ds = check_full_information(ds, "fig_information")
    t, tlabel = _time_axis(ds)
    methods = _names(ds, "method")
    labels = {m: _METHOD_LABELS.get(m, m) for m in methods}
    exact = per_step(ds, "info_gain")
    approx = per_step(ds, "info_gain_approx")
    cum_e, cum_a = cumulative(exact), cumulative(approx)
    fig = _new_figure(1, 3, width=3 * 5.0, height=4.3)
    axes = _grid(fig, 3, 3)

    ax = axes[0]
    means = [_episode_stats(c[i][:, _valid_steps(c[i])])["mean"] for c in (cum_e, cum_a) for i in range(len(methods))]
    floor = _log_floor(means)
    for i, mth in enumerate(methods):
        color = _color(mth, methods)
        _band_line(ax, t, cum_e[i], color=color, ls="-", floor=floor)
        _band_line(ax, t, cum_a[i], color=color, ls=(0, (5, 2)), floor=floor)
    if floor is not None:
        ax.set_yscale("log")
    _finish(
        ax,
        title="(a) cumulative information (solid: exact, dashed: trace approx.)",
        xlabel=tlabel,
        ylabel=r"$\sum_{i\leq t}\Delta\mathcal{I}_i$ [nats]",
    )
    ax = axes[1]
    err = approx - exact
    note = _time_series(ax, t, {m: err[i] for i, m in enumerate(methods)}, labels=labels, order=methods, log=True)
    _finish(
        ax,
        title=r"(b) per-step error $z_t^\top W z_t-\Delta\mathcal{I}_t\ \geq 0$",
        xlabel=tlabel,
        ylabel="approx. - exact [nats]",
        note=note,
    )
    ax = axes[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = exact / approx
    note = _time_series(ax, t, {m: ratio[i] for i, m in enumerate(methods)}, labels=labels, order=methods, log=True)
    ax.axhline(1.0, color="0.4", lw=0.9, ls="--")
    _finish(
        ax,
        title=r"(c) per-step ratio $\Delta\mathcal{I}_t / z_t^\top W z_t$ (dashed: 1)",
        xlabel=tlabel,
        ylabel="exact / approx. [-]",
        note=note,
    )
    E = ds.sizes["episode"]
    fig.suptitle(
        "Information gain: exact log det (eq:exact_info_gain) vs trace approximation (eq:approx_info_gain); "
        f"mean \u00b1 1 std over {E} episode{'s' * (E != 1)}"
    )
    styles = [
        Line2D([], [], color="0.3", ls="-", lw=1.6, label="exact"),
        Line2D([], [], color="0.3", ls=(0, (5, 2)), lw=1.6, label="trace approximation"),
    ]
    _figure_legend(fig, methods, labels, extra=styles)
    return fig


def save_information_figure(
    ds: xr.Dataset, out_dir: str | Path, *, formats: Sequence[str] = ("png", "pdf")
) -> list[Path]:
    """Write :func:`fig_information` as ``fig_information.<fmt>`` into ``out_dir``, atomically, per format.

    Each file goes to a temporary file in the same folder and is then renamed (no partial file on
    interruption), without creation dates (the same Dataset gives byte-identical files).

    Returns
    -------
    list of Path
        The written files, in the order of ``formats``.

    Raises
    ------
    InvalidTypeError, OutOfRangeError, ConfigError, ResultsError
        As :func:`dualmpc.plots.paper.save_figures`; ``ResultsError`` also for a summary-form Dataset.
    """
    ds = check_full_information(ds, "save_information_figure")
    folder, fmts = _output_target(out_dir, formats)
    return write_figure(fig_information(ds), folder, INFORMATION_FIGURE, fmts)
