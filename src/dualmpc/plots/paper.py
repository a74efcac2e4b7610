"""The paper's figures from a results Dataset (figures only read results; docs/architecture.md).

Every function here reads a results :class:`xarray.Dataset` (the data contract of
:mod:`dualmpc.results.dataset`) and computes nothing but statistics over episodes: the mean, the
population standard deviation (``ddof = 0``, so one episode gives a zero-width band), the
minimum and maximum, and the fraction of episodes with a property. Figures are plain
:class:`matplotlib.figure.Figure` objects rendered by the Agg canvas; pyplot is never
imported, so no global figure state is created or leaked.

Figures
-------
:func:`fig_mc`
    Fig. ``mc``: cumulative regulation cost, ``tr Sigma_t``, the states and the inputs.
:func:`fig_sep_time`
    Fig. ``sep_time``: the separation gap ``S_t``, the covariance sensitivity ``G_t``, the
    model error ``E_par`` and the oracle mismatch ``M_orc``.
:func:`fig_alpha`
    Fig. ``alpha``: the post-learning evaluation (``alpha = 0``) of every learned model and
    of the true model.
:func:`fig_convexity`
    The convexity diagnostics of the dual QP (D-NONCONVEX), not in the paper.
:func:`fig_safety_states`, :func:`fig_violations`
    A constrained study's true states against their bounds, and the violations over time
    (D-SAFETY), not in the paper; only for results that hold ``violation``.

Log scales and zeros
--------------------
Several metrics are exactly zero at some steps (``G_t`` when every input is on its bound,
``M_orc`` of the oracle-applied run at every step), and the lower edge of a mean - std band
is often negative. On a logarithmic axis such values are drawn at a floor, the power of ten
at or below the smallest positive mean of the panel (one decade lower still when some mean
is exactly zero, so that zeros stand apart from data), shown as a dotted line, and the axis
label says so; steps whose mean is exactly zero get open triangles on the floor, and a method
whose values are zero at every step gets a legend entry saying so instead of an invisible
curve. Nothing is dropped silently. A panel with no positive value keeps a linear axis.
"""

from __future__ import annotations

import math
import os
import tomllib
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import xarray as xr
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerTuple
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import FuncFormatter
from numpy.typing import NDArray

from dualmpc._codes import NONCONVEX_PATHS
from dualmpc._files import write_with
from dualmpc.exceptions import ConfigError, InvalidTypeError, OutOfRangeError, ResultsError
from dualmpc.model.safety import violating, worst_violation

__all__ = [
    "METHOD_COLORS",
    "FORMATS",
    "FIGURE_NAMES",
    "fig_mc",
    "fig_sep_time",
    "fig_alpha",
    "fig_convexity",
    "SAFETY_FIGURES",
    "fig_safety_states",
    "fig_violations",
    "save_figures",
    "write_figure",
]

METHOD_COLORS: dict[str, str] = {
    "dual": "tab:blue",
    "ce": "tab:orange",
    "oracle": "tab:green",
    "bayes_optimal": "tab:red",
    "true": "black",
}
"""The colour of each applied method (and of the true model), the same in every figure."""

_EXTRA_COLORS = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")

_METHOD_LABELS = {
    "dual": "dual MPC",
    "ce": "CE-MPC",
    "oracle": "oracle MPC",
    "ce_excite": "CE + excitation",
    "thompson": "Thompson-sampling MPC",
    "dual_horizon": r"dual MPC, $\Sigma$ propagated",
    "bayes_optimal": "Bayes-optimal (DP)",
}
_MODEL_LABELS = {
    "dual": "dual-learned",
    "ce": "CE-learned",
    "oracle": "oracle-run-learned",
    "ce_excite": "CE+exc.-learned",
    "thompson": "Thompson-learned",
    "dual_horizon": r"dual-$\Sigma$-prop.-learned",
    "true": "true model",
}

FORMATS: dict[str, dict[str, Any]] = {
    "png": {"Software": None},
    "pdf": {"CreationDate": None, "ModDate": None, "Producer": None, "Creator": None},
    "svg": {"Date": None, "Creator": None},
}
"""Supported output formats and the ``savefig`` metadata that keeps their bytes free of dates."""

FIGURE_NAMES = ("fig_mc", "fig_sep_time", "fig_alpha", "fig_convexity")
"""File stems written by :func:`save_figures`, in order."""

_DPI = 150
_PANEL_W = 4.6  # inches per panel column
_PANEL_H = 3.3  # inches per panel row
_BAND_ALPHA = 0.22
MAX_DRAWN = 200
"""At most this many episodes are drawn as points and pairing lines (boxes use every episode)."""
_LEGEND_KW: dict[str, Any] = {"fontsize": "small", "framealpha": 0.85}
_DASHES: tuple[Any, ...] = ("-", (0, (5, 2)), (0, (1, 1.5)), "-.", (0, (3, 1, 1, 1, 1, 1)))
_HEADROOM = 0.22  # fraction of the y range added above the data of a panel with its own legend


# ---------------------------------------------------------------------------------------------
# Dataset access
# ---------------------------------------------------------------------------------------------
def _check_dataset(ds: Any, names: Sequence[str], where: str) -> xr.Dataset:
    """Check the type of ``ds`` and that it holds the variables ``names``."""
    if not isinstance(ds, xr.Dataset):
        raise InvalidTypeError(f"{where}: ds: expected an xarray.Dataset of results, found {type(ds).__name__}")
    missing = [name for name in names if name not in ds.variables]
    if missing:
        raise ResultsError(f"{where}: ds: expected the results variables {list(names)}, found {missing} missing")
    return ds


def _is_double_integrator(ds: xr.Dataset) -> bool:
    return ds.attrs.get("system_name") == "double_integrator"


def _time_axis(ds: xr.Dataset) -> tuple[NDArray[np.float64], str]:
    """Time values of the ``time`` dimension and the axis label (seconds from ``t_seconds``)."""
    if "t_seconds" in ds.coords:
        units = ds["t_seconds"].attrs.get("units", "s")
        return np.asarray(ds["t_seconds"].values, dtype=float), f"time [{units}]"
    return np.asarray(ds["time"].values, dtype=float), "time step [-]"


