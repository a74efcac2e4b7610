"""The reproduction report: statistics, verdict rules, rendering."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from dualmpc.analysis.report import (
    INCONCLUSIVE,
    MIXED,
    OPPOSITE,
    REPRODUCED,
    SKIPPED,
    _claim,
    evaluate_claims,
    render_markdown,
    render_table,
)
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
        (np.array([-1.0, -2.0, -1.5, -1.2]), "<", 0.0, REPRODUCED),
        (np.array([1.0, 2.0, 1.5, 1.2]), "<", 0.0, OPPOSITE),
        (np.array([-1.0, 2.0, -1.5, 1.2]), "<", 0.0, INCONCLUSIVE),
        (np.array([0.9, 0.8, 0.95, 0.85]), ">", 0.5, REPRODUCED),
        (np.array([0.6, 0.4, 0.7, 0.3]), ">", 0.5, INCONCLUSIVE),
        (np.array([-3.0]), "<", 0.0, INCONCLUSIVE),  # one episode: no interval
        # a heavy tail: the mean is clearly negative (interval below 0) but 5 of 9 episodes are positive
        (np.array([-1000.0] * 4 + [1.0] * 5), "<", 0.0, MIXED),
    ],
)
def test_verdict_rules(d, direction, threshold, verdict):
    assert _claim("k", "q", "s", d, direction, threshold).verdict == verdict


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


def test_missing_methods_are_skipped_not_invented():
    ds = run_study(paper_config().replace(steps=8, episodes=2, methods=["ce", "oracle"]))
    claims = evaluate_claims(ds)
    assert all(c.verdict == SKIPPED for c in claims)
    assert "not evaluated" in render_markdown(ds, claims)
