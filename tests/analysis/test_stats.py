"""dualmpc.analysis.stats: sign and Wilcoxon tests, bootstrap intervals, the verdict rule (D-CLAIM-STATS)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import scipy.stats

from dualmpc.analysis.stats import (
    BOOTSTRAP_RESAMPLES,
    CLAIMED,
    INCONCLUSIVE,
    MIXED,
    OPPOSITE,
    bootstrap_intervals,
    bootstrap_seed,
    paired_verdict,
    sign_test,
    t_interval,
    wilcoxon_test,
)
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ShapeError

ALT = {"<": "less", ">": "greater"}
FLIP = {"<": ">", ">": "<"}


def _sample(n: int, seed: int, *, ties: bool) -> np.ndarray:
    d = np.random.default_rng(seed).standard_t(3, n) + 0.4
    if ties:
        d = np.round(d, 1)  # ties among |d| and some zeros
    return d


@pytest.mark.parametrize("n", range(5, 31))
@pytest.mark.parametrize("direction", ["<", ">"])
def test_sign_test_equals_binomtest(n, direction):
    for ties in (False, True):
        d = _sample(n, n, ties=ties)
        thr = 0.3 if ties else 0.0  # with ties the threshold is hit exactly by some values
        x = d - thr
        p, p_opp, wins, losses, zeros = sign_test(d, direction, thr)
        below, above = int(np.sum(x < 0)), int(np.sum(x > 0))
        assert zeros == n - below - above and (wins, losses) == ((below, above) if direction == "<" else (above, below))
        m = below + above
        # binomtest sums the same binomial terms; 1e-12 relative leaves room for summation order only
        ref = scipy.stats.binomtest(wins, m, 0.5, alternative="greater").pvalue
        ref_opp = scipy.stats.binomtest(losses, m, 0.5, alternative="greater").pvalue
        np.testing.assert_allclose([p, p_opp], [ref, ref_opp], rtol=1e-12)


@pytest.mark.parametrize("n", range(5, 31))
@pytest.mark.parametrize("direction", ["<", ">"])
def test_wilcoxon_exact_equals_scipy(n, direction):
    d = _sample(n, 100 + n, ties=False)
    p, p_opp, exact = wilcoxon_test(d, direction)
    assert exact
    ref = scipy.stats.wilcoxon(d, alternative=ALT[direction], method="exact").pvalue
    ref_opp = scipy.stats.wilcoxon(d, alternative=ALT[FLIP[direction]], method="exact").pvalue
    # both are sums of the exact null counts over 2^n: equal to rounding
    np.testing.assert_allclose([p, p_opp], [ref, ref_opp], rtol=1e-12)


@pytest.mark.parametrize("n", range(5, 31))
@pytest.mark.parametrize("direction", ["<", ">"])
def test_wilcoxon_with_ties_and_zeros_equals_scipy_normal(n, direction):
    d = _sample(n, 200 + n, ties=True)
    d[0] = 0.3  # at least one zero of d - 0.3
    if np.unique(np.abs(d[d != 0.3] - 0.3)).size == np.sum(d != 0.3):
        d[1] = d[2] = 0.3 + 0.5  # and a tie among the others
    p, p_opp, exact = wilcoxon_test(d, direction, 0.3)
    assert not exact
    kw = {"method": "approx", "zero_method": "wilcox", "correction": False}
    ref = scipy.stats.wilcoxon(d - 0.3, alternative=ALT[direction], **kw).pvalue
    ref_opp = scipy.stats.wilcoxon(d - 0.3, alternative=ALT[FLIP[direction]], **kw).pvalue
    # the same z (tie-corrected variance) through the same normal cdf
    np.testing.assert_allclose([p, p_opp], [ref, ref_opp], rtol=1e-10)


def test_wilcoxon_large_sample_uses_the_normal_approximation():
    d = np.random.default_rng(3).normal(0.1, 1.0, 200)
    p, _, exact = wilcoxon_test(d, ">")
    assert not exact
    ref = scipy.stats.wilcoxon(d, alternative="greater", method="approx", correction=False).pvalue
    np.testing.assert_allclose(p, ref, rtol=1e-10)  # same formula


def test_wilcoxon_exact_at_the_largest_exact_size():
    d = np.random.default_rng(4).normal(0.2, 1.0, 50)
    p, _, exact = wilcoxon_test(d, ">")
    assert exact
    # counts up to 2^50 are exact in float64: the p-value equals scipy's exact one to rounding
    np.testing.assert_allclose(p, scipy.stats.wilcoxon(d, alternative="greater", method="exact").pvalue, rtol=1e-10)


@pytest.mark.parametrize("n", [8, 20, 41])
def test_bootstrap_matches_scipy_percentile_within_resampling_error(n):
    x = np.random.default_rng(n).standard_t(3, n)
    ml, mh, dl, dh = bootstrap_intervals(x, name="check")
    for stat, (lo, hi) in ((np.mean, (ml, mh)), (np.median, (dl, dh))):
        ref = scipy.stats.bootstrap(
            (x,), stat, method="percentile", n_resamples=20000, rng=np.random.default_rng(1)
        ).confidence_interval
        # two Monte Carlo estimates of the same 2.5% / 97.5% quantiles: with 2000 resamples the
        # quantile's standard error is about 0.1 sample standard deviations of the statistic's
        # bootstrap distribution; allow 0.35 of the sample's standard deviation (a median of few
        # points jumps between order statistics)
        tol = 0.35 * np.std(x, ddof=1)
        assert abs(lo - ref.low) < tol and abs(hi - ref.high) < tol


def test_bootstrap_is_reproducible_and_keyed_by_name():
    x = np.random.default_rng(0).normal(size=37)
    a = bootstrap_intervals(x, name="claim:a")
    assert bootstrap_intervals(x.copy(), name="claim:a") == a  # exactly, bit for bit
    bootstrap_intervals(x, name="claim:other")  # drawing for another name does not move it
    assert bootstrap_intervals(x, name="claim:a") == a
    assert bootstrap_intervals(x, name="claim:b") != a
    s1, s2 = bootstrap_seed("claim:a"), bootstrap_seed("claim:a")
    assert s1.entropy == s2.entropy and s1.entropy != bootstrap_seed("claim:b").entropy
    ml, mh, dl, dh = a
    assert ml < np.mean(x) < mh and dl <= np.median(x) <= dh


def test_paired_verdict_is_independent_of_the_order():
    rng = np.random.default_rng(5)
    xs = {k: rng.normal(0.2, 1.0, 20) for k in "abc"}
    first = {k: paired_verdict(v, ">", name=k) for k, v in xs.items()}
    second = {k: paired_verdict(xs[k], ">", name=k) for k in reversed("abc")}
    assert first == second


def test_heavy_tail_with_20_of_20_wins_is_claimed():
    """The paper's tr Sigma pattern: every episode favours the claim, one heavy tail widens the t-interval."""
    rng = np.random.default_rng(7)
    d = -np.abs(rng.normal(1e-3, 3e-4, 20))
    d[3] = -0.4  # one huge (still negative) episode
    t = paired_verdict(d, "<", name="heavy")
    assert t.ci_low < 0 < t.ci_high  # the t-interval alone says inconclusive
    assert t.wins == 20 and t.p_sign == pytest.approx(0.5**20, rel=1e-12) and t.p_wilcoxon == pytest.approx(0.5**20)
    assert t.boot_median_high < 0
    assert t.verdict == CLAIMED