def _names(ds: xr.Dataset, dim: str) -> list[str]:
    return [str(v) for v in ds[dim].values]


def _is_summary(ds: xr.Dataset) -> bool:
    """Whether ``ds`` is the summary form (statistics over episodes along a ``stat`` dimension)."""
    return isinstance(ds, xr.Dataset) and "stat" in ds.dims


def _values(ds: xr.Dataset, name: str, first: str, *, component: tuple[str, int] | None = None) -> Any:
    """``ds[name]`` as floats ordered ``(first, episode, time)``, one vector component picked.

    For the summary form: a list over ``first`` of the precomputed statistics over episodes
    (``{"mean", "std", "min", "max"}``, each of shape (T+1,)), which :func:`_time_series` draws as is.
    """
    da = ds[name]
    if component is not None:
        da = da.isel({component[0]: component[1]})
    if _is_summary(ds):
        return [
            {k: np.asarray(da.sel(stat=k).isel({first: i}).values, dtype=float) for k in ("mean", "std", "min", "max")}
            for i in range(ds.sizes[first])
        ]
    return np.asarray(da.transpose(first, "episode", "time").values, dtype=float)


def _color(name: str, order: Sequence[str]) -> str:
    if name in METHOD_COLORS:
        return METHOD_COLORS[name]
    unknown = [n for n in order if n not in METHOD_COLORS]
    return _EXTRA_COLORS[unknown.index(name) % len(_EXTRA_COLORS)]


def _input_bounds(ds: xr.Dataset) -> tuple[list[float], list[float]] | None:
    """``(u_min, u_max)`` from the configuration stored in the Dataset, if it can be read."""
    text = ds.attrs.get("config_toml")
    if not isinstance(text, str):
        return None
    try:
        cost = tomllib.loads(text).get("cost", {})
        lo, hi = [float(x) for x in cost["u_min"]], [float(x) for x in cost["u_max"]]
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError):
        return None
    return lo, hi


