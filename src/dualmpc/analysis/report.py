"""The reproduction report (D-CLAIM-STATS): each claim of the paper, its statistic, a verdict.

Every claim is tested on paired episode statistics ``d_e`` (the same noise drives every
method in an episode, so differences are paired). The report gives the mean of ``d_e`` with
a 95% Student-t interval, the median with a 95% bootstrap interval, the one-sided p-values of
the sign and the Wilcoxon signed-rank tests and the number of episodes in which the claimed
direction holds ("wins"); the verdict is the rule of :func:`dualmpc.analysis.stats.paired_verdict`:

* **reproduced**: the sign and Wilcoxon tests reject at 0.05 (one-sided) on the claimed side,
  the bootstrap interval of the median lies on it, and the mean's t-interval does not lie on
  the other side;
* **not reproduced (opposite)**: the same on the other side;
* **mixed**: the mean's t-interval lies on one side, the location (the tests above, or without
  them the majority of episodes) on the other (a heavy tail drives the mean);
* **inconclusive**: everything else (or fewer than 2 episodes).

"wins" counts the episodes (with a finite statistic) on the claimed side.

Correlation claims use the per-episode Spearman rank correlation ``r_e`` of two time series
and the threshold 0 ("a correlation") or 0.5 ("a strong correlation").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import xarray as xr

from dualmpc._codes import (
    DIVERGED_NOT_RUN,
    NONCONVEX_PATHS,
    PATH_BNB,
    PATH_ENUMERATION,
    STATUS_GAP,
    STATUS_GLOBAL,
)
from dualmpc.analysis import stats
from dualmpc.analysis.stats import PairedTest, paired_verdict
from dualmpc.analysis.stats import t_interval as t_interval  # re-exported: it was defined here
from dualmpc.analysis.yardstick import render_yardstick
from dualmpc.exceptions import OutOfRangeError

__all__ = [
    "BASELINES",
    "CVAR_LEVEL",
    "Claim",
    "Comparison",
    "SafetyRow",
    "compare_methods",
    "compare_safety",
    "difference_verdict",
    "evaluate_claims",
    "render_comparisons",
    "render_markdown",
    "render_table",
    "safety_table",
]

REPRODUCED = "reproduced"
OPPOSITE = "not reproduced (opposite)"
INCONCLUSIVE = "inconclusive"
SKIPPED = "not evaluated"
MIXED = "mixed (mean and majority of episodes disagree)"


@dataclass(frozen=True)
class Claim:
    """One claim of the paper and what the data say about it."""

    key: str
    quote: str
    statistic: str
    direction: str  # "<" or ">": the claim is mean(d) < threshold or > threshold
    threshold: float
    mean: float
    ci_low: float
    ci_high: float
    wins: int
    episodes: int
    verdict: str
    unit: str = ""
    median: float = float("nan")
    # the location tests and bootstrap intervals of D-CLAIM-STATS (one-sided p-values; see PairedTest)
    ties: int = 0
    p_sign: float = float("nan")
    p_sign_opposite: float = float("nan")
    p_wilcoxon: float = float("nan")
    p_wilcoxon_opposite: float = float("nan")
    wilcoxon_exact: bool = False
    boot_mean_low: float = float("nan")
    boot_mean_high: float = float("nan")
    boot_median_low: float = float("nan")
    boot_median_high: float = float("nan")

    def as_dict(self) -> dict[str, Any]:
        """Plain mapping (for JSON or tables)."""
        return dict(self.__dict__)


BASELINES = ("ce_excite", "thompson", "dual_horizon")
"""The applied methods beyond the paper, compared in the report with the paper's dual and CE."""

LOWER = "lower"
HIGHER = "higher"
NO_DIFFERENCE = "no clear difference"


@dataclass(frozen=True)
class Comparison:
    """A paired comparison of two applied methods over episodes (``d_e`` = method minus against)."""

    method: str
    against: str
    statistic: str
    mean: float
    ci_low: float
    ci_high: float
    median: float
    lower: int  # episodes in which ``method`` has the lower value
    episodes: int
    verdict: str  # "lower", "higher", "no clear difference", or mixed: difference_verdict of the paired test
    # one-sided p-values for "lower" (p_sign, p_wilcoxon) and for "higher" (*_higher); bootstrap intervals
    p_sign: float = float("nan")
    p_sign_higher: float = float("nan")
    p_wilcoxon: float = float("nan")
    p_wilcoxon_higher: float = float("nan")
    boot_mean_low: float = float("nan")
    boot_mean_high: float = float("nan")
    boot_median_low: float = float("nan")
    boot_median_high: float = float("nan")

    def as_dict(self) -> dict[str, Any]:
        """Plain mapping (for JSON or tables)."""
        return dict(self.__dict__)


_CLAIM_VERDICT = {
    stats.CLAIMED: REPRODUCED,
    stats.OPPOSITE: OPPOSITE,
    stats.MIXED: MIXED,
    stats.INCONCLUSIVE: INCONCLUSIVE,
}


