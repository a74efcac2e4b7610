"""Every method against the Bayes-optimal controller (decision D-BAYES-OPTIMAL): excess cost and the CE gap closed.

In a study that applies ``bayes_optimal`` (:mod:`dualmpc.study.bayes`), each other method's paired excess cost
over it, ``d_e = J_method,e - J_bayes,e`` (``ep_J_final``: ``J_reg`` at ``t = T - 1``; the same noise and, with
``study.true_model = "prior"``, the same drawn truth in an episode), is tested by the one rule of D-CLAIM-STATS
(:func:`dualmpc.analysis.stats.paired_verdict`, claimed direction ``>``: the method costs more than the optimum).
"opposite" would mean a method beats the Bayes-optimal controller, which on a prior-drawn study only the
``oracle`` (it knows the truth) may do.

The share of the CE-to-optimal gap a method closes is ``(mean J_ce - mean J_method) / (mean J_ce - mean J_bayes)``
over the episodes where all three are finite: 0 for CE, 1 for the optimum. Its 95% interval is the percentile
bootstrap of that ratio over episodes (paired resampling, seeded by the method's name as in D-CLAIM-STATS) up to
:data:`~dualmpc.analysis.stats.BOOTSTRAP_MAX_N` episodes, the delta method's normal interval above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.special
import xarray as xr

from dualmpc.analysis.stats import (
    BOOTSTRAP_MAX_N,
    BOOTSTRAP_RESAMPLES,
    PairedTest,
    bootstrap_seed,
    paired_verdict,
)
from dualmpc.study.config import StudyConfig

__all__ = ["YARDSTICK", "ExcessCost", "excess_costs", "gap_share", "policy_curves", "render_yardstick"]

YARDSTICK = "bayes_optimal"
"""The applied method every other one is measured against."""

KNOWS_TRUTH = ("oracle",)
"""Methods that use the true model (not competitors of the yardstick)."""


@dataclass(frozen=True)
class ExcessCost:
    """One method against the yardstick: the paired test of its excess cost and the share of the CE gap it closes."""

    method: str
    test: PairedTest
    gap_share: float
    gap_low: float
    gap_high: float


def gap_share(j_ce: np.ndarray, j_m: np.ndarray, j_opt: np.ndarray, *, name: str) -> tuple[float, float, float]:
    """``(mean J_ce - mean J_m) / (mean J_ce - mean J_opt)`` and its 95% interval (module docstring).

    The three arrays are per episode, paired; episodes where one is not finite are left out.
    """
    ok = np.isfinite(j_ce) & np.isfinite(j_m) & np.isfinite(j_opt)
    a, b, c = (np.asarray(x, dtype=float)[ok] for x in (j_ce, j_m, j_opt))
    n = a.size
    nan = float("nan")
    if n < 2 or a.mean() == c.mean():
        return nan, nan, nan
    share = float((a.mean() - b.mean()) / (a.mean() - c.mean()))
    if n <= BOOTSTRAP_MAX_N:
        rng = np.random.Generator(np.random.PCG64(bootstrap_seed(name)))
        idx = rng.integers(0, n, size=(BOOTSTRAP_RESAMPLES, n))
        num = a[idx].mean(axis=1) - b[idx].mean(axis=1)
        den = a[idx].mean(axis=1) - c[idx].mean(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            boot = num / den
        lo, hi = np.quantile(boot[np.isfinite(boot)], [0.025, 0.975])
        return share, float(lo), float(hi)
    # the delta method for a ratio of paired means
    num, den = a - b, a - c
    g_num, g_den = 1.0 / den.mean(), -num.mean() / den.mean() ** 2
    var = np.var(g_num * num + g_den * den, ddof=1) / n
    half = float(scipy.special.ndtri(0.975) * np.sqrt(var))
    return share, share - half, share + half


def excess_costs(ds: xr.Dataset, variable: str = "ep_J_final") -> list[ExcessCost]:
    """Each applied method but the yardstick against ``bayes_optimal`` (empty when it was not applied)."""
    methods = [str(m) for m in ds["method"].values]
    if YARDSTICK not in methods:
        return []
    J = {m: np.asarray(ds[variable].sel({"method": m}).values, dtype=float) for m in methods}
    out = []
    for m in methods:
        if m == YARDSTICK:
            continue
        test = paired_verdict(J[m] - J[YARDSTICK], ">", 0.0, name=f"yardstick:{variable}:{m}")
        if "ce" in J and m != "ce":
            share = gap_share(J["ce"], J[m], J[YARDSTICK], name=f"yardstick-gap:{variable}:{m}")
        else:
            share = (0.0, 0.0, 0.0) if m == "ce" else (float("nan"),) * 3
        out.append(ExcessCost(m, test, *share))
    return out


def _fmt(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.4g}"


def render_yardstick(ds: xr.Dataset) -> list[str]:
    """The report's section on the Bayes-optimal yardstick (Markdown lines; none without ``bayes_optimal``)."""
    rows = excess_costs(ds)
    if not rows:
        return []
    prior = ds.attrs.get("true_model") == "prior"
    opt = np.asarray(ds["ep_J_final"].sel({"method": YARDSTICK}).values, dtype=float)
    lines = [
        "## Against the Bayes-optimal controller",
        "",
        f"`bayes_optimal` (the DP of D-BAYES-OPTIMAL) has mean J_reg(T-1) {_fmt(float(np.nanmean(opt)))}. "
        "Excess cost d = J(method) - J(bayes_optimal), paired over episodes "
        + (
            "(each episode's truth drawn from the prior, so the means estimate Bayes risks; "
            "'cheaper' would mean a method beats the optimum, which only one that knows the truth may do)."
            if prior
            else "(one fixed true system: a method may beat the Bayes-optimal controller on it, which minimises "
            "the cost averaged over the prior, not on one system; see D-TRUE-MODEL)."
        )
        + " Share of the CE gap closed: (mean J_ce - mean J) / (mean J_ce - mean J_opt), 95% bootstrap interval.",
        "",
        "| method | excess mean | 95% CI | median | p sign / p Wilcoxon | more costly in | verdict | CE gap closed [95% CI] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    words = {"claimed": "costlier", "opposite": "cheaper", "mixed": "mixed", "inconclusive": "no clear difference"}
    for r in rows:
        t = r.test
        note = " (knows the truth)" if r.method in KNOWS_TRUTH else ""
        lines.append(
            f"| {r.method}{note} | {_fmt(t.mean)} | [{_fmt(t.ci_low)}, {_fmt(t.ci_high)}] | {_fmt(t.median)} | "
            f"{t.p_sign:.2g} / {t.p_wilcoxon:.2g} | {t.wins}/{t.n} | {words.get(t.verdict, t.verdict)} | "
            f"{_fmt(r.gap_share)} [{_fmt(r.gap_low)}, {_fmt(r.gap_high)}] |"
        )
    return lines


def policy_curves(
    cfg: StudyConfig, *, t: int = 0, s2_factors: tuple[float, ...] = (1.0, 0.1, 0.01), points: int = 121
) -> xr.Dataset:
    """The first inputs of ``bayes_optimal``, CE MPC and dual MPC over the state, at a few beliefs.

    For the study ``cfg`` (which must pose the problem of ``bayes_optimal``): at stage ``t``, gain mean
    the prior's ``mu0`` and gain variances ``s2_0 * s2_factors``, the input of each controller over
    ``x`` in ``[-x_max, x_max]`` of the DP grid (``points`` states). CE and dual MPC get the belief
    ``theta = [a, mu0]``, ``Sigma = diag(Sigma_0[0, 0], s2)``, their horizon, weights and (dual) ``alpha``
    and non-convexity option of ``cfg``. Where probing happens: where the DP's input leaves CE's.

    Returns
    -------
    xarray.Dataset
        ``u`` (controller, s2, x), coordinates ``controller`` (``bayes_optimal``, ``ce``, ``dual``),
        ``s2``, ``x``; attributes ``mu``, ``t``, ``alpha``.
    """
    from dualmpc.model.belief import Belief
    from dualmpc.policies.mpc import CEPolicy, DualPolicy
    from dualmpc.study.bayes import bayes_solution

    problem, grid = cfg.bayes_solution_inputs()
    sol = bayes_solution(problem, grid)
    system, cost = cfg.system.build(), cfg.cost.build()
    theta0, Sigma0 = cfg.prior.build(system)
    mu0, s2_0 = float(theta0[1]), float(Sigma0[1, 1])
    xs = np.linspace(-grid.x_max, grid.x_max, points)
    s2s = s2_0 * np.asarray(s2_factors, dtype=float)
    ce = CEPolicy(cost)
    dual = DualPolicy(cost, alpha=cfg.study.alpha, sigma_w2=system.sigma_w2, nonconvex=cfg.study.nonconvex)  # type: ignore[arg-type]
    u = np.empty((3, s2s.size, points))
    for j, s2 in enumerate(s2s):
        u[0, j] = sol.policy(t, xs, np.full(points, mu0), np.full(points, s2))
        theta = np.broadcast_to(np.array([problem.a, mu0]), (points, 2))
        Sig = np.broadcast_to(np.diag([float(Sigma0[0, 0]), s2]), (points, 2, 2))
        belief = Belief(theta, Sig, 1)
        u[1, j] = ce(xs[:, None], belief).u[:, 0]
        u[2, j] = dual(xs[:, None], belief).u[:, 0]
    return xr.Dataset(
        {"u": (("controller", "s2", "x"), u)},
        coords={"controller": ["bayes_optimal", "ce", "dual"], "s2": s2s, "x": xs},
        attrs={"mu": mu0, "t": int(t), "alpha": float(cfg.study.alpha)},
    )
