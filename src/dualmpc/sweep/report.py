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
import tomllib
from typing import Any

import numpy as np
import xarray as xr

from dualmpc.analysis import stats
from dualmpc.analysis.report import HIGHER, LOWER, difference_verdict
from dualmpc.analysis.stats import WILSON_Z, paired_verdict, wilson_interval
from dualmpc.exceptions import ResultsError
from dualmpc.model.information import max_alpha_stage
from dualmpc.study.config import StudyConfig
from dualmpc.sweep.config import short_value

__all__ = [
    "WILSON_Z",
    "compare_points",
    "is_systems_sweep",
    "render_safety_points",
    "render_sweep_report",
    "render_systems_summary",
    "render_yardstick_points",
    "systems_points",
    "systems_summary",
    "where_dual_beats_ce",
    "wilson_interval",
]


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
        cost; without both ``dual`` and ``ce`` among the methods it is left out. A sweep with
        constraints also gets its safety table (:func:`render_safety_points`).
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
    lines += render_safety_points(ds)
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
    if is_systems_sweep(ds):
        lines += ["", *render_systems_summary(systems_summary(ds))]
    lines += render_yardstick_points(ds)
    return "\n".join(lines) + "\n"


def render_safety_points(ds: xr.Dataset) -> list[str]:
    """The safety section of a sweep with constraints (D-SAFETY): one row per point and method.

    Reads the per-point safety summary of the merged sweep (:mod:`dualmpc.sweep.merge`): the failure
    rate (episodes whose true closed loop violates a state constraint) with its 95% Wilson interval
    (:func:`~dualmpc.analysis.stats.wilson_interval`), the CVaR at level 0.9 of the episodes' largest
    violation (:func:`~dualmpc.analysis.stats.cvar`) and the largest violation.

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep Dataset.

    Returns
    -------
    list of str
        Markdown lines; empty for a sweep without constraints.
    """
    if "failure_rate" not in ds:
        return []
    pdims = json.loads(ds.attrs["point_dims"])
    methods = [str(x) for x in ds["method"].values]
    lines = [
        "## Safety (D-SAFETY)",
        "",
        "Failures: episodes whose true closed loop exceeds a state constraint of the [constraints] section "
        "(episodes that diverged are left out); failure rate with its 95% Wilson interval; CVaR90: the mean of "
        "the worst 10% of the episodes' largest violations.",
        "",
    ]
    head = [*pdims, "method", "failures", "failure rate [95% CI]", "CVaR90 largest violation", "largest violation"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for idx in np.ndindex(*(ds.sizes[d] for d in pdims)):
        labels = [_label(ds[d].values[i].item()) for d, i in zip(pdims, idx, strict=True)]
        for j, mth in enumerate(methods):
            at = (*idx, j)
            K = float(ds["safety_episodes"].values[at])
            if not np.isfinite(K):
                lines.append("| " + " | ".join([*labels, mth, "n/a", "n/a", "n/a", "n/a"]) + " |")
                continue
            rate = (
                f"{_fmt(float(ds['failure_rate'].values[at]))} [{_fmt(float(ds['failure_rate_low'].values[at]))}, "
                f"{_fmt(float(ds['failure_rate_high'].values[at]))}]"
            )
            row = [*labels, mth, f"{int(ds['failure_count'].values[at])}/{int(K)}", rate]
            row += [_fmt(float(ds["violation_cvar90"].values[at])), _fmt(float(ds["violation_max"].values[at]))]
            lines.append("| " + " | ".join(row) + " |")
    return [*lines, ""]


def render_yardstick_points(ds: xr.Dataset) -> list[str]:
    """The sweep report's section on the Bayes-optimal yardstick (D-BAYES-OPTIMAL), when ``bayes_optimal`` ran.

    Per point and method: the paired excess cost ``J_reg(T-1)`` of the method over ``bayes_optimal``
    (:func:`compare_points` with ``b = "bayes_optimal"``: mean, 95% t-interval, the rule's verdict, where
    "higher" means costlier than the optimum) and, for the methods other than CE, the share of the CE gap
    closed, ``(mean J_ce - mean J) / (mean J_ce - mean J_opt)``.
    """
    from dualmpc.analysis.yardstick import KNOWS_TRUTH, YARDSTICK

    methods = [str(x) for x in ds["method"].values]
    if YARDSTICK not in methods:
        return []
    pdims = json.loads(ds.attrs["point_dims"])
    others = [m for m in methods if m != YARDSTICK]
    cmps = {m: compare_points(ds, "ep_J_final", a=m, b=YARDSTICK) for m in others}
    mean_j = ds["ep_J_final"].mean("episode")
    lines = [
        "",
        "## Against the Bayes-optimal controller",
        "",
        "Excess cost J_reg(T-1) of each method over `bayes_optimal`, paired over episodes: mean [95% t-interval] "
        "and the verdict of D-CLAIM-STATS ('higher': costlier than the optimum; 'lower' would mean it beats the "
        "optimum, which only a method that knows the truth may do where the truth is drawn from the prior). "
        "Gap: the share of the CE-to-optimal gap closed.",
        "",
    ]
    head = [*pdims, *(f"{m}{' (knows the truth)' if m in KNOWS_TRUTH else ''}" for m in others)]
    with_gap = [m for m in others if m != "ce" and "ce" in methods]
    head += [f"gap {m}" for m in with_gap]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for idx in np.ndindex(*cmps[others[0]]["mean"].shape):
        sel = dict(zip(pdims, idx, strict=True))
        row = [_label(ds[d].values[i].item()) for d, i in sel.items()]
        for m in others:
            c = cmps[m]
            row.append(
                f"{_fmt(float(c['mean'].values[idx]))} [{_fmt(float(c['ci_low'].values[idx]))}, "
                f"{_fmt(float(c['ci_high'].values[idx]))}] {c['verdict'].values[idx]}"
            )
        for m in with_gap:
            ce, jm, jo = (float(mean_j.sel({"method": k}).values[idx]) for k in ("ce", m, YARDSTICK))
            row.append(_fmt((ce - jm) / (ce - jo)) if ce != jo else "n/a")
        lines.append("| " + " | ".join(row) + " |")
    return lines


# ---- many-systems summary ------------------------------------------------------------------

_PAPER_LEVEL = "alpha = 1 (paper)"


def _point_config(ds: xr.Dataset, idx: tuple[int, ...]) -> Any:
    return StudyConfig.from_dict(tomllib.loads(str(ds["point_config_toml"].values[idx])))


def systems_points(ds: xr.Dataset) -> list[dict[str, Any]]:
    """What each point of a sweep is, for a study over many systems: its system, size and alpha level.

    Read from every point's ``point_config_toml``. Points with the same true system (``A``, ``B``,
    ``sigma_w2``), prior, cost and ``x0`` are one system, numbered in order of first appearance. The
    alpha level is ``alpha / alpha_max`` with ``alpha_max = max_alpha_stage(Sigma_0, Q=Q, R=R,
    sigma_w2=sigma_w2)`` (:func:`dualmpc.model.information.max_alpha_stage`), labelled
    ``"0.5 x max"`` (the ratio to 3 significant digits), or ``"alpha = 1 (paper)"`` where
    ``alpha = 1``.

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep Dataset.

    Returns
    -------
    list of dict
        One per point in ``np.ndindex`` order of the point dims, with ``index`` (the position tuple),
        ``system`` (int), ``n``, ``m``, ``rho`` (spectral radius of ``A``), ``alpha``, ``alpha_max``,
        ``ratio`` and ``level`` (str).
    """
    pdims = json.loads(ds.attrs["point_dims"])
    shape = tuple(ds.sizes[d] for d in pdims)
    keys: dict[str, int] = {}
    out = []
    for idx in np.ndindex(*shape):
        cfg = _point_config(ds, idx)
        system = cfg.system.build()
        _theta0, Sigma0 = cfg.prior.build(system)
        tables = cfg.to_dict()
        key = json.dumps(
            {"system": tables["system"], "prior": tables["prior"], "cost": tables["cost"], "x0": tables["study"]["x0"]},
            sort_keys=True,
        )
        sid = keys.setdefault(key, len(keys))
        amax = float(max_alpha_stage(Sigma0, Q=cfg.cost.Q, R=cfg.cost.R, sigma_w2=system.sigma_w2))
        alpha = float(cfg.study.alpha)
        ratio = alpha / amax if np.isfinite(amax) else 0.0
        level = _PAPER_LEVEL if alpha == 1.0 else f"{float(f'{ratio:.3g}'):g} x max"
        rho = float(np.max(np.abs(np.linalg.eigvals(system.A))))
        out.append({"index": idx, "system": sid, "n": system.n, "m": system.m, "rho": rho, "alpha": alpha,
                    "alpha_max": amax, "ratio": ratio, "level": level})  # fmt: skip
    return out


def is_systems_sweep(ds: xr.Dataset) -> bool:
    """Whether a sweep Dataset covers more than one true system (``system.A``/``system.B`` or the whole table swept)."""
    swept = json.loads(ds.attrs.get("swept_fields", "[]"))
    if not any(f == "system" or f.startswith("system.") for f in swept) or "point_config_toml" not in ds:
        return False
    return len({p["system"] for p in systems_points(ds)}) > 1


def _level_order(label: str) -> tuple[int, float]:
    if label == _PAPER_LEVEL:
        return (1, 0.0)
    return (0, float(label.split(" ")[0]))


def systems_summary(ds: xr.Dataset) -> xr.Dataset:
    """On how many systems dual beats CE, per alpha level and per group of systems.

    A system counts for dual at a level when the verdict of its point's paired comparison of dual - CE
    (:func:`compare_points`, the one rule of D-CLAIM-STATS) is "lower", for CE when it is "higher"; a
    point with fewer than 2 finite episodes (``no_interval``) counts for neither.
    The share ``dual_beats / systems`` has a 95% Wilson interval (:func:`wilson_interval`).

    Parameters
    ----------
    ds : xarray.Dataset
        A sweep Dataset over several systems (e.g. of
        :func:`~dualmpc.sweep.config.many_systems_preset`) with the methods ``dual`` and ``ce``.

    Returns
    -------
    xarray.Dataset
        Over ``measure`` (``"cumulative"``: ``ep_J_final``, J_reg at T-1 of the learning phase;
        ``"post_learning"``: ``ep_post_J_final``, when present), ``level`` (alpha levels, as
        :func:`systems_points`, fractions ascending then alpha = 1) and ``group`` (``"all"``, one
        ``"n=N, m=M"`` per size, ``"stable (rho < 1)"``, ``"unstable (rho >= 1)"``): integer
        ``systems``, ``dual_beats``, ``ce_beats``, ``no_interval``, and ``share``, ``share_low``,
        ``share_high``.

    Raises
    ------
    ResultsError
        Without the methods ``dual`` and ``ce`` or the per-point configs.
    """
    methods = [str(x) for x in ds["method"].values]
    if not ("dual" in methods and "ce" in methods):
        raise ResultsError(f"ds: expected the methods 'dual' and 'ce' in the sweep, found {methods}")
    if "point_config_toml" not in ds:
        raise ResultsError("ds: expected a sweep Dataset with point_config_toml, found none")
    pts = systems_points(ds)
    measures = [("cumulative", "ep_J_final")]
    if "ep_post_J_final" in ds:
        measures.append(("post_learning", "ep_post_J_final"))
    levels = sorted({p["level"] for p in pts}, key=_level_order)
    sizes = sorted({(p["n"], p["m"]) for p in pts})
    groups: list[tuple[str, Any]] = [("all", lambda p: True)]
    groups += [(f"n={n}, m={m}", lambda p, n=n, m=m: (p["n"], p["m"]) == (n, m)) for n, m in sizes]
    groups += [("stable (rho < 1)", lambda p: p["rho"] < 1.0), ("unstable (rho >= 1)", lambda p: p["rho"] >= 1.0)]
    shape = (len(measures), len(levels), len(groups))
    counts = {k: np.zeros(shape, dtype=np.int64) for k in ("systems", "dual_beats", "ce_beats", "no_interval")}
    shares = {k: np.full(shape, np.nan) for k in ("share", "share_low", "share_high")}
    for a, (_name, var) in enumerate(measures):
        cmp = compare_points(ds, var)
        verdict, nfin = cmp["verdict"].values, cmp["n"].values
        for b, level in enumerate(levels):
            for c, (_g, member) in enumerate(groups):
                cell = [p for p in pts if p["level"] == level and member(p)]
                counts["systems"][a, b, c] = len({p["system"] for p in cell})
                counts["dual_beats"][a, b, c] = sum(verdict[p["index"]] == LOWER for p in cell)
                counts["ce_beats"][a, b, c] = sum(verdict[p["index"]] == HIGHER for p in cell)
                counts["no_interval"][a, b, c] = sum(not nfin[p["index"]] >= 2 for p in cell)
                K, x = int(counts["systems"][a, b, c]), int(counts["dual_beats"][a, b, c])
                if K:
                    shares["share"][a, b, c] = x / K
                    shares["share_low"][a, b, c], shares["share_high"][a, b, c] = wilson_interval(x, K)
    dims = ["measure", "level", "group"]
    out = xr.Dataset(
        {k: (dims, val) for k, val in {**counts, **shares}.items()},
        coords={"measure": [m for m, _ in measures], "level": levels, "group": [g for g, _ in groups]},
    )
    out.attrs.update(
        {
            "rule": "a system counts for dual when its paired comparison of dual - CE has the verdict 'lower' "
            "(D-CLAIM-STATS), for CE when 'higher'",
            "share_interval": "95% Wilson score interval",
        }
    )
    return out


def render_systems_summary(summary: xr.Dataset) -> list[str]:
    """The lines of the report's many-systems section from :func:`systems_summary`.

    Parameters
    ----------
    summary : xarray.Dataset
        The output of :func:`systems_summary`.

    Returns
    -------
    list of str
        Markdown: one table per measure, a row per (alpha level, group).
    """
    lines = ["## Over systems", ""]
    lines += [
        "A system counts for dual when the paired comparison of dual - CE at its point has the verdict 'lower' "
        "(sign and Wilcoxon tests and the bootstrap median agree, the mean does not object: D-CLAIM-STATS), for CE "
        "when 'higher'; share = dual / systems with a 95% Wilson interval. Alpha levels are fractions of "
        "each system's largest convex alpha (max_alpha_stage at Sigma_0), and the paper's alpha = 1.",
        "",
    ]
    titles = {"cumulative": "Cumulative cost (J_reg at T-1)", "post_learning": "Post-learning cost"}
    for measure in summary["measure"].values:
        lines += [f"### {titles.get(str(measure), str(measure))}", ""]
        lines += ["| alpha | systems | K | dual beats CE | share [95% CI] | CE beats dual | no interval |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for level in summary["level"].values:
            for group in summary["group"].values:
                cell = summary.sel(measure=measure, level=level, group=group)
                K = int(cell["systems"])
                if K == 0:
                    continue
                share = f"{float(cell['share']):.2f} [{float(cell['share_low']):.2f}, {float(cell['share_high']):.2f}]"
                lines.append(
                    f"| {level} | {group} | {K} | {int(cell['dual_beats'])} | {share} | {int(cell['ce_beats'])} | "
                    f"{int(cell['no_interval'])} |"
                )
        lines.append("")
    return lines