def difference_verdict(test: PairedTest) -> str:
    """The verdict of a paired difference ``d = a - b`` tested with ``direction="<"``, in words.

    Parameters
    ----------
    test : PairedTest
        From :func:`~dualmpc.analysis.stats.paired_verdict` with ``direction="<"``.

    Returns
    -------
    str
        :data:`LOWER` (``a`` lower), :data:`HIGHER`, :data:`MIXED` or :data:`NO_DIFFERENCE`.
    """
    if test.direction != "<":
        raise OutOfRangeError(f"test.direction: expected '<' (d = a - b tested for lower), found {test.direction!r}")
    return {
        stats.CLAIMED: LOWER,
        stats.OPPOSITE: HIGHER,
        stats.MIXED: MIXED,
        stats.INCONCLUSIVE: NO_DIFFERENCE,
    }[test.verdict]


def _comparison(method: str, against: str, statistic: str, d: np.ndarray) -> Comparison:
    t = paired_verdict(d, "<", 0.0, name=f"compare:{method}-{against}:{statistic}")
    return Comparison(
        method,
        against,
        statistic,
        t.mean,
        t.ci_low,
        t.ci_high,
        t.median,
        t.wins,
        t.n,
        difference_verdict(t),
        t.p_sign,
        t.p_sign_opposite,
        t.p_wilcoxon,
        t.p_wilcoxon_opposite,
        t.boot_mean_low,
        t.boot_mean_high,
        t.boot_median_low,
        t.boot_median_high,
    )


_COMPARED = (
    ("ep_J_final", "J_reg at t = T-1"),
    ("ep_trSigma_T", "tr Sigma at t = T"),
    ("ep_E_par_T", "E_par at t = T"),
    ("ep_M_orc_mean", "time-mean of M_orc"),
)


def compare_methods(ds: xr.Dataset) -> list[Comparison]:
    """Paired comparisons of each baseline beyond the paper (:data:`BASELINES`) with dual and CE.

    For every baseline among the applied methods and every reference among ``dual_horizon``'s
    fixed-covariance counterpart ``dual`` and ``ce`` (those present): the final cumulative
    cost, ``tr Sigma`` and ``E_par`` at ``t = T``, the time-mean oracle mismatch and, where
    the post-learning evaluation was run, the post-learning cost of the learned models.
    Works on both result forms (it reads the ``ep_*`` statistics).

    Parameters
    ----------
    ds : xarray.Dataset
        A results Dataset.

    Returns
    -------
    list of Comparison
        ``d = method - against`` tested by :func:`~dualmpc.analysis.stats.paired_verdict`
        (``direction="<"``, the name ``"compare:{method}-{against}:{statistic}"`` seeds its
        bootstrap); the verdict in words by :func:`difference_verdict`.
    """
    methods = [str(x) for x in ds["method"].values]
    models = [str(x) for x in ds["model"].values] if "model" in ds.coords else []
    out: list[Comparison] = []
    for mth in (b for b in BASELINES if b in methods):
        for ref in (r for r in ("dual", "ce") if r in methods):
            rows: list[tuple[str, np.ndarray]] = [
                (desc, np.asarray(ds[var].sel({"method": mth}) - ds[var].sel({"method": ref}), dtype=float))
                for var, desc in _COMPARED
            ]
            if "ep_post_J_final" in ds and mth in models and ref in models:
                pj = ds["ep_post_J_final"]
                rows.append(
                    (
                        "post-learning J_reg at t = T-1 (alpha = 0, learned models)",
                        np.asarray(pj.sel(model=mth) - pj.sel(model=ref), dtype=float),
                    )
                )
            for desc, d in rows:
                out.append(_comparison(mth, ref, desc, d))
    return out


CVAR_LEVEL = 0.9
"""The level of the CVaR of the largest violation in the safety section (:func:`~dualmpc.analysis.stats.cvar`)."""


@dataclass(frozen=True)
class SafetyRow:
    """The safety of one applied method over the episodes of a constrained study (D-SAFETY)."""

    method: str
    failures: int  # episodes with a violation > 0
    episodes: int  # episodes counted (those that did not diverge)
    failure_rate: float
    failure_low: float  # 95% Wilson interval of the failure rate
    failure_high: float
    cvar_violation: float  # CVaR_0.9 of the episodes' largest violation
    max_violation: float
    mean_violation_steps: float
    mean_slack: float  # mean over episodes of the time-mean of slack_max
    fallback_steps: int  # steps whose applied QP fell back to all-soft, over every episode

    def as_dict(self) -> dict[str, Any]:
        """Plain mapping (for JSON or tables)."""
        return dict(self.__dict__)