def test_heavy_tail_reversed_is_opposite():
    rng = np.random.default_rng(7)
    d = np.abs(rng.normal(1e-3, 3e-4, 20))
    d[3] = 0.4
    assert paired_verdict(d, "<", name="heavy").verdict == OPPOSITE


@pytest.mark.parametrize("seed", range(5))
def test_symmetric_noise_is_inconclusive(seed):
    d = np.random.default_rng(seed).normal(0.0, 1.0, 20)
    d = np.concatenate([d, -d])  # exactly symmetric about 0
    for direction in ("<", ">"):
        assert paired_verdict(d, direction, name="noise").verdict == INCONCLUSIVE


def test_mean_and_location_disagree_is_mixed():
    # 16 of 20 episodes slightly above 0 (significant by both location tests), 4 far below: mean below 0
    d = np.array([0.1 + 0.01 * i for i in range(16)] + [-50.0, -60.0, -55.0, -45.0])
    t = paired_verdict(d, "<", name="mixed")
    assert t.ci_high < 0  # the mean's interval is on the claimed side ...
    assert t.p_sign_opposite < 0.05 and t.p_wilcoxon_opposite > 0.05  # ... Wilcoxon weighs the tail's ranks
    assert t.verdict == MIXED  # ... most episodes on the other
    # a tail that the location tests outvote: the location says "above", the mean says "below"
    d2 = np.array([0.1 + 0.01 * i for i in range(18)] + [-500.0, -600.0])
    t2 = paired_verdict(np.concatenate([d2, d2, d2]), "<", name="mixed2")
    assert t2.p_sign_opposite < 0.05 and t2.p_wilcoxon_opposite < 0.05 and t2.boot_median_low > 0
    assert t2.ci_high < 0 and t2.verdict == MIXED
    assert paired_verdict(np.concatenate([d2, d2, d2]), ">", name="mixed2").verdict == MIXED  # symmetric