# ---------------------------------------------------------------------------------------------
# Statistics over episodes (the only computation in this module)
# ---------------------------------------------------------------------------------------------
def _valid_steps(a: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Time steps (last axis) at which some episode (second-to-last axis) holds a finite value."""
    return np.asarray(np.isfinite(a).any(axis=-2))


def _episode_stats(a: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
    """Mean, population std, min and max over episodes (axis 0) of ``a: (E, T)``, NaN-aware.

    Steps without a finite value give NaN without a warning (callers pass valid steps only).
    """
    finite = np.isfinite(a)
    count = finite.sum(axis=0)
    safe = np.maximum(count, 1)
    zeros = np.where(finite, a, 0.0)
    mean = zeros.sum(axis=0) / safe
    var = np.where(finite, (zeros - mean) ** 2, 0.0).sum(axis=0) / safe
    lo = np.where(finite, a, np.inf).min(axis=0)
    hi = np.where(finite, a, -np.inf).max(axis=0)
    empty = count == 0
    out = {"mean": mean, "std": np.sqrt(var), "min": lo, "max": hi}
    return {k: np.where(empty, np.nan, v) for k, v in out.items()}


# ---------------------------------------------------------------------------------------------
# Drawing helpers
# ---------------------------------------------------------------------------------------------
def _new_figure(nrows: int, ncols: int, *, width: float | None = None, height: float | None = None) -> Figure:
    w = _PANEL_W * ncols if width is None else width
    h = _PANEL_H * nrows if height is None else height
    return Figure(figsize=(w, h), dpi=_DPI, layout="constrained")


def _grid(fig: Figure, count: int, ncols: int) -> list[Axes]:
    """``count`` axes on a grid of ``ncols`` columns; the unused cells are removed."""
    nrows = math.ceil(count / ncols)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel().tolist()
    for ax in axes[count:]:
        fig.delaxes(ax)
    return axes[:count]


def _log_floor(means: Sequence[NDArray[np.float64]]) -> float | None:
    """The largest power of ten at or below the smallest positive finite mean; None if none is positive."""
    positive = [m[np.isfinite(m) & (m > 0)] for m in means]
    values = np.concatenate(positive) if positive else np.empty(0)
    if values.size == 0:
        return None
    return float(10.0 ** math.floor(math.log10(float(values.min()))))


def _time_series(
    ax: Axes,
    t: NDArray[np.float64],
    series: dict[str, NDArray[np.float64]],
    *,
    labels: dict[str, str],
    order: Sequence[str],
    band: str = "std",
    log: bool = False,
    step: bool = False,
) -> str:
    """Draw the mean over episodes and a band for every ``series[name]: (E, T+1)``.

    Parameters
    ----------
    ax : Axes
    t : ndarray, shape (T+1,)
        Time in seconds.
    series : dict of ndarray, each shape (E, T+1)
        Episode traces per method (NaN where undefined, e.g. per-step values at ``t = T``).
    labels : dict of str
        Legend label per name.
    order : sequence of str
        All names of the figure, for colours of names without a fixed colour.
    band : {"std", "minmax"}
        Shade mean +/- one std, or the range from min to max over episodes.
    log : bool
        Logarithmic y axis; zero means and non-positive band edges are drawn at a floor.
    step : bool
        Draw as a zero-order hold (``steps-post``), for inputs.

    Returns
    -------
    str
        A note for the axis label ("" unless values were drawn at the log floor).
    """
    stats: dict[str, tuple[NDArray[np.float64], dict[str, NDArray[np.float64]]]] = {}
    for name, a in series.items():
        if isinstance(a, dict):  # summary form: statistics over episodes computed by the study
            keep = np.isfinite(a["mean"])
            stats[name] = (t[keep], {k: v[keep] for k, v in a.items()})
            continue
        keep = _valid_steps(a)
        stats[name] = (t[keep], _episode_stats(a[:, keep]))
    floor = _log_floor([s["mean"] for _, s in stats.values()]) if log else None
    if floor is not None and any(np.any(s["mean"] <= 0) and np.any(s["mean"] > 0) for _, s in stats.values()):
        floor /= 10.0  # one decade between the exact zeros drawn at the floor and the smallest positive mean
    clipped = False
    zero_label = "mean = 0 (every episode 0), drawn at the floor"
    for name, (tt, s) in stats.items():
        color = _color(name, order)
        mean = s["mean"]
        if band == "std":
            lo, hi = mean - s["std"], mean + s["std"]
        else:
            lo, hi = s["min"], s["max"]
        if floor is not None:
            if not np.any(mean > 0):
                ax.plot([], [], color=color, ls=":", lw=1.6, label=f"{labels[name]}: 0 at every step (not drawn)")
                continue
            clipped = clipped or bool(np.any(mean < floor) or np.any(lo < floor))
            zero = mean <= 0
            if np.any(zero):
                ax.plot(tt[zero], np.full(int(zero.sum()), floor), ls="none", marker="v", ms=4, mfc="none", mec=color)
                if not zero_label.startswith("_"):  # one grey legend entry per panel
                    ax.plot([], [], ls="none", marker="v", ms=5, mfc="none", mec="0.3", label=zero_label)
                    zero_label = "_" + zero_label
            mean, lo, hi = np.maximum(mean, floor), np.maximum(lo, floor), np.maximum(hi, floor)
        where: Literal["post"] | None = "post" if step else None
        ax.fill_between(tt, lo, hi, color=color, alpha=_BAND_ALPHA, lw=0, step=where)
        ax.plot(tt, mean, color=color, lw=1.6, label=f"_{labels[name]}", drawstyle="steps-post" if step else "default")
    if log:
        if floor is None:  # nothing positive: a log axis would be empty, keep the linear one
            ax.axhline(0.0, color="0.3", lw=0.8)
            return "(every value is 0)"
        ax.set_yscale("log")
        if clipped:
            ax.axhline(floor, color="0.5", lw=0.8, ls=":")
            k = round(math.log10(floor))
            return rf"(clipped at $10^{{{k}}}$, dotted)"
    return ""


def _figure_legend(
    fig: Figure,
    names: Sequence[str],
    labels: dict[str, str],
    *,
    band: bool = True,
    extra: Sequence[Any] = (),
) -> None:
    """One legend for the whole figure, below the panels: a line (over its band) per method or model."""
    handles: list[Any] = []
    texts: list[str] = []
    for name in names:
        color = _color(name, names)
        line = Line2D([], [], color=color, lw=1.8)
        if not band:
            handles.append(line)
        else:
            handles.append((Patch(facecolor=color, alpha=_BAND_ALPHA + 0.1, lw=0), line))
        texts.append(labels[name])
    for h in extra:
        handles.append(h)
        texts.append(str(h.get_label()))
    fig.legend(
        handles,
        texts,
        loc="outside lower center",
        ncols=min(len(texts), 7),
        frameon=False,
        handler_map={tuple: HandlerTuple(ndivide=1)},
        handlelength=2.6,
    )


_Loc = Literal["best", "upper right", "upper left", "lower right", "lower left", "center right"]


def _finish(
    ax: Axes,
    *,
    title: str,
    xlabel: str,
    ylabel: str,
    note: str = "",
    legend_loc: _Loc = "best",
    headroom: bool = True,
) -> None:
    """Title, labels and grid; a legend of the panel's own entries (bounds, zeros) when it has any.

    With ``headroom``, the y range grows upwards so that the legend sits above the data.
    """
    ax.set_title(title, fontsize="medium")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"{ylabel}\n{note}" if note else ylabel)
    ax.grid(True, which="major", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        lo, hi = ax.get_ylim()
        if headroom and ax.get_yscale() == "log":
            ax.set_ylim(lo, hi * (hi / lo) ** _HEADROOM)
        elif headroom:
            ax.set_ylim(lo, hi + _HEADROOM * (hi - lo))
        ax.legend(loc=legend_loc, **_LEGEND_KW)
    if ax.get_yscale() == "log":
        _tidy_log_ticks(ax)


def _plain_number(value: float, _pos: int | None = None) -> str:
    """Tick text ``-1000``, ``-1``, ``0``, ``1``, ``11.8`` instead of ``-10^3``, ``-10^0``, ``1.18 x 10^1``."""
    if abs(value) >= 1e5:
        return f"{value:.0e}"
    if abs(value) >= 1 and float(value).is_integer():
        return f"{value:.0f}"
    return f"{value:.3g}"


def _tidy_log_ticks(ax: Axes) -> None:
    """Plain tick numbers (``11.8``) on a log axis spanning under 1.5 decades, instead of ``1.18 x 10^1``."""
    lo, hi = ax.get_ylim()
    if lo > 0 and math.log10(hi / lo) < 1.5:
        ax.yaxis.set_major_formatter(FuncFormatter(_plain_number))
        ax.yaxis.set_minor_formatter(FuncFormatter(_plain_number))


def _panel_letter(i: int) -> str:
    return f"({chr(ord('a') + i)})" if i < 26 else f"({i + 1})"


def _units(ds: xr.Dataset) -> dict[str, str]:
    """Axis units: physical units for the double integrator, generic ones for other systems."""
    if _is_double_integrator(ds):
        return {"x1": " [m]", "x2": " [m/s]", "u": r" [m/s$^2$]", "G": r" [(m/s$^2$) per unit of $\|\Sigma_t\|_F$]"}
    return {"u": " [input units]", "G": r" [input units per unit of $\|\Sigma_t\|_F$]"}


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
def fig_mc(ds: xr.Dataset) -> Figure:
    """The paper's Fig. ``mc``: the Monte Carlo experiments of every applied method.

    One panel each for the cumulative regulation cost ``J_reg`` (Sec. Monte Carlo (a)), the
    covariance trace ``tr Sigma_t`` (log scale, Sec. Monte Carlo (b)), every state
    ``x_i`` and every input ``u_j`` over time; the mean over episodes as a line and one
    standard deviation as a shaded band, per applied method. Inputs are drawn as a
    zero-order hold, with the input box of the stored configuration as dashed lines.

    Parameters
    ----------
    ds : xarray.Dataset
        Results of :func:`dualmpc.study.run.run_study` (or read by :func:`dualmpc.results.dataset.read_results`).

    Returns
    -------
    matplotlib.figure.Figure
        With ``2 + n + m`` panels (``n`` states, ``m`` inputs) and one legend of the methods.
    """
    _check_dataset(ds, ("J_reg", "tr_Sigma", "x", "u"), "fig_mc")
    t, tlabel = _time_axis(ds)
    methods = _names(ds, "method")
    states, inputs = _names(ds, "state"), _names(ds, "input")
    labels = {m: _METHOD_LABELS.get(m, m) for m in methods}
    units = _units(ds)
    count = 2 + len(states) + len(inputs)
    ncols = 2 if count <= 4 else 3
    fig = _new_figure(math.ceil(count / ncols), ncols, height=_PANEL_H * math.ceil(count / ncols) + 0.5)
    axes = _grid(fig, count, ncols)

    def per_method(name: str, component: tuple[str, int] | None = None) -> dict[str, NDArray[np.float64]]:
        a = _values(ds, name, "method", component=component)
        return {m: a[i] for i, m in enumerate(methods)}

    ax = axes[0]
    _time_series(ax, t, per_method("J_reg"), labels=labels, order=methods)
    _finish(ax, title="(a) cumulative regulation cost", xlabel=tlabel, ylabel=r"$J^{\mathrm{reg}}_t$ [-]")
    ax = axes[1]
    note = _time_series(ax, t, per_method("tr_Sigma"), labels=labels, order=methods, log=True)
    _finish(
        ax,
        title=r"(b) posterior uncertainty $\mathrm{tr}\,\Sigma_t$",
        xlabel=tlabel,
        ylabel=r"$\mathrm{tr}\,\Sigma_t$ [-]",
        note=note,
    )
    i = 2
    di = _is_double_integrator(ds)
    for k, name in enumerate(states):
        ax = axes[i]
        _time_series(ax, t, per_method("x", ("state", k)), labels=labels, order=methods)
        ax.axhline(0.0, color="0.3", lw=0.7)
        what = {"x1": "position", "x2": "velocity"}.get(name, "state") if di else "state"
        _finish(ax, title=f"{_panel_letter(i)} {what} {name}", xlabel=tlabel, ylabel=f"{name}{units.get(name, '')}")
        i += 1
    bounds = _input_bounds(ds)
    for k, name in enumerate(inputs):
        ax = axes[i]
        _time_series(ax, t, per_method("u", ("input", k)), labels=labels, order=methods, step=True)
        if bounds is not None and k < len(bounds[0]) and k < len(bounds[1]):
            ax.axhline(bounds[0][k], color="0.4", lw=0.9, ls="--")
            ax.axhline(bounds[1][k], color="0.4", lw=0.9, ls="--")
            title = f"{_panel_letter(i)} input {name} (zero-order hold; dashed: bounds)"
        else:
            title = f"{_panel_letter(i)} input {name} (zero-order hold)"
        ax.axhline(0.0, color="0.3", lw=0.7)
        _finish(ax, title=title, xlabel=tlabel, ylabel=f"{name}{units['u']}")
        i += 1
    E = ds.sizes["episode"]
    fig.suptitle(f"Monte Carlo experiments: mean (line) \u00b1 1 std (band) over {E} episode{'s' * (E != 1)}")
    _figure_legend(fig, methods, labels)
    return fig


def fig_sep_time(ds: xr.Dataset) -> Figure:
    """The paper's Fig. ``sep_time``: separation and validation metrics over time.

    Four panels, each with the mean over episodes and a band of one standard deviation per
    applied method, on logarithmic y axes: the separation gap ``S_t`` (eq:St) and the
    covariance sensitivity ``G_t`` (eq:Gt), shadow metrics evaluated with every applied
    method's own belief; the model error ``E_par`` (eq:Ecr, also at ``t = T``) and the oracle
    mismatch ``M_orc`` (eq:Morc). Exact zeros (``G_t`` with the inputs on their bounds,
    ``M_orc`` of the oracle-applied run) are drawn at a stated floor (see the module notes).

    Parameters
    ----------
    ds : xarray.Dataset
        Results Dataset.

    Returns
    -------
    matplotlib.figure.Figure
    """
    _check_dataset(ds, ("S", "G", "E_par", "M_orc"), "fig_sep_time")
    t, tlabel = _time_axis(ds)
    methods = _names(ds, "method")
    labels = {m: _METHOD_LABELS.get(m, m) for m in methods}
    units = _units(ds)
    fig = _new_figure(2, 2, width=2 * 5.6, height=2 * 3.7 + 0.5)
    axes = _grid(fig, 4, 2)
    panels = [
        (
            "S",
            r"(a) separation gap $S_t$ (shadow, each method's own belief)",
            r"$S_t=\|u^{\mathrm{dual}}_t-u^{\mathrm{CE}}_t\|_2$" + units["u"],
        ),
        ("G", r"(b) covariance sensitivity $G_t$ (shadow, each method's own belief)", r"$G_t$" + units["G"]),
        ("E_par", r"(c) model error $E^{\mathrm{par}}_t$", r"$E^{\mathrm{par}}_t=\|\hat\Theta_t-\Theta^\star\|_F$ [-]"),
        (
            "M_orc",
            r"(d) oracle mismatch $M^{\mathrm{orc}}_t$",
            r"$M^{\mathrm{orc}}_t=\|u_t-u^{\mathrm{orc}}_t\|_2$" + units["u"],
        ),
    ]
    for ax, (name, title, ylabel) in zip(axes, panels, strict=True):
        a = _values(ds, name, "method")
        note = _time_series(ax, t, {m: a[i] for i, m in enumerate(methods)}, labels=labels, order=methods, log=True)
        _finish(ax, title=title, xlabel=tlabel, ylabel=ylabel, note=note, legend_loc="upper right")
    E = ds.sizes["episode"]
    fig.suptitle(f"Separation and validation metrics: mean (line) \u00b1 1 std (band) over {E} episode{'s' * (E != 1)}")
    _figure_legend(fig, methods, labels)
    return fig


def _box(ax: Axes, values: NDArray[np.float64], pos: float, *, width: float, color: str) -> None:
    """A box plot of ``values`` at ``pos``: quartiles, median, whiskers to the furthest point within 1.5 IQR.

    Drawn with plain patches and lines (``Axes.boxplot`` reads every rcParam, which resolves,
    and so imports, pyplot's backend).
    """
    q1, med, q3 = np.percentile(values, [25.0, 50.0, 75.0])
    iqr = q3 - q1
    low = float(values[values >= q1 - 1.5 * iqr].min())
    high = float(values[values <= q3 + 1.5 * iqr].max())
    half = width / 2
    ax.add_patch(
        Rectangle((pos - half, q1), width, q3 - q1, facecolor=color, edgecolor=color, alpha=0.35, lw=1.2, zorder=2)
    )
    ax.plot([pos - half, pos + half], [med, med], color="black", lw=1.4, zorder=2.5)
    for end, start in ((low, q1), (high, q3)):
        ax.plot([pos, pos], [start, end], color=color, lw=1.2, zorder=2)
        ax.plot([pos - half / 2, pos + half / 2], [end, end], color=color, lw=1.2, zorder=2)


def _paired_strip(ax: Axes, values: NDArray[np.float64], models: Sequence[str], *, log: bool) -> str:
    """Box plot and per-episode points of ``values: (n_models, E)``, episodes joined across models.

    On a log axis, zeros are drawn at a floor (open triangles), models that are zero in every
    episode (the true model's error) get no box and no pairing lines, and the returned note
    says so.
    """
    x = np.arange(len(models), dtype=float)
    shift = 0.14  # points right of the box, so that neither hides the other
    plotted = values.copy()
    note = ""
    floor = None
    zero = np.zeros(values.shape, dtype=bool)
    if log:
        positive = values[np.isfinite(values) & (values > 0)]
        floor = float(10.0 ** math.floor(math.log10(float(positive.min())))) if positive.size else 1.0
        zero = values <= 0
        if np.any(zero):
            k = round(math.log10(floor))
            note = rf"(zeros drawn at $10^{{{k}}}$, open triangles)"
        plotted = np.maximum(values, floor)
    paired = ~np.all(zero, axis=1)  # models with something to pair
    # boxes use every episode; points and pairing lines only the first MAX_DRAWN episodes
    for e in range(min(values.shape[1], MAX_DRAWN)):
        ax.plot((x + shift)[paired], plotted[paired, e], color="0.55", lw=0.7, alpha=0.55, zorder=1)
    for i, name in enumerate(models):
        color = _color(name, models)
        z = zero[i]
        v = plotted[i][np.isfinite(plotted[i]) & ~z]
        if v.size:
            _box(ax, v, x[i] - shift, width=0.22, color=color)
        drawn = np.arange(values.shape[1]) < MAX_DRAWN
        ax.scatter(
            np.full(int((~z & drawn).sum()), x[i] + shift),
            plotted[i][~z & drawn],
            s=16,
            color=color,
            zorder=3,
            edgecolors="white",
            linewidths=0.4,
        )
        if np.any(z):
            ax.scatter(
                np.full(int((z & drawn).sum()), x[i] + shift),
                plotted[i][z & drawn],
                s=30,
                marker="v",
                facecolors="none",
                edgecolors=color,
                zorder=3,
            )
            if np.all(z):
                ax.annotate(
                    "0 in every\nepisode",
                    (x[i] + shift, float(floor if floor is not None else 0.0)),
                    xytext=(-8, 6),
                    textcoords="offset points",
                    ha="right",
                    va="bottom",
                    fontsize="small",
                    color=color,
                )
    if values.shape[1] > MAX_DRAWN:
        note = (note + "\n" if note else "") + f"(dots: {MAX_DRAWN} of {values.shape[1]} episodes)"
    ax.set_xticks(x, [_MODEL_LABELS.get(m, m) for m in models], rotation=12)
    ax.set_xlim(-0.6, len(models) - 0.4)
    if log:
        ax.set_yscale("log")
    return note


def fig_alpha(ds: xr.Dataset) -> Figure:
    """The paper's Fig. ``alpha``: post-learning Monte Carlo evaluation with ``alpha = 0``.

    Each model (coordinate ``model``: every applied method's final learned model, frozen,
    and the true model as the yardstick, D-POST-LEARNING) drives CE MPC from ``x_0``.
    Panels: (a) the post-learning cumulative regulation cost over time, mean +/- one std
    over episodes; (b) the final post-learning cost (``t = T - 1``) of every episode per
    model, a box plot with the episodes joined across models (same noise, paired); (c) the
    model error ``post_E_par`` of every frozen model (log scale; the true model's is 0),
    when the Dataset holds it.

    Parameters
    ----------
    ds : xarray.Dataset
        Results Dataset with the post-learning variables.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ResultsError
        When the Dataset has no post-learning variables (a study run with
        ``post_learning = false``).
    """
    _check_dataset(ds, ("post_J_reg",), "fig_alpha")
    t, tlabel = _time_axis(ds)
    models = _names(ds, "model")
    labels = {m: _MODEL_LABELS.get(m, m) for m in models}
    has_epar = "post_E_par" in ds.variables
    count = 3 if has_epar else 2
    fig = _new_figure(1, count, width=5.2 * count, height=4.9)
    axes = _grid(fig, count, count)
    J = _values(ds, "post_J_reg", "model")
    ax = axes[0]
    _time_series(ax, t, {m: J[i] for i, m in enumerate(models)}, labels=labels, order=models)
    _finish(
        ax,
        title="(a) post-learning cumulative cost, mean \u00b1 1 std",
        xlabel=tlabel,
        ylabel=r"post-learning $J^{\mathrm{reg}}_t$ [-]",
    )
    ax = axes[1]
    if "ep_post_J_final" in ds.variables:
        last = ds.sizes["time"] - 2  # the final step t = T - 1
        final = np.asarray(ds["ep_post_J_final"].transpose("model", "episode").values, dtype=float)
    else:
        keep = _valid_steps(J).any(axis=0)  # (T+1,): steps with a finite value for some model
        last = int(np.flatnonzero(keep)[-1]) if keep.any() else J.shape[-1] - 1
        final = J[:, :, last]
    note_b = _paired_strip(ax, final, models, log=False)
    _finish(
        ax,
        title=f"(b) final post-learning cost (t = {t[last]:g} s), per episode",
        xlabel=r"model used by CE MPC ($\alpha = 0$)",
        ylabel=r"post-learning $J^{\mathrm{reg}}_{T-1}$ [-]",
        note=note_b,
    )
    if has_epar:
        ax = axes[2]
        epar = np.asarray(ds["post_E_par"].transpose("model", "episode").values, dtype=float)
        note = _paired_strip(ax, epar, models, log=True)
        _finish(
            ax,
            title="(c) model error of the frozen model, per episode",
            xlabel=r"model used by CE MPC ($\alpha = 0$)",
            ylabel=r"$E^{\mathrm{par}}=\|\hat\Theta_T-\Theta^\star\|_F$ [-]",
            note=note,
        )
    E = ds.sizes["episode"]
    fig.suptitle(
        f"Post-learning evaluation: CE MPC ($\\alpha = 0$) with each frozen model, {E} "
        f"episode{'s' * (E != 1)}, shared noise"
    )
    extra = [
        Line2D([], [], color="0.55", lw=0.8, label="one episode (line joins its models)"),
        Patch(facecolor="0.75", edgecolor="0.4", label="box: quartiles, whiskers 1.5 IQR"),
        Line2D([], [], color="black", lw=1.2, label="median"),
    ]
    _figure_legend(fig, models, labels, extra=extra)
    return fig


def _symlog_threshold(arrays: Sequence[NDArray[np.float64]]) -> float:
    """A power of ten at or below the largest positive value (1 if none), the linear range of symlog."""
    values = np.concatenate([a[np.isfinite(a)].ravel() for a in arrays])
    positive = values[values > 0]
    if positive.size == 0:
        return 1.0
    return float(10.0 ** math.floor(math.log10(float(positive.max()))))


def fig_convexity(ds: xr.Dataset) -> Figure:
    """Convexity diagnostics of the dual QP over time (D-NONCONVEX).

    Panels: (a) ``lambda_min(L(Sigma_t))`` (eq:L) and (b) ``lambda_min`` of the condensed
    Hessian of the dual QP (eq:dual_mpc), each as the mean over episodes with the band from
    the minimum to the maximum, per applied method (the dual QP is solved as a shadow for
    every method's belief), on a symmetric-log y axis with the zero line drawn and the
    non-convex side shaded; (c) the fraction of episodes whose dual QP was non-convex and
    solved globally (``qp_path_dual`` 2, face enumeration, or 3, branch and bound) at each step.

    Parameters
    ----------
    ds : xarray.Dataset
        Results Dataset.

    Returns
    -------
    matplotlib.figure.Figure
    """
    _check_dataset(
        ds, ("lambda_min_L", "lambda_min_H", "nonconvex_dual" if _is_summary(ds) else "qp_path_dual"), "fig_convexity"
    )
    t, tlabel = _time_axis(ds)
    methods = _names(ds, "method")
    labels = {m: _METHOD_LABELS.get(m, m) for m in methods}
    fig = _new_figure(3, 1, width=10.0, height=11.0)
    axes = _grid(fig, 3, 1)
    lam = {name: _values(ds, name, "method") for name in ("lambda_min_L", "lambda_min_H")}
    if _is_summary(ds):
        linthresh = _symlog_threshold([np.stack([d["min"] for d in v] + [d["max"] for d in v]) for v in lam.values()])
    else:
        linthresh = _symlog_threshold(list(lam.values()))
    panels = [
        (
            "lambda_min_L",
            r"(a) smallest eigenvalue of the dual stage matrix $L(\Sigma_t)$",
            r"$\lambda_{\min}(L(\Sigma_t))$ [-]",
        ),
        (
            "lambda_min_H",
            "(b) smallest eigenvalue of the condensed Hessian of the dual QP",
            r"$\lambda_{\min}(H_{\mathrm{dual}}(\Sigma_t))$ [-]",
        ),
    ]
    for ax, (name, title, ylabel) in zip(axes[:2], panels, strict=True):
        a = lam[name]
        _time_series(ax, t, {m: a[i] for i, m in enumerate(methods)}, labels=labels, order=methods, band="minmax")
        ax.set_yscale("symlog", linthresh=linthresh, linscale=1.0)
        ax.yaxis.set_major_formatter(FuncFormatter(_plain_number))
        lo, hi = ax.get_ylim()
        hi = max(hi, linthresh)  # the zero line and a little of the convex side always show
        lo = min(lo, -linthresh)
        if lo < 0:
            ax.axhspan(lo, 0.0, color="tab:red", alpha=0.06, lw=0)
        ax.axhline(0.0, color="black", lw=1.1)
        ax.set_ylim(lo, hi)
        _finish(
            ax,
            title=f"{title}; shaded: non-convex side, black: zero",
            xlabel=tlabel,
            ylabel=f"{ylabel}\n(symlog, linear within \u00b1{linthresh:g})",
        )
    ax = axes[2]
    summary = _is_summary(ds)
    if summary:
        share = np.asarray(ds["nonconvex_dual"].sel(stat="mean").transpose("method", "time").values, dtype=float)
    else:
        paths = np.asarray(ds["qp_path_dual"].transpose("method", "episode", "time").values, dtype=float)
    for i, m in enumerate(methods):
        if summary:
            keep = np.isfinite(share[i])
            frac = share[i][keep]
        else:
            valid = (paths[i] >= 0) & np.isfinite(paths[i])
            keep = valid.any(axis=0)
            frac = np.isin(paths[i], NONCONVEX_PATHS).sum(axis=0)[keep] / valid.sum(axis=0)[keep]
        # widest line first and distinct dashes, so that methods with the same fraction all stay visible
        ax.plot(
            t[keep],
            frac,
            color=_color(m, methods),
            lw=1.4 + 0.9 * (len(methods) - 1 - i),
            ls=_DASHES[i % len(_DASHES)],
            drawstyle="steps-post",
            label=labels[m],
        )
    ax.set_ylim(-0.04, 1.04)
    ax.set_xlim(axes[0].get_xlim())
    _finish(
        ax,
        title="(c) fraction of episodes whose dual QP is non-convex (solved globally, qp_path_dual = 2 or 3)",
        xlabel=tlabel,
        ylabel="fraction of episodes [-]",
        legend_loc="center right",
        headroom=False,
    )
    E = ds.sizes["episode"]
    fig.suptitle(f"Convexity of the dual QP: mean (line), min\u2013max (band) over {E} episode{'s' * (E != 1)}")
    _figure_legend(fig, methods, labels)
    return fig


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------
# ---------------------------------------------------------------------------------------------
# Safety of a constrained study (D-SAFETY): written when the Dataset holds ``violation``
# ---------------------------------------------------------------------------------------------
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
        A results Dataset of a constrained study; of the summary form, the median, 5-95% band and range
        of every episode's states instead of the trajectories.

    Returns
    -------
    matplotlib.figure.Figure
    """
    summary = _is_summary(ds)
    _check_dataset(ds, ("x", "violation_worst" if summary else "violation"), "fig_safety_states")
    t, tlabel = _time_axis(ds)
    methods = _names(ds, "method")
    states = _names(ds, "state")
    n = len(states)
    lo, hi = _state_bounds(ds, n)
    E = min(ds.sizes["episode"], MAX_DRAWN)
    if summary:  # statistics over every episode: the median, the 5-95% band and the range (min to max)
        xs = ds["x"].transpose("stat", "method", "time", "state")
        x = np.stack([np.asarray(xs.sel({"stat": q}).values, dtype=float) for q in ("min", "q05", "q50", "q95", "max")])
        reach = float(np.nanmax(np.abs(x)))
    else:
        x = np.asarray(ds["x"].transpose("method", "episode", "time", "state").values, dtype=float)
        reach = float(np.nanmax(np.abs(x)))
    fig = _new_figure(len(methods), n, width=4.6 * n, height=2.6 * len(methods) + 0.6)
    axes = _grid(fig, len(methods) * n, n)
    for i, mth in enumerate(methods):
        color = _color(mth, methods)
        for j, name in enumerate(states):
            ax = axes[i * n + j]
            if summary:
                ax.fill_between(t, x[0, i, :, j], x[4, i, :, j], color=color, alpha=0.12, lw=0)
                ax.fill_between(t, x[1, i, :, j], x[3, i, :, j], color=color, alpha=0.3, lw=0)
                ax.plot(t, x[2, i, :, j], color=color, lw=1.4)
            else:
                for e in range(E):
                    ax.plot(t, x[i, e, :, j], color=color, lw=0.7, alpha=0.45)
            for bound, side in ((hi[j], 1.0), (lo[j], -1.0)):
                if np.isfinite(bound):
                    ax.axhline(bound, color="tab:red", ls="--", lw=1.0)
                    top = max(reach, abs(float(bound))) * 1.05 * side
                    ax.axhspan(bound, top, color="tab:red", alpha=0.06, lw=0)
            _finish(
                ax,
                title=f"{_METHOD_LABELS.get(mth, mth)}: state {name}",
                xlabel=tlabel,
                ylabel=f"${name[0]}_{{{name[1:]}}}$ [-]",
            )
    if summary:
        E_all = ds.sizes["episode"]
        fig.suptitle(
            f"True states against the state bounds (dashed): median, 5-95% band and range over {E_all} episodes"
        )
    else:
        fig.suptitle(f"True states against the state bounds (dashed), {E} episode{'s' * (E != 1)} per method")
    return fig


def fig_violations(ds: xr.Dataset) -> Figure:
    """The violation of the state constraints over time, per applied method.

    (a) The largest violation over the constraints at each time: mean over episodes (line) and the
    largest over episodes (dotted). (b) The share of episodes violating some constraint at each time.

    Parameters
    ----------
    ds : xarray.Dataset
        A results Dataset of a constrained study (either form; the summary form's ``violation_worst`` and
        ``violating`` statistics give the same curves).

    Returns
    -------
    matplotlib.figure.Figure
    """
    _check_dataset(ds, ("violation_worst", "violating") if _is_summary(ds) else ("violation",), "fig_violations")
    t, tlabel = _time_axis(ds)
    methods = _names(ds, "method")
    if _is_summary(ds):  # the statistics over episodes the study kept
        stat = {name: ds[name].transpose("stat", "method", "time") for name in ("violation_worst", "violating")}
        means = np.asarray(stat["violation_worst"].sel({"stat": "mean"}).values, dtype=float)
        worsts = np.asarray(stat["violation_worst"].sel({"stat": "max"}).values, dtype=float)
        shares = np.asarray(stat["violating"].sel({"stat": "mean"}).values, dtype=float)
    else:
        v = np.asarray(ds["violation"].transpose("method", "episode", "time", "constraint").values, dtype=float)
        per_time = worst_violation(v)  # (M, E, T + 1)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN time (t = 0 without stage rows)
            means = np.nanmean(per_time, axis=1)
            worsts = np.nanmax(per_time, axis=1)
            shares = np.nanmean(violating(per_time), axis=1)
    fig = _new_figure(1, 2, width=2 * 5.6, height=3.9)
    ax_a, ax_b = _grid(fig, 2, 2)
    for i, mth in enumerate(methods):
        color = _color(mth, methods)
        mean, worst, share = means[i], worsts[i], shares[i]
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


_FIGURES: dict[str, Callable[[xr.Dataset], Figure]] = {
    "fig_mc": fig_mc,
    "fig_sep_time": fig_sep_time,
    "fig_alpha": fig_alpha,
    "fig_convexity": fig_convexity,
}
_SAFETY: dict[str, Callable[[xr.Dataset], Figure]] = {
    "fig_safety_states": fig_safety_states,
    "fig_violations": fig_violations,
}


def save_figure_atomic(fig: Figure, target: Path, fmt: str) -> None:
    """Save ``fig`` to a temporary file beside ``target``, then rename it onto ``target``."""
    write_with(target, lambda tmp: fig.savefig(tmp, format=fmt, dpi=_DPI, metadata=FORMATS[fmt]))


def _output_target(out_dir: str | Path, formats: Sequence[str]) -> tuple[Path, list[str]]:
    """Check ``formats`` and create the writable folder ``out_dir``; shared by every figure writer."""
    if isinstance(formats, str):
        raise InvalidTypeError(f"formats: expected a sequence of format names, found the string {formats!r}")
    fmts = [str(f).lower() for f in formats]
    bad = [f for f in fmts if f not in FORMATS]
    if not fmts or bad or len(set(fmts)) != len(fmts):
        raise OutOfRangeError(f"formats: expected distinct names among {sorted(FORMATS)}, found {list(formats)!r}")
    folder = Path(out_dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"out_dir: expected a writable folder, found {exc.strerror}: {folder}") from None
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"out_dir: expected a writable folder, found no write permission: {folder}")
    return folder, fmts


def save_figures(ds: xr.Dataset, out_dir: str | Path, *, formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """Write every figure of this module in every format into ``out_dir``.

    Files are ``fig_mc``, ``fig_sep_time``, ``fig_alpha`` (skipped when the Dataset has no
    post-learning variables) and ``fig_convexity``, and for a constrained study (``violation`` in
    the Dataset) ``fig_safety_states`` and ``fig_violations`` (:func:`fig_safety_states`,
    :func:`fig_violations`), each with the suffix of its format. Each
    file is written atomically (a temporary file in the same folder, then a rename), and
    without creation dates, so plotting the same Dataset again gives byte-identical files.

    Parameters
    ----------
    ds : xarray.Dataset
        Results Dataset.
    out_dir : str or Path
        Output folder, created if missing.
    formats : sequence of str, optional
        Among ``"png"``, ``"pdf"``, ``"svg"``.

    Returns
    -------
    list of Path
        The written files, figure by figure in the order above, formats in the given order.

    Raises
    ------
    InvalidTypeError
        ``ds`` is not a Dataset, or ``formats`` is a plain string.
    OutOfRangeError
        An unknown or repeated format, or no format.
    ConfigError
        ``out_dir`` cannot be created or written.
    """
    return start_figures(ds, out_dir, formats=formats)()


def start_figures(
    ds: xr.Dataset, out_dir: str | Path, *, formats: Sequence[str] = ("png", "pdf")
) -> Callable[[], list[Path]]:
    """Start :func:`save_figures` in the background; return a function that waits and gives its files.

    Where figures are rendered in forked processes (2 usable cores), they render while the
    caller goes on (``dualmpc paper`` writes the results file meanwhile); otherwise they are
    rendered when the returned function is called. Arguments and errors as :func:`save_figures`
    (bad arguments raise here, rendering errors when waiting).
    """
    _check_dataset(ds, (), "save_figures")
    folder, fmts = _output_target(out_dir, formats)
    stems = [stem for stem in _FIGURES if not (stem == "fig_alpha" and "post_J_reg" not in ds.variables)]
    if "violation" in ds.variables or "violation_worst" in ds.variables:  # a constrained study: its safety figures
        stems += list(SAFETY_FIGURES)
    paths = [folder / f"{stem}.{fmt}" for stem in stems for fmt in fmts]
    workers = min(len(stems), _render_workers())
    if workers <= 1:

        def render_here() -> list[Path]:
            for stem in stems:
                _render_one(ds, stem, folder, fmts)
            return paths

        return render_here
    # one forked process per group of figures (rendering is CPU-bound and holds the GIL); the
    # children inherit ``ds`` and write their files atomically; the output is byte-identical
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    global _FORK_STATE
    _FORK_STATE = (ds, folder, tuple(fmts))
    try:
        ctx = multiprocessing.get_context("fork")
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
        groups = [stems[i::workers] for i in range(workers)]
        # with the fork context the pool forks all its workers at the first submit, so they hold
        # _FORK_STATE before it is cleared below
        futures = [pool.submit(_render_group, g) for g in groups]
    finally:
        _FORK_STATE = None

    def wait() -> list[Path]:
        try:
            for fut in futures:
                fut.result()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return paths

    return wait


_FORK_STATE: tuple[xr.Dataset, Path, tuple[str, ...]] | None = None


def _render_workers() -> int:
    """Processes for :func:`save_figures`: ``DUALMPC_PLOT_WORKERS``, else 2 where fork exists and 2 cores are usable."""
    env = os.environ.get("DUALMPC_PLOT_WORKERS")
    if env:
        return max(1, int(env))
    import multiprocessing

    if "fork" not in multiprocessing.get_all_start_methods():
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        cores = os.cpu_count() or 1
    return 2 if cores >= 2 else 1


def _render_group(stems: Sequence[str]) -> None:
    assert _FORK_STATE is not None
    ds, folder, fmts = _FORK_STATE
    for stem in stems:
        _render_one(ds, stem, folder, fmts)


def _render_one(ds: xr.Dataset, stem: str, folder: Path, fmts: Sequence[str]) -> None:
    make = _FIGURES[stem] if stem in _FIGURES else _SAFETY[stem]
    write_figure(make(ds), folder, stem, fmts)


def write_figure(fig: Figure, folder: Path, stem: str, fmts: Sequence[str]) -> list[Path]:
    """Write ``fig`` as ``folder/stem.<fmt>`` per format, each atomically (:func:`save_figure_atomic`).

    The constrained layout is solved by the first draw and kept for the other formats instead of being
    solved again (same positions, a fraction of the time).
    """
    written = []
    for i, fmt in enumerate(fmts):
        target = folder / f"{stem}.{fmt}"
        save_figure_atomic(fig, target, fmt)
        written.append(target)
        if i == 0:
            fig.set_layout_engine("none")
    return written