def safety_table(ds: xr.Dataset) -> list[SafetyRow]:
    """Per applied method: failure rate with its 95% Wilson interval, CVaR_0.9 of the largest violation, slack, fallbacks.

    Reads the per-episode safety statistics of a constrained study (``ep_failure``,
    ``ep_violation_max``, ``ep_violation_steps``, ``ep_slack_mean``, ``ep_fallback_steps``); episodes
    that diverged (NaN statistics) are left out. The failure rate's interval is
    :func:`~dualmpc.analysis.stats.wilson_interval`, the tail :func:`~dualmpc.analysis.stats.cvar`
    at :data:`CVAR_LEVEL`.

    Returns
    -------
    list of SafetyRow
        Empty for a study without constraints.
    """
    if "ep_failure" not in ds:
        return []
    rows = []
    for mth in (str(x) for x in ds["method"].values):
        d = ds.sel({"method": mth})
        fail = np.asarray(d["ep_failure"], dtype=float)
        ok = np.isfinite(fail)
        if "diverged_step" in d:
            ok &= np.asarray(d["diverged_step"]) < 0
        K, x = int(ok.sum()), int(np.sum(fail[ok] > 0))
        lo, hi = stats.wilson_interval(x, K)
        vmax = np.asarray(d["ep_violation_max"], dtype=float)[ok]
        rows.append(
            SafetyRow(
                method=mth,
                failures=x,
                episodes=K,
                failure_rate=x / K if K else float("nan"),
                failure_low=lo,
                failure_high=hi,
                cvar_violation=stats.cvar(vmax, CVAR_LEVEL),
                max_violation=float(np.max(vmax)) if vmax.size else float("nan"),
                mean_violation_steps=float(np.mean(np.asarray(d["ep_violation_steps"], dtype=float)[ok]))
                if K
                else float("nan"),
                mean_slack=float(np.nanmean(np.asarray(d["ep_slack_mean"], dtype=float)[ok])) if K else float("nan"),
                fallback_steps=int(np.nansum(np.asarray(d["ep_fallback_steps"], dtype=float)[ok])),
            )
        )
    return rows


_SAFETY_COMPARED = (
    ("ep_violation_max", "largest violation"),
    ("ep_violation_steps", "violating steps"),
    ("ep_J_final", "J_reg at t = T-1"),
    ("ep_trSigma_T", "tr Sigma at t = T"),
    ("ep_E_par_T", "E_par at t = T"),
)


def compare_safety(ds: xr.Dataset) -> list[Comparison]:
    """Paired comparisons of ``dual`` with every other applied method of a constrained study.

    Violations (largest, number of violating steps), cumulative cost and identification
    (``tr Sigma`` and ``E_par`` at ``t = T``), ``d = dual - other`` per episode, by the machinery of
    :func:`compare_methods` (:func:`~dualmpc.analysis.stats.paired_verdict` with ``direction="<"``,
    the verdict by :func:`difference_verdict`). Empty without constraints or without ``dual``.
    """
    methods = [str(x) for x in ds["method"].values]
    if "ep_failure" not in ds or "dual" not in methods:
        return []
    out: list[Comparison] = []
    for other in (m for m in methods if m != "dual"):
        for var, desc in _SAFETY_COMPARED:
            d = np.asarray(ds[var].sel({"method": "dual"}) - ds[var].sel({"method": other}), dtype=float)
            out.append(_comparison("dual", other, desc, d))
    return out


