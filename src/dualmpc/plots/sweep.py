"""The alpha-sweep figure from a sweep Dataset (:mod:`dualmpc.sweep`; ``results -> plots``, no computation).

:func:`fig_alpha_sweep` draws, against the exploration weight alpha (log axis), four per-episode
statistics of the dual-MPC run: the final cumulative regulation cost ``J_reg`` (t = T-1), the
model error ``E_par`` and ``tr Sigma`` at t = T, and the post-learning cost (CE MPC with the
frozen dual-learned model). Dual is the median over episodes with a band from the 25% to the
75% quantile over episodes; CE-MPC does not depend on alpha (same seed, same noise), so it is a
horizontal reference line (its median) with its own 25-75% band; the post-learning panel also
shows the true model's cost as a dotted yardstick. Quantiles are exact (numpy's "linear"
method over the stored per-episode values). A panel whose values are all positive and span
more than a decade gets a log y axis.

Figures are :class:`matplotlib.figure.Figure` objects on the Agg canvas; pyplot is never imported.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from numpy.typing import NDArray

from dualmpc.exceptions import ConfigError, InvalidTypeError
from dualmpc.plots.paper import METHOD_COLORS, save_figure_atomic

__all__ = ["ALPHA_FIGURE", "fig_alpha_sweep", "is_alpha_sweep", "save_alpha_figure"]

ALPHA_FIGURE = "alpha_sweep"
"""File stem of the alpha-sweep figure."""

_PANELS = (
    ("ep_J_final", "method", "cumulative cost $J_{reg}$ at $t = T-1$", "(a) learning phase: cumulative cost"),
    ("ep_E_par_T", "method", r"model error $E_{par}$ at $t = T$", "(b) model error after learning"),
    ("ep_trSigma_T", "method", r"$\mathrm{tr}\,\Sigma_T$", "(c) posterior covariance after learning"),
    (
        "ep_post_J_final",
        "model",
        "post-learning cost $J_{reg}$ at $t = T-1$",
        "(d) post-learning (CE MPC, frozen model)",
    ),
)


def is_alpha_sweep(ds: xr.Dataset) -> bool:
    """Whether ``ds`` is a sweep over ``study.alpha`` alone (the figure's input)."""
    if not isinstance(ds, xr.Dataset) or ds.attrs.get("form") != "sweep":
        return False
    return json.loads(ds.attrs.get("swept_fields", "[]")) == ["study.alpha"] and ds.attrs.get("mode") == "grid"


def _quantiles(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """(q25, q50, q75) over the last axis, ignoring NaN (all-NaN rows give NaN)."""
    out = np.full((3, *a.shape[:-1]), np.nan)
    for idx in np.ndindex(*a.shape[:-1]):
        row = a[idx][np.isfinite(a[idx])]
        if row.size:
            out[(slice(None), *idx)] = np.quantile(row, [0.25, 0.5, 0.75])
    return out


def fig_alpha_sweep(ds: xr.Dataset) -> Figure:
    """Final ``J_reg``, ``E_par``, ``tr Sigma`` and post-learning cost against alpha (dual; CE as reference).

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep Dataset over ``study.alpha`` alone (see :func:`is_alpha_sweep`) with methods
        ``dual`` and ``ce``.

    Returns
    -------
    matplotlib.figure.Figure
    """
    if not is_alpha_sweep(ds):
        raise InvalidTypeError("ds: expected a sweep Dataset over study.alpha alone, found another Dataset")
    methods = [str(x) for x in ds["method"].values]
    if "dual" not in methods or "ce" not in methods:
        raise ConfigError(f"ds: expected methods 'dual' and 'ce' in the sweep, found {methods}")
    alpha = np.asarray(ds["alpha"].values, dtype=float)
    if np.any(alpha <= 0):
        raise ConfigError("ds: expected alpha > 0 at every point for the log axis, found alpha <= 0")
    fig = Figure(figsize=(10.0, 7.4), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True).ravel()
    c_dual, c_ce, c_true = METHOD_COLORS["dual"], METHOD_COLORS["ce"], METHOD_COLORS["true"]
    E = int(ds["episodes_done"].max())
    for ax, (var, dim, ylabel, title) in zip(axes, _PANELS, strict=True):
        if var not in ds:
            ax.set_axis_off()
            ax.text(0.5, 0.5, f"{var}: not in this sweep", ha="center", va="center", transform=ax.transAxes)
            continue
        da = ds[var].transpose("alpha", dim, "episode")
        dual = _quantiles(da.sel({dim: "dual"}).values)  # (3, alpha)
        ce_all = da.sel({dim: "ce"}).values  # (alpha, episode): the same at every alpha
        ce = _quantiles(ce_all[:1])[:, 0]
        ce_varies = not np.allclose(ce_all, ce_all[:1], rtol=1e-12, atol=0.0, equal_nan=True)
        values = [dual, ce[:, None]]
        ax.axhspan(ce[0], ce[2], color=c_ce, alpha=0.15, lw=0)
        ax.axhline(ce[1], color=c_ce, lw=1.8, ls="--")
        if ce_varies:  # not expected (CE ignores alpha); draw it honestly if it happens
            ax.plot(alpha, _quantiles(ce_all)[1], color=c_ce, lw=1.0, marker="x", ms=4)
        if dim == "model" and "true" in [str(x) for x in ds["model"].values]:
            true = _quantiles(da.sel({dim: "true"}).values[:1])[:, 0]
            ax.axhline(true[1], color=c_true, lw=1.2, ls=":")
            values.append(true[:, None])
        ax.fill_between(alpha, dual[0], dual[2], color=c_dual, alpha=0.25, lw=0)
        ax.plot(alpha, dual[1], color=c_dual, lw=1.8, marker="o", ms=4)
        ax.set_xscale("log")
        finite = np.concatenate([np.ravel(x) for x in values])
        finite = finite[np.isfinite(finite)]
        if finite.size and finite.min() > 0 and finite.max() > 10 * finite.min():
            ax.set_yscale("log")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize="medium", loc="left")
        ax.grid(True, which="major", alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel(r"exploration weight $\alpha$ (dual MPC)")
    handles = [
        (Line2D([], [], color=c_dual, lw=1.8, marker="o", ms=4), "dual MPC: median over episodes"),
        (Patch(color=c_dual, alpha=0.25, lw=0), "dual MPC: 25-75% of episodes"),
        (Line2D([], [], color=c_ce, lw=1.8, ls="--"), "CE-MPC (independent of alpha): median"),
        (Patch(color=c_ce, alpha=0.15, lw=0), "CE-MPC: 25-75% of episodes"),
        (Line2D([], [], color=c_true, lw=1.2, ls=":"), "true model (post-learning yardstick)"),
    ]
    fig.legend([h for h, _ in handles], [t for _, t in handles], loc="outside lower center", ncols=3,
               fontsize="small", frameon=False)  # fmt: skip
    T = ds.sizes["time"] - 1
    fig.suptitle(f"Dual MPC against the exploration weight alpha (E = {E} episodes, T = {T} steps)", fontsize="large")
    return fig


def save_alpha_figure(ds: xr.Dataset, out_dir: str | Path, *, formats: tuple[str, ...] = ("png", "pdf")) -> list[Path]:
    """Write :func:`fig_alpha_sweep` as ``alpha_sweep.png`` and ``.pdf`` (atomic, no dates) into ``out_dir``."""
    fig = fig_alpha_sweep(ds)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"out_dir: expected a writable folder, found {exc.strerror or exc}: {out}") from None
    written = []
    for fmt in formats:
        target = out / f"{ALPHA_FIGURE}.{fmt}"
        save_figure_atomic(fig, target, fmt)
        written.append(target)
    return written