def test_too_few_episodes_for_the_location_tests_is_inconclusive():
    # 4 episodes: the smallest one-sided p of either test is 1/16 > 0.05, whatever the data
    t = paired_verdict([-1.0, -2.0, -1.5, -1.2], "<", name="four")
    assert t.p_sign == pytest.approx(1 / 16) and t.p_wilcoxon == pytest.approx(1 / 16)
    assert t.ci_high < 0 and t.verdict == INCONCLUSIVE
    assert paired_verdict([3.0], "<", name="one").verdict == INCONCLUSIVE
    assert paired_verdict([], "<", name="none").verdict == INCONCLUSIVE


def test_ties_at_the_threshold_are_dropped_and_counted():
    d = np.array([0.5] * 5 + [0.9] * 15 + [np.nan])
    t = paired_verdict(d, ">", 0.5, name="ties")
    assert (t.n, t.ties, t.wins, t.losses) == (20, 5, 15, 0)
    assert t.p_sign == pytest.approx(0.5**15) and not t.wilcoxon_exact
    assert t.as_dict()["ties"] == 5 and t.as_dict()["verdict"] == CLAIMED


def test_bad_input_raises_our_errors():
    with pytest.raises(OutOfRangeError, match="direction"):
        paired_verdict([1.0, 2.0], "<=", name="x")
    with pytest.raises(ShapeError, match="1-D"):
        paired_verdict(np.ones((2, 2)), "<", name="x")
    with pytest.raises(InvalidTypeError, match="name"):
        paired_verdict([1.0, 2.0], "<", name=3)  # type: ignore[arg-type]
    with pytest.raises(OutOfRangeError, match="alpha"):
        paired_verdict([1.0, 2.0], "<", name="x", alpha=0.7)
    with pytest.raises(OutOfRangeError, match="resamples"):
        bootstrap_intervals([1.0, 2.0], name="x", resamples=10)
    assert BOOTSTRAP_RESAMPLES >= 1000


def test_stats_keeps_scipy_stats_out_of_the_import_path():
    code = "import sys, dualmpc.analysis.report, dualmpc.sweep.report; print('scipy.stats' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_large_samples_use_the_order_statistic_interval_of_the_median():
    """Above BOOTSTRAP_MAX_N values: the t-interval and the exact distribution-free interval of the median."""
    from dualmpc.analysis.stats import BOOTSTRAP_MAX_N

    x = np.random.default_rng(3).standard_t(2, BOOTSTRAP_MAX_N + 1001)
    ml, mh, dl, dh = bootstrap_intervals(x, name="big")
    _m, tl, th = t_interval(x)
    assert (ml, mh) == (tl, th)
    xs, n = np.sort(x), x.size
    # brute force: the largest l with P(Bin(n, 1/2) < l) <= 0.025, interval [x_(l), x_(n+1-l)] (1-based)
    cdf = scipy.stats.binom.cdf(np.arange(n), n, 0.5)
    ell = int(np.flatnonzero(cdf <= 0.025)[-1]) + 1  # P(Bin <= l - 1) <= 0.025
    assert (dl, dh) == (xs[ell - 1], xs[n - ell])
    # coverage of the median of the law (0 for Student-t) by such intervals: at least about 95%
    hits = sum(
        bootstrap_intervals(np.random.default_rng(s).standard_t(2, BOOTSTRAP_MAX_N + 1), name="c")[2]
        <= 0.0
        <= bootstrap_intervals(np.random.default_rng(s).standard_t(2, BOOTSTRAP_MAX_N + 1), name="c")[3]
        for s in range(200)
    )
    assert hits >= 180