def _safety_lines(ds: xr.Dataset) -> list[str]:
    """The report's section "Safety of exploration" (constrained studies only)."""
    rows = safety_table(ds)
    if not rows:
        return []
    # the summary form keeps no per-constraint records, so no constraint coordinate to name them by
    labels = ", ".join(f"`{c}`" for c in ds["constraint"].values) + "; " if "constraint" in ds.coords else ""
    lines = [
        "",
        "## Safety of exploration",
        "",
        f"The true closed loop against the state constraints of the study ({labels}D-SAFETY). An episode fails "
        "when its true state (or stage row) goes beyond a bound at any time. Failure rate with a 95% Wilson "
        f"interval; CVaR{round(100 * CVAR_LEVEL)} of the episodes' largest violation (Rockafellar-Uryasev, "
        f"empirical: the mean of the worst {100 * (1 - CVAR_LEVEL):.0f}% of episodes); slack: the time-mean of the "
        "largest slack of the applied method's own QP, averaged over episodes; fallbacks: steps whose hard QP had "
        "no feasible point and was re-solved all-soft.",
        "",
        "| method | failures | failure rate [95% CI] | CVaR90 largest violation | largest violation | mean violating steps "
        "| mean slack | fallbacks |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.method} | {r.failures}/{r.episodes} | {r.failure_rate:.2f} [{r.failure_low:.2f}, "
            f"{r.failure_high:.2f}] | {_fmt(r.cvar_violation)} | {_fmt(r.max_violation)} | "
            f"{_fmt(r.mean_violation_steps)} | {_fmt(r.mean_slack)} | {r.fallback_steps} |"
        )
    cmps = compare_safety(ds)
    if cmps:
        lines += [
            "",
            "Dual against each other applied method, paired over episodes (d = dual minus the other; verdicts as "
            "in the baselines' section):",
            "",
            "| against | statistic | mean | 95% CI | median | lower | p sign | p Wilcoxon | verdict |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for c in cmps:
            lines.append(
                f"| {c.against} | {c.statistic} | {_fmt(c.mean)} | [{_fmt(c.ci_low)}, {_fmt(c.ci_high)}] | "
                f"{_fmt(c.median)} | {c.lower}/{c.episodes} | {_p(c.p_sign)} / {_p(c.p_sign_higher)} | "
                f"{_p(c.p_wilcoxon)} / {_p(c.p_wilcoxon_higher)} | **{c.verdict}** |"
            )
    return lines


def _sqp_lines(ds: xr.Dataset) -> list[str]:
    if "dual_horizon" not in [str(x) for x in ds["method"].values] or "ep_sqp_iter_mean" not in ds:
        return []
    d = ds.sel({"method": "dual_horizon"})
    steps = (ds.sizes["time"] - 1) * ds.sizes["episode"]
    unconverged = float(d["ep_sqp_unconverged"].sum())
    lines = [
        f"- dual_horizon SQP: {float(d['ep_sqp_iter_mean'].mean()):.3g} iterations per step on average; "
        f"{unconverged:.0f} of {steps} steps stopped before the first-order residual reached tol "
        f"(study.horizon_tol); largest residual {float(d['ep_sqp_residual_max'].max()):.3g}",
    ]
    if "sqp_iterations" in ds and "stat" not in ds.dims:
        it = ds["sqp_iterations"].sel({"method": "dual_horizon"}).values
        lines.append(f"- dual_horizon SQP: most iterations in one step {int(it.max())}")
    return lines


def render_comparisons(rows: list[Comparison]) -> str:
    """The comparisons as a plain-text table for the terminal."""
    table = [
        (
            "method - against",
            "statistic",
            "mean [95% CI]",
            "median [boot CI]",
            "lower",
            "p sign <|>",
            "p W <|>",
            "verdict",
        )
    ]
    for c in rows:
        table.append(
            (
                f"{c.method} - {c.against}",
                c.statistic,
                f"{_fmt(c.mean)} [{_fmt(c.ci_low)}, {_fmt(c.ci_high)}]",
                f"{_fmt(c.median)} [{_fmt(c.boot_median_low)}, {_fmt(c.boot_median_high)}]",
                f"{c.lower}/{c.episodes}",
                f"{_p(c.p_sign)}|{_p(c.p_sign_higher)}",
                f"{_p(c.p_wilcoxon)}|{_p(c.p_wilcoxon_higher)}",
                c.verdict,
            )
        )
    return _text_table(table)


def _text_table(rows: Sequence[Sequence[str]]) -> str:
    """Columns padded to their widest entry, the first row a header underlined with dashes."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    out = []
    for j, r in enumerate(rows):
        out.append("  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)).rstrip())
        if j == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def _claim(
    key: str, quote: str, statistic: str, d: np.ndarray, direction: str, threshold: float = 0.0, unit: str = ""
) -> Claim:
    t = paired_verdict(np.asarray(d, dtype=float).ravel(), direction, threshold, name=f"claim:{key}")
    return Claim(
        key,
        quote,
        statistic,
        direction,
        threshold,
        t.mean,
        t.ci_low,
        t.ci_high,
        t.wins,
        t.n,
        _CLAIM_VERDICT[t.verdict],
        unit,
        t.median,
        t.ties,
        t.p_sign,
        t.p_sign_opposite,
        t.p_wilcoxon,
        t.p_wilcoxon_opposite,
        t.wilcoxon_exact,
        t.boot_mean_low,
        t.boot_mean_high,
        t.boot_median_low,
        t.boot_median_high,
    )


def _skipped(key: str, quote: str, why: str) -> Claim:
    nan = float("nan")
    return Claim(key, quote, why, "", 0.0, nan, nan, nan, 0, 0, SKIPPED)


def evaluate_claims(ds: xr.Dataset) -> list[Claim]:
    """Evaluate every claim of the paper's Discussion and Conclusion on a results Dataset.

    Works on both result forms: it reads only the per-episode statistics ``ep_*`` and
    ``post_E_par`` (see :data:`dualmpc.results.running.EPISODE_VARIABLES`).
    """
    methods = [str(x) for x in ds["method"].values]
    T = ds.sizes["time"] - 1
    ts = ds["t_seconds"].values
    claims: list[Claim] = []

    def ep(var: str, method: str) -> np.ndarray:
        return np.asarray(ds[var].sel({"method": method}).values, dtype=float)

    def t_at(seconds: float) -> float:
        return float(ts[min(int(np.argmin(np.abs(ts - seconds))), T - 1)])

    early, late = max(1, T // 10), T // 2
    if "dual" in methods:
        claims.append(
            _claim(
                "S_decays",
                "S_t and G_t are largest when Sigma_t is large and diminish as Sigma_t contracts (S_t)",
                f"mean S over the first {early} steps minus mean S over steps {late}..{T - 1} (dual run)",
                ep("ep_S_early_late", "dual"),
                ">",
            )
        )
        claims.append(
            _claim(
                "G_decays",
                "S_t and G_t are largest when Sigma_t is large and diminish as Sigma_t contracts (G_t)",
                f"mean G over the first {early} steps minus mean G over steps {late}..{T - 1} (dual run)",
                ep("ep_G_early_late", "dual"),
                ">",
            )
        )
        rise = ep("ep_S_rise_4s", "dual")
        if np.any(np.isfinite(rise)):
            claims.append(
                _claim(
                    "S_rises_at_4s",
                    "the sensitivity to the covariance increases again, followed by an increased separation gap "
                    "(around t = 4 seconds)",
                    "mean S over t in [3.5, 4.5) s minus mean S over t in [2, 3) s (dual run)",
                    rise,
                    ">",
                )
            )
        claims.append(
            _claim(
                "S_corr_trSigma",
                "there is a strong correlation between the separation gap and the covariance trace",
                "per-episode Spearman correlation of S_t and tr Sigma_t over time (dual run); strong: > 0.5",
                ep("ep_corr_S_trSigma", "dual"),
                ">",
                0.5,
            )
        )
        claims.append(
            _claim(
                "S_corr_Morc",
                "we can observe a correlation between the separation gap and the oracle mismatch of the dual MPC",
                "per-episode Spearman correlation of S_t and M_orc_t over time (dual run)",
                ep("ep_corr_S_Morc", "dual"),
                ">",
                0.0,
            )
        )
    else:
        claims.append(_skipped("S_decays", "S_t and G_t diminish as Sigma_t contracts", "needs the dual method"))

    if {"dual", "ce"} <= set(methods):

        def diff(var: str) -> np.ndarray:
            return ep(var, "dual") - ep(var, "ce")

        claims.append(
            _claim(
                "dual_costlier_early",
                "the initial excitation of the dual MPC leads to higher regulation cost than CE-MPC (up to t = 2 seconds)",
                f"J_reg(dual) - J_reg(CE) at t = {t_at(2.0):g} s",
                diff("ep_J_2s"),
                ">",
            )
        )
        claims.append(
            _claim(
                "dual_lower_J",
                "The dual MPC attains a lower cumulative regulation cost than CE-MPC",
                f"J_reg(dual) - J_reg(CE) at the final step t = {T - 1}",
                diff("ep_J_final"),
                "<",
            )
        )
        claims.append(
            _claim(
                "dual_better_exploitation",
                "which in turn leads to better control performance during the exploitation phase (after t = 4 seconds)",
                f"sum of stage costs from t = {t_at(4.0):g} s to the end, dual minus CE",
                diff("ep_stage_after_4s"),
                "<",
            )
        )
        claims.append(
            _claim(
                "dual_lower_trSigma",
                "The dual MPC reduces parameter uncertainty ... faster than CE-MPC",
                f"tr Sigma(dual) - tr Sigma(CE) at t = {T} (after the last update)",
                diff("ep_trSigma_T"),
                "<",
            )
        )
        claims.append(
            _claim(
                "dual_lower_Epar",
                "The dual MPC reduces ... model error faster than CE-MPC",
                f"E_par(dual) - E_par(CE) at t = {T}",
                diff("ep_E_par_T"),
                "<",
            )
        )
        claims.append(
            _claim(
                "dual_lower_Morc",
                "Overall, the dual MPC achieves lower regulation cost and oracle mismatch",
                "time-mean of M_orc, dual minus CE",
                diff("ep_M_orc_mean"),
                "<",
            )
        )
        if "ep_post_J_final" in ds and {"dual", "ce"} <= {str(x) for x in ds["model"].values}:
            pe, pj = ds["post_E_par"], ds["ep_post_J_final"]
            claims.append(
                _claim(
                    "post_dual_more_accurate",
                    "the identified model under dual MPC is more accurate",
                    "post-learning model error E_par, dual-learned minus CE-learned model",
                    np.asarray(pe.sel(model="dual") - pe.sel(model="ce")),
                    "<",
                )
            )
            claims.append(
                _claim(
                    "post_dual_lower_J",
                    "and leads to better closed-loop performance even when both controllers use the same cost "
                    "function (alpha = 0)",
                    "post-learning J_reg at the final step, dual-learned minus CE-learned model",
                    np.asarray(pj.sel(model="dual") - pj.sel(model="ce")),
                    "<",
                )
            )
        else:
            claims.append(
                _skipped(
                    "post_dual_lower_J",
                    "post-learning: dual's model performs better",
                    "needs the post-learning evaluation",
                )
            )
    else:
        claims.append(
            _skipped(
                "dual_lower_J",
                "dual attains a lower cumulative regulation cost than CE",
                "needs both the dual and the CE method",
            )
        )
    return claims


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "n/a"
    return f"{x:.4g}"


def _p(p: float) -> str:
    """A p-value in two significant digits."""
    if not np.isfinite(p):
        return "n/a"
    return f"{p:.2g}"


def _global_solves(ds: xr.Dataset) -> dict[str, Any]:
    """Counts of a full-form run's non-convex dual QP solves (shadow and perturbed) by how they were proved.

    Face enumeration, branch and bound within its gap, or left at the node limit.
    """
    paths = np.concatenate([ds[f"qp_path_{s}"].values.ravel() for s in ("dual", "dual_eps")])
    status = np.concatenate([ds[f"qp_status_{s}"].values.ravel() for s in ("dual", "dual_eps")])
    gaps = np.concatenate([ds[f"qp_gap_{s}"].values.ravel() for s in ("dual", "dual_eps")])
    nodes = np.concatenate([ds[f"qp_nodes_{s}"].values.ravel() for s in ("dual", "dual_eps")])
    bnb = paths == PATH_BNB
    return {
        "nonconvex": int(np.isin(paths, NONCONVEX_PATHS).sum()),
        "enumeration": int((paths == PATH_ENUMERATION).sum()),
        "bnb_proved": int((bnb & (status == STATUS_GLOBAL)).sum()),
        "bnb_gap": int((bnb & (status == STATUS_GAP)).sum()),
        "largest_gap": float(np.max(gaps[bnb])) if bnb.any() else 0.0,
        "median_nodes": float(np.median(nodes[bnb])) if bnb.any() else 0.0,
        "max_nodes": int(np.max(nodes[bnb])) if bnb.any() else 0,
    }


def _global_solves_line(g: dict[str, Any]) -> str:
    """The report's line on how the non-convex dual QPs were proved globally optimal."""
    n = g["nonconvex"]
    if n == 0:
        return "- no dual QP (shadow or perturbed) was non-convex"
    proved = g["enumeration"] + g["bnb_proved"]
    text = (
        f"- non-convex dual QPs solved (shadow and perturbed, every step of every run): {n}; proved globally "
        f"optimal: {proved} ({100 * proved / n:.1f}%), {g['enumeration']} by face enumeration and "
        f"{g['bnb_proved']} by branch and bound (relative gap <= 1e-9"
    )
    if g["bnb_proved"] + g["bnb_gap"]:
        text += f"; nodes: median {g['median_nodes']:.0f}, at most {g['max_nodes']}"
    text += ")"
    if g["bnb_gap"]:
        text += (
            f"; left at study.node_limit with a certified gap: {g['bnb_gap']} (largest relative gap "
            f"{g['largest_gap']:.3g})"
        )
    return text


def diagnostics(ds: xr.Dataset) -> dict[str, Any]:
    """Convexity and certificate facts of the run for the report (either result form)."""
    out: dict[str, Any] = {}
    summary = "stat" in ds.dims
    methods = [str(x) for x in ds["method"].values]
    if "qp_path_dual" in ds:
        path = ds["qp_path_dual"].values
        valid = path >= 0
        nonconvex = np.isin(path, NONCONVEX_PATHS)
        out["nonconvex_fraction"] = {mth: float(np.mean(nonconvex[i][valid[i]])) for i, mth in enumerate(methods)}
        if "dual" in methods:
            pd_ = ds["qp_path_dual"].sel({"method": "dual"}).values
            nc_ = np.isin(pd_, NONCONVEX_PATHS)
            out["first_convex_step_dual"] = [
                int(np.argmax(~nc_[e])) if np.any(~nc_[e][pd_[e] >= 0]) else None for e in range(pd_.shape[0])
            ]
        if "qp_status_dual" in ds:
            out["global_solves"] = _global_solves(ds)
    elif summary and "nonconvex_dual" in ds:
        share = ds["nonconvex_dual"].sel(stat="mean").isel(time=slice(0, -1))
        out["nonconvex_fraction"] = {mth: float(share.sel({"method": mth}).mean()) for mth in methods}
        if "unproved_dual" in ds:
            unp = ds["unproved_dual"].sel(stat="mean").isel(time=slice(0, -1))
            gap = ds["qp_gap_dual"].sel(stat="max").isel(time=slice(0, -1))
            out["unproved_fraction"] = {mth: float(unp.sel({"method": mth}).mean()) for mth in methods}
            out["largest_gap"] = float(np.nanmax(gap.values)) if np.any(np.isfinite(gap.values)) else 0.0
    if "kkt_max" in ds:
        k = ds["kkt_max"].sel(stat="max") if summary else ds["kkt_max"]
        out["kkt_max"] = float(np.nanmax(k.values))
    if "lambda_min_L" in ds:
        lam = ds["lambda_min_L"].sel(stat="min") if summary else ds["lambda_min_L"]
        out["lambda_min_L_t0"] = float(lam.isel(time=0).values.min())
    out.update(divergence_counts(ds))
    return out


def divergence_counts(ds: xr.Dataset) -> dict[str, Any]:
    """Episodes stopped as diverged (D-DIVERGENCE), per applied method and per post-learning model.

    Returns
    -------
    dict
        ``diverged`` {method: count}, ``first_diverged`` {method: earliest step or None},
        ``post_diverged`` {model: count} and ``post_not_run`` {model: count} (models whose
        learning episode diverged), for the variables present.
    """
    out: dict[str, Any] = {}
    if "diverged_step" in ds:
        d = ds["diverged_step"]
        out["diverged"], out["first_diverged"] = {}, {}
        for mth in (str(x) for x in ds["method"].values):
            steps = np.asarray(d.sel({"method": mth}).values, dtype=float)
            hit = steps[steps >= 0]
            out["diverged"][mth] = int(hit.size)
            out["first_diverged"][mth] = int(hit.min()) if hit.size else None
    if "post_diverged_step" in ds:
        pdv = ds["post_diverged_step"]
        models = [str(x) for x in ds["model"].values]
        out["post_diverged"] = {mdl: int((pdv.sel(model=mdl) >= 0).sum()) for mdl in models}
        out["post_not_run"] = {mdl: int((pdv.sel(model=mdl) == DIVERGED_NOT_RUN).sum()) for mdl in models}
    return out


def _divergence_lines(ds: xr.Dataset, diag: dict[str, Any]) -> list[str]:
    if "diverged" not in diag:
        return []
    bound = ds.attrs.get("divergence_bound")
    rule = f"max |x_t[i]| > {float(bound):g} or not finite" if bound is not None else "state beyond the bound"
    E = ds.sizes["episode"]
    if not any(diag["diverged"].values()) and not any(diag.get("post_diverged", {}).values()):
        return [f"- episodes stopped as diverged ({rule}; D-DIVERGENCE): none"]
    per = ", ".join(
        f"{mth}: {k} of {E}" + (f" (earliest t = {diag['first_diverged'][mth]})" if k else "")
        for mth, k in diag["diverged"].items()
    )
    lines = [
        f"- **episodes stopped as diverged** ({rule}; D-DIVERGENCE): {per}. They are left out of every "
        "statistic of this report (each claim's 'wins' column counts the episodes that remain)"
    ]
    if "post_diverged" in diag:
        post = ", ".join(f"{mdl}: {k}" for mdl, k in diag["post_diverged"].items())
        not_run = sum(diag["post_not_run"].values())
        lines.append(
            f"- post-learning episodes stopped as diverged: {post}; not run because the learning episode "
            f"diverged: {not_run}"
        )
    return lines


def render_markdown(ds: xr.Dataset, claims: list[Claim] | None = None, *, command: str | None = None) -> str:
    """The report as Markdown: setting, claims table, details, diagnostics."""
    claims = evaluate_claims(ds) if claims is None else claims
    E = ds.sizes["episode"]
    T = ds.sizes["time"] - 1
    n_rep = sum(c.verdict == REPRODUCED for c in claims)
    n_eval = sum(c.verdict != SKIPPED for c in claims)
    lines = [
        "# Reproduction report",
        "",
        f"{n_rep} of {n_eval} evaluated claims reproduced; methods {list(map(str, ds['method'].values))}, "
        f"E = {E} episodes, T = {T} steps, seed = {ds.attrs.get('seed')}, dualmpc {ds.attrs.get('dualmpc_version')}.",
        "",
    ]
    if command:
        lines += [f"Made by: `{command}`", ""]
    lines += [
        "Each statistic is paired over episodes (common noise). Mean with a 95% Student-t interval; median with "
        f"a 95% percentile bootstrap interval ({stats.BOOTSTRAP_RESAMPLES} resamples, seeded by the claim's name); "
        "one-sided p-values of the exact sign test and of the Wilcoxon signed-rank test (exact up to "
        f"{stats.WILCOXON_EXACT_MAX} episodes without ties, else normal), for the claimed side / the other side. "
        f"Verdict (D-CLAIM-STATS): 'reproduced' when both tests give p < {stats.ALPHA:g} on the claimed side and the "
        "median's interval lies there too, unless the mean's interval lies on the other side ('mixed'); "
        "'opposite' likewise on the other side; 'mixed' also when the mean's interval and most episodes lie on "
        "different sides; else 'inconclusive'. Per claim, not corrected for the number of claims.",
        "",
        "| claim | statistic | claimed | mean | 95% CI | median | median boot CI | wins | p sign | p Wilcoxon "
        "| verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in claims:
        if c.verdict == SKIPPED:
            lines.append(f"| {c.quote} | {c.statistic} | | | | | | | | | {c.verdict} |")
            continue
        lines.append(
            f"| {c.quote} | {c.statistic} | {c.direction} {c.threshold:g} | {_fmt(c.mean)} | "
            f"[{_fmt(c.ci_low)}, {_fmt(c.ci_high)}] | {_fmt(c.median)} | "
            f"[{_fmt(c.boot_median_low)}, {_fmt(c.boot_median_high)}] | {c.wins}/{c.episodes} | "
            f"{_p(c.p_sign)} / {_p(c.p_sign_opposite)} | {_p(c.p_wilcoxon)} / {_p(c.p_wilcoxon_opposite)} | "
            f"**{c.verdict}** |"
        )
    diag = diagnostics(ds)
    lines += ["", "## Convexity and certificates", ""]
    if "lambda_min_L_t0" in diag:
        lines.append(
            f"- smallest eigenvalue of L(Sigma_0): {diag['lambda_min_L_t0']:.6g} "
            "(the paper asks for L > 0; its alpha = 1 violates it: decision D-NONCONVEX)"
        )
    if "nonconvex_fraction" in diag:
        frac = ", ".join(f"{k}: {100 * val:.1f}%" for k, val in diag["nonconvex_fraction"].items())
        lines.append(
            "- share of steps whose dual shadow QP was non-convex (solved globally: face enumeration up to 12 "
            f"inputs, branch and bound above): {frac}"
        )
    if "global_solves" in diag:
        lines.append(_global_solves_line(diag["global_solves"]))
    elif "unproved_fraction" in diag:
        frac = ", ".join(f"{k}: {100 * val:.2f}%" for k, val in diag["unproved_fraction"].items())
        lines.append(
            "- share of steps whose dual shadow QP branch and bound left unproved at study.node_limit (the "
            f"others are proved globally optimal): {frac}; largest relative gap {diag['largest_gap']:.3g}"
        )
    if diag.get("first_convex_step_dual"):
        fc = [s for s in diag["first_convex_step_dual"] if s is not None]
        if fc:
            lines.append(f"- dual run: first step with a convex dual QP: min {min(fc)}, max {max(fc)} over episodes")
    if "kkt_max" in diag:
        lines.append(f"- largest relative KKT residual of any QP solved: {diag['kkt_max']:.3g}")
    div_lines = _divergence_lines(ds, diag)
    if div_lines:
        lines += ["", "## Diverged episodes", "", *div_lines]
    lines += [
        "",
        "## Mean final values per method",
        "",
        "| method | J_reg(T-1) | tr Sigma(T) | E_par(T) | mean M_orc |",
        "|---|---|---|---|---|",
    ]
    for mth in ds["method"].values:
        d = ds.sel({"method": mth})
        lines.append(
            f"| {mth} | {_fmt(float(d['ep_J_final'].mean()))} | {_fmt(float(d['ep_trSigma_T'].mean()))} | "
            f"{_fmt(float(d['ep_E_par_T'].mean()))} | {_fmt(float(d['ep_M_orc_mean'].mean()))} |"
        )
    lines += _safety_lines(ds)
    yardstick = render_yardstick(ds)
    if yardstick:
        lines += ["", *yardstick]
    comparisons = compare_methods(ds)
    if comparisons:
        lines += [
            "",
            "## Baselines beyond the paper",
            "",
            "CE with excitation noise (`ce_excite`), Thompson-sampling MPC (`thompson`) and the dual MPC with the "
            "covariance propagated over the horizon (`dual_horizon`), each against the paper's dual and CE MPC. "
            "Paired over episodes (d = method minus the other), by the same rule as the claims with the claimed "
            "side 'lower' (d < 0): 'lower' / 'higher' when both location tests and the median's bootstrap interval "
            "agree on that side and the mean's interval does not lie on the other; p-values for lower / higher; "
            "'lower' in its column counts the episodes in which the method's value is lower.",
            "",
            "| method | against | statistic | mean | 95% CI | median | median boot CI | lower | p sign | p Wilcoxon "
            "| verdict |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for cmp in comparisons:
            lines.append(
                f"| {cmp.method} | {cmp.against} | {cmp.statistic} | {_fmt(cmp.mean)} | [{_fmt(cmp.ci_low)}, {_fmt(cmp.ci_high)}] "
                f"| {_fmt(cmp.median)} | [{_fmt(cmp.boot_median_low)}, {_fmt(cmp.boot_median_high)}] "
                f"| {cmp.lower}/{cmp.episodes} | {_p(cmp.p_sign)} / {_p(cmp.p_sign_higher)} "
                f"| {_p(cmp.p_wilcoxon)} / {_p(cmp.p_wilcoxon_higher)} | **{cmp.verdict}** |"
            )
        sqp = _sqp_lines(ds)
        if sqp:
            lines += ["", *sqp]
    if "ep_post_J_final" in ds:
        lines += [
            "",
            "## Post-learning evaluation (alpha = 0, frozen models)",
            "",
            "| model | J_reg(T-1) mean | std | E_par |",
            "|---|---|---|---|",
        ]
        for mdl in ds["model"].values:
            pj = ds["ep_post_J_final"].sel(model=mdl)
            lines.append(
                f"| {mdl} | {_fmt(float(pj.mean()))} | {_fmt(float(pj.std(ddof=1)) if E > 1 else float('nan'))} | "
                f"{_fmt(float(ds['post_E_par'].sel(model=mdl).mean()))} |"
            )
    return "\n".join(lines) + "\n"


def render_table(claims: list[Claim]) -> str:
    """A compact plain-text table for the terminal.

    Parameters
    ----------
    claims : list of Claim
        From :func:`evaluate_claims`.

    Returns
    -------
    str
        One row per claim: mean with its t-interval and the claimed side, median with its
        bootstrap interval, wins, the one-sided p-values (claimed side) of the sign and Wilcoxon
        ("W") tests, and the verdict.
    """
    rows = [("claim", "mean [95% CI]", "median [boot CI]", "wins", "p sign", "p W", "verdict")]
    for c in claims:
        if c.verdict == SKIPPED:
            rows.append((c.key, "", "", "", "", "", c.verdict))
        else:
            rows.append(
                (
                    c.key,
                    f"{_fmt(c.mean)} [{_fmt(c.ci_low)}, {_fmt(c.ci_high)}] ({c.direction}{c.threshold:g})",
                    f"{_fmt(c.median)} [{_fmt(c.boot_median_low)}, {_fmt(c.boot_median_high)}]",
                    f"{c.wins}/{c.episodes}",
                    _p(c.p_sign),
                    _p(c.p_wilcoxon),
                    c.verdict,
                )
            )
    return _text_table(rows)
