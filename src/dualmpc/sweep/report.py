"""The sweep report (``sweep_report.md``) and the paired dual - CE comparisons per point.

:func:`compare_points` pairs two methods episode by episode at every point (the same noise drives
every method in an episode, D-NOISE-STREAMS); :func:`where_dual_beats_ce` lists the points where
dual is lower than CE by the verdict rule of the study report (D-CLAIM-STATS,
:func:`dualmpc.analysis.stats.paired_verdict`); :func:`render_sweep_report` writes both into a
Markdown report. They read a
sweep Dataset only (:func:`~dualmpc.sweep.merge.read_sweep`), partial ones included.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import xarray as xr

from dualmpc.analysis import stats
from dualmpc.analysis.report import LOWER, difference_verdict
from dualmpc.analysis.stats import paired_verdict
from dualmpc.sweep.config import short_value

__all__ = ["compare_points", "render_sweep_report", "where_dual_beats_ce"]


def _label(value: Any) -> str:
    """A value as shown in the report (floats to 4 significant digits)."""
    if isinstance(value, float):
        return f"{value:.4g}"
    return short_value(value, 40)


_NUMBERS = (
    "mean",
    "ci_low",
    "ci_high",
    "wins",
    "n",
    "median_a",
    "median_b",
    "median",
    "p_sign",
    "p_sign_higher",
    "p_wilcoxon",
    "p_wilcoxon_higher",
    "boot_mean_low",
    "boot_mean_high",
    "boot_median_low",
    "boot_median_high",
)


def compare_points(ds: xr.Dataset, variable: str = "ep_J_final", *, a: str = "dual", b: str = "ce") -> xr.Dataset:
    """Paired comparison of two methods over episodes at every point: ``d_e = variable[a] - variable[b]``.

    Not to be confused with :func:`dualmpc.analysis.report.compare_methods` (the claims of one study).

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep Dataset.
    variable : str
        A per-episode variable over ``method`` or ``model`` (``ep_J_final``, ``ep_post_J_final``, ...).
    a, b : str
        The two methods (or models) compared.

    Returns
    -------
    xarray.Dataset
        Over the point dims: ``mean``, ``ci_low``, ``ci_high`` (95% Student-t interval of the mean
        of ``d_e``), ``wins`` (episodes with ``d_e < 0``), ``n`` (finite ``d_e``), ``median_a``,
        ``median_b``, ``median`` (of ``d_e``), the one-sided p-values of the sign and Wilcoxon
        tests for ``a`` lower (``p_sign``, ``p_wilcoxon``) and higher (``p_sign_higher``,
        ``p_wilcoxon_higher``), the 95% bootstrap intervals ``boot_mean_low``/``_high`` and
        ``boot_median_low``/``_high``, and ``verdict`` (str: "lower", "higher", "no clear
        difference" or mixed, :func:`dualmpc.analysis.report.difference_verdict`); attributes
        ``variable``, ``a``, ``b``. Each point's bootstrap is seeded by the name
        ``"sweep:{variable}:{a}-{b}@{i,j,...}"`` (its index on the grid).
    """
    dim = "model" if "model" in ds[variable].dims else "method"
    x = ds[variable].sel({dim: a}).transpose(..., "episode")
    y = ds[variable].sel({dim: b}).transpose(..., "episode")
    d = (x - y).values
    pshape = d.shape[:-1]
    res = {k: np.full(pshape, np.nan) for k in _NUMBERS}
    verdicts = np.full(pshape, "", dtype=object)
    for idx in np.ndindex(*pshape):
        t = paired_verdict(d[idx], "<", 0.0, name=f"sweep:{variable}:{a}-{b}@{','.join(map(str, idx))}")
        res["mean"][idx], res["ci_low"][idx], res["ci_high"][idx] = t.mean, t.ci_low, t.ci_high
        res["wins"][idx] = float(t.wins)
        res["n"][idx] = float(t.n)
        res["median"][idx] = t.median
        res["p_sign"][idx], res["p_sign_higher"][idx] = t.p_sign, t.p_sign_opposite
        res["p_wilcoxon"][idx], res["p_wilcoxon_higher"][idx] = t.p_wilcoxon, t.p_wilcoxon_opposite
        res["boot_mean_low"][idx], res["boot_mean_high"][idx] = t.boot_mean_low, t.boot_mean_high
        res["boot_median_low"][idx], res["boot_median_high"][idx] = t.boot_median_low, t.boot_median_high
        verdicts[idx] = difference_verdict(t)
        with np.errstate(all="ignore"):
            xa, ya = x.values[idx], y.values[idx]
            res["median_a"][idx] = np.nanmedian(xa) if np.isfinite(xa).any() else np.nan
            res["median_b"][idx] = np.nanmedian(ya) if np.isfinite(ya).any() else np.nan
    pdims = list(x.dims[:-1])
    data: dict[str, Any] = {k: (pdims, val) for k, val in res.items()}
    data["verdict"] = (pdims, verdicts.astype(str))
    out = xr.Dataset(data, coords={c: ds.coords[c] for c in pdims if c in ds.coords})
    out.attrs.update({"variable": variable, "a": a, "b": b})
    return out


def where_dual_beats_ce(ds: xr.Dataset, variable: str = "ep_J_final") -> dict[str, list[Any]]:
    """Points where dual is lower than CE, by :func:`compare_points`.

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep Dataset with the methods ``dual`` and ``ce``.
    variable : str
        The per-episode cost compared.

    Returns
    -------
    dict
        ``"significant"``: points whose verdict (D-CLAIM-STATS) is "lower": the sign and Wilcoxon
        tests reject at 0.05 for dual lower, the median's bootstrap interval is below 0 and the
        mean's t-interval is not above 0; ``"t_interval"``: points whose 95% t-interval of the mean
        of dual - CE is below 0 (the rule before D-CLAIM-STATS used location tests); ``"mean"``:
        points whose mean is below 0. Each entry is the point's coordinate value for a
        one-dimensional sweep, else a dict of them.
    """
    cmp = compare_points(ds, variable)
    pdims = json.loads(ds.attrs["point_dims"])
    out: dict[str, list[Any]] = {"significant": [], "t_interval": [], "mean": []}
    for idx in np.ndindex(*cmp["mean"].shape):
        label: Any = {d: ds[d].values[i].item() for d, i in zip(pdims, idx, strict=True)}
        if len(pdims) == 1:
            label = label[pdims[0]]
        if cmp["verdict"].values[idx] == LOWER:
            out["significant"].append(label)
        if cmp["ci_high"].values[idx] < 0:
            out["t_interval"].append(label)
        if cmp["mean"].values[idx] < 0:
            out["mean"].append(label)
    return out


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "n/a"
    return f"{x:.4g}"


def _p(p: float) -> str:
    if not np.isfinite(p):
        return "n/a"
    return f"{p:.2g}"


def _ranges(ds: xr.Dataset, labels: list[Any]) -> str:
    """Contiguous runs of grid values of a one-dimensional sweep as "[a, b]" pieces."""
    pdims = json.loads(ds.attrs["point_dims"])
    if not labels:
        return "nowhere on this grid"
    if len(pdims) != 1:
        return "; ".join(", ".join(f"{k} = {_label(x)}" for k, x in lab.items()) for lab in labels)
    values = [x.item() for x in ds[pdims[0]].values]
    idx = sorted(values.index(lab) for lab in labels)
    runs: list[list[int]] = []
    for i in idx:
        if runs and i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    parts = []
    for run in runs:
        lo, hi = values[run[0]], values[run[-1]]
        parts.append(f"{pdims[0]} = {_label(lo)}" if lo == hi else f"{pdims[0]} in [{_label(lo)}, {_label(hi)}]")
    return "; ".join(parts) + f" ({len(idx)} of {len(values)} grid values)"


def _divergence_line(ds: xr.Dataset, pdims: list[str], methods: list[str]) -> str:
    """Which points have episodes stopped as diverged (D-DIVERGENCE), with the count per method."""
    if "diverged_step" not in ds:
        return "Diverged episodes: not recorded in this file."
    d = ds["diverged_step"].transpose(*pdims, "method", "episode").values
    hits = []
    for idx in np.ndindex(*d.shape[: len(pdims)]):
        counts = (d[idx] >= 0).sum(axis=-1)
        if counts.any():
            where = ", ".join(f"{dim} = {_label(ds[dim].values[i].item())}" for dim, i in zip(pdims, idx, strict=True))
            per = ", ".join(f"{mth} {int(c)}" for mth, c in zip(methods, counts, strict=True) if c)
            hits.append(f"{where} ({per})")
    if not hits:
        return "Diverged episodes (state beyond study.divergence_bound, D-DIVERGENCE): none."
    return (
        "**Diverged episodes** (state beyond study.divergence_bound, D-DIVERGENCE; stopped and left out of every "
        f"statistic below): {'; '.join(hits)}."
    )


def render_sweep_report(ds: xr.Dataset, *, command: str | None = None) -> str:
    """The text of ``sweep_report.md``: status, a table over points, and where dual beats CE.

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep Dataset (a partial one is labelled so in the status line).
    command : str, optional
        Shown at the top.

    Returns
    -------
    str
        Markdown. The comparison covers the cumulative cost and, when present, the post-learning
        cost; without both ``dual`` and ``ce`` among the methods it is left out.
    """
    pdims = json.loads(ds.attrs["point_dims"])
    methods = [str(x) for x in ds["method"].values]
    lines = ["# dualmpc sweep report", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    status = "complete" if ds.attrs.get("complete") else f"**{ds.attrs.get('partial', 'PARTIAL')}**"
    lines += [
        f"Status: {status}; {ds.attrs['units_done']} of {ds.attrs['units_total']} units, "
        f"{ds.attrs['episodes_done']} of {ds.attrs['episodes_total']} episodes. Config hash `{ds.attrs['config_hash'][:16]}`.",
        f"Swept: {', '.join(json.loads(ds.attrs['swept_fields']))} ({' x '.join(str(ds.sizes[d]) for d in pdims)} points).",
        "",
    ]
    lines += [_divergence_line(ds, pdims, methods), ""]
    if not ("dual" in methods and "ce" in methods):
        lines.append("The comparison of dual and CE needs both methods in study.methods; not evaluated.")
        return "\n".join(lines) + "\n"
    cmp_j = compare_points(ds, "ep_J_final")
    has_post = "ep_post_J_final" in ds
    cmp_p = compare_points(ds, "ep_post_J_final") if has_post else None
    lines += [
        "Statistic: paired over episodes (the same noise drives dual and CE in an episode), d = dual - CE, "
        "mean with a 95% Student-t interval, wins = episodes with d < 0, p = one-sided p-values for d < 0 of the "
        "sign test and the Wilcoxon signed-rank test (sign / Wilcoxon), median of d with its 95% bootstrap "
        f"interval ({stats.BOOTSTRAP_RESAMPLES} resamples), verdict by the rule of the study report "
        f"(D-CLAIM-STATS: 'lower' when both tests give p < {stats.ALPHA:g}, the median's interval is below 0 and "
        "the mean's interval is not above it; 'higher' likewise; 'mixed' when the mean and the location "
        "disagree). Cumulative cost: J_reg at the final "
        "step t = T-1 of the learning phase. Post-learning cost: J_reg of CE MPC (alpha = 0) with the frozen "
        "learned model (D-POST-LEARNING).",
        "",
    ]
    head = [*pdims, "E", "J_reg dual (median)", "J_reg CE (median)", "dual - CE [95% CI]", "median d [boot CI]"]
    head += ["wins", "p sign / W", "verdict"]
    if cmp_p is not None:
        head += ["post dual (median)", "post CE (median)", "post dual - CE [95% CI]", "post median d [boot CI]"]
        head += ["wins ", "p sign / W ", "verdict "]
    head += ["E_par(T) dual", "tr Sigma(T) dual"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for idx in np.ndindex(*cmp_j["mean"].shape):
        sel = dict(zip(pdims, idx, strict=True))
        labels = [_label(ds[d].values[i].item()) for d, i in sel.items()]
        row = [*labels, str(int(ds["episodes_done"].values[idx]))]

        def cell(c: xr.Dataset, idx: tuple[int, ...] = idx) -> list[str]:
            return [
                _fmt(float(c["median_a"].values[idx])),
                _fmt(float(c["median_b"].values[idx])),
                f"{_fmt(float(c['mean'].values[idx]))} [{_fmt(float(c['ci_low'].values[idx]))}, "
                f"{_fmt(float(c['ci_high'].values[idx]))}]",
                f"{_fmt(float(c['median'].values[idx]))} [{_fmt(float(c['boot_median_low'].values[idx]))}, "
                f"{_fmt(float(c['boot_median_high'].values[idx]))}]",
                f"{int(c['wins'].values[idx])}/{int(c['n'].values[idx])}",
                f"{_p(float(c['p_sign'].values[idx]))} / {_p(float(c['p_wilcoxon'].values[idx]))}",
                str(c["verdict"].values[idx]),
            ]

        row += cell(cmp_j)
        if cmp_p is not None:
            row += cell(cmp_p)
        for var in ("ep_E_par_T", "ep_trSigma_T"):
            vals = ds[var].sel({"method": "dual"}).values[idx]
            row.append(_fmt(float(np.nanmedian(vals))) if np.isfinite(vals).any() else "n/a")
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "## Where dual beats CE", ""]
    wj = where_dual_beats_ce(ds, "ep_J_final")
    lines += [
        f"- Cumulative cost (J_reg at T-1), verdict 'lower' (D-CLAIM-STATS): {_ranges(ds, wj['significant'])}.",
        f"  95% t-interval of the mean of dual - CE below 0: {_ranges(ds, wj['t_interval'])}.",
        f"  Mean of dual - CE below 0 (significant or not): {_ranges(ds, wj['mean'])}.",
    ]
    if has_post:
        wp = where_dual_beats_ce(ds, "ep_post_J_final")
        lines += [
            f"- Post-learning cost, verdict 'lower' (D-CLAIM-STATS): {_ranges(ds, wp['significant'])}.",
            f"  95% t-interval of the mean of dual - CE below 0: {_ranges(ds, wp['t_interval'])}.",
            f"  Mean of dual - CE below 0 (significant or not): {_ranges(ds, wp['mean'])}.",
        ]
    return "\n".join(lines) + "\n"
