"""The reproduction report: statistics, verdict rules, rendering."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from dualmpc.analysis.report import (
    HIGHER,
    INCONCLUSIVE,
    LOWER,
    MIXED,
    NO_DIFFERENCE,
    OPPOSITE,
    REPRODUCED,
    SKIPPED,
    _claim,
    difference_verdict,
    evaluate_claims,
    render_markdown,
    render_table,
)
from dualmpc.analysis.stats import paired_verdict
from dualmpc.exceptions import OutOfRangeError
from dualmpc.study.config import paper_config
from dualmpc.study.run import run_study


def test_interval_matches_scipy():
    d = np.random.default_rng(0).normal(1.0, 2.0, 17)
    c = _claim("k", "q", "s", d, ">")
    ci = scipy.stats.ttest_1samp(d, 0.0).confidence_interval(0.95)
    np.testing.assert_allclose([c.ci_low, c.ci_high], [ci.low, ci.high], rtol=1e-12)
    assert c.mean == pytest.approx(d.mean(), rel=1e-15) and c.wins == int(np.sum(d > 0))


@pytest.mark.parametrize(
    ("d", "direction", "threshold", "verdict"),
    [
        (-np.linspace(1.0, 2.0, 12), "<", 0.0, REPRODUCED),
        (np.linspace(1.0, 2.0, 12), "<", 0.0, OPPOSITE),
        (np.array([-1.0, 2.0, -1.5, 1.2] * 3), "<", 0.0, INCONCLUSIVE),
        (np.linspace(0.8, 0.95, 12), ">", 0.5, REPRODUCED),
        (np.array([0.6, 0.4, 0.7, 0.3] * 3), ">", 0.5, INCONCLUSIVE),
        # four episodes, all on the claimed side and a t-interval below 0: the smallest one-sided p of the
        # sign and Wilcoxon tests with 4 episodes is 1/16 > 0.05, so the rule (D-CLAIM-STATS) cannot call it
        (np.array([-1.0, -2.0, -1.5, -1.2]), "<", 0.0, INCONCLUSIVE),
        (np.array([-3.0]), "<", 0.0, INCONCLUSIVE),  # one episode: no interval
        # a heavy tail: the mean is clearly negative (interval below 0) but 5 of 9 episodes are positive
        (np.array([-1000.0] * 4 + [1.0] * 5), "<", 0.0, MIXED),
        # the paper's tr Sigma pattern: 20 of 20 episodes on the claimed side, one tail widens the t-interval
        (np.array([-1e-3] * 10 + [-2e-3] * 9 + [-0.5]) + np.linspace(0, 1e-4, 20), "<", 0.0, REPRODUCED),
    ],
)
def test_verdict_rules(d, direction, threshold, verdict):
    c = _claim("k", "q", "s", d, direction, threshold)
    assert c.verdict == verdict
    t = paired_verdict(d, direction, threshold, name="claim:k")  # the claim is the rule's verdict, in words
    np.testing.assert_array_equal(  # bit-identical (NaN where one episode gives no interval)
        [c.p_sign, c.p_wilcoxon, c.boot_median_low, c.boot_median_high],
        [t.p_sign, t.p_wilcoxon, t.boot_median_low, t.boot_median_high],
    )
    assert {k: c.as_dict()[k] for k in ("p_sign_opposite", "p_wilcoxon_opposite", "ties")} == {
        "p_sign_opposite": t.p_sign_opposite,
        "p_wilcoxon_opposite": t.p_wilcoxon_opposite,
        "ties": t.ties,
    }


def test_comparison_verdicts_follow_the_rule():
    assert difference_verdict(paired_verdict(-np.linspace(1, 2, 12), "<", name="x")) == LOWER
    assert difference_verdict(paired_verdict(np.linspace(1, 2, 12), "<", name="x")) == HIGHER
    assert difference_verdict(paired_verdict([-1.0, 1.0] * 6, "<", name="x")) == NO_DIFFERENCE
    assert difference_verdict(paired_verdict([-1000.0] * 4 + [1.0] * 5, "<", name="x")) == MIXED
    with pytest.raises(OutOfRangeError, match="direction"):
        difference_verdict(paired_verdict([1.0, 2.0], ">", name="x"))


@pytest.fixture(scope="module")
def ds():
    return run_study(paper_config().replace(steps=60, episodes=4))


def test_claims_are_evaluated_on_a_run(ds):
    claims = evaluate_claims(ds)
    keys = [c.key for c in claims]
    for key in ("S_decays", "dual_lower_J", "dual_lower_Epar", "post_dual_lower_J", "S_corr_trSigma"):
        assert key in keys
    by = {c.key: c for c in claims}
    # the statistic is what it says: the final J_reg difference of dual and CE, paired by episode
    J = ds["J_reg"].isel(time=59)
    d = (J.sel({"method": "dual"}) - J.sel({"method": "ce"})).values
    assert by["dual_lower_J"].mean == pytest.approx(d.mean(), rel=1e-12)
    assert by["dual_lower_J"].wins == int(np.sum(d < 0)) and by["dual_lower_J"].episodes == 4
    md = render_markdown(ds, claims, command="dualmpc paper --steps 60 --episodes 4")
    for c in claims:
        assert c.quote in md
    assert "Made by: `dualmpc paper --steps 60 --episodes 4`" in md
    table = render_table(claims)
    assert all(c.key in table for c in claims)
    c = by["dual_lower_J"]
    # the new columns: the one-sided p-values (claimed / other side) and the median's bootstrap interval
    assert f"[{c.boot_median_low:.4g}, {c.boot_median_high:.4g}]" in md and "| p sign | p Wilcoxon |" in md
    assert f"{c.p_sign:.2g} / {c.p_sign_opposite:.2g} | {c.p_wilcoxon:.2g} / {c.p_wilcoxon_opposite:.2g}" in md
    assert "p sign" in table and f"[{c.boot_median_low:.4g}, {c.boot_median_high:.4g}]" in table


PAPER_VERDICTS = {  # dualmpc paper on its defaults (E = 20, T = 100, seed 0): what the rule finds (docs/findings.md)
    "S_decays": REPRODUCED,
    "G_decays": INCONCLUSIVE,
    "S_rises_at_4s": OPPOSITE,
    "S_corr_trSigma": REPRODUCED,
    "S_corr_Morc": REPRODUCED,
    "dual_costlier_early": REPRODUCED,
    "dual_lower_J": OPPOSITE,
    "dual_better_exploitation": OPPOSITE,
    "dual_lower_trSigma": REPRODUCED,
    "dual_lower_Epar": REPRODUCED,
    "dual_lower_Morc": OPPOSITE,
    "post_dual_more_accurate": REPRODUCED,
    "post_dual_lower_J": INCONCLUSIVE,
}


def test_paper_run_verdicts():
    """On the paper's run dual has the lower tr Sigma(T) in 20 of 20 episodes; one tail widens the t-interval."""
    claims = {c.key: c for c in evaluate_claims(run_study(paper_config()))}
    assert {k: c.verdict for k, c in claims.items()} == PAPER_VERDICTS
    tr = claims["dual_lower_trSigma"]
    assert tr.ci_low < 0 < tr.ci_high  # the t-interval alone: inconclusive (the verdict before D-CLAIM-STATS' rule)
    assert tr.wins == tr.episodes == 20 and tr.p_sign == pytest.approx(0.5**20, rel=1e-12)
    assert tr.p_wilcoxon == pytest.approx(0.5**20, rel=1e-12) and tr.boot_median_high < 0


def test_missing_methods_are_skipped_not_invented():
    ds = run_study(paper_config().replace(steps=8, episodes=2, methods=["ce", "oracle"]))
    claims = evaluate_claims(ds)
    assert all(c.verdict == SKIPPED for c in claims)
    assert "not evaluated" in render_markdown(ds, claims)
