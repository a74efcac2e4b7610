"""Summary form: statistics over episodes merged chunk by chunk; per-episode claim statistics."""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.analysis.report import evaluate_claims
from dualmpc.cli import main
from dualmpc.results.episodes import episode_statistics
from dualmpc.results.io import read_results
from dualmpc.results.running import RunningSummary
from dualmpc.results.schema import STATS
from dualmpc.study.config import paper_config
from dualmpc.study.run import run_study


def test_running_summary_matches_numpy_over_chunks():
    rng = np.random.default_rng(5)
    data = np.concatenate([rng.lognormal(0, 2, (3000, 4)), -rng.lognormal(-3, 1, (2000, 4)), np.zeros((400, 4))])
    rng.shuffle(data)
    data[7, 1] = np.nan  # skipped, not counted
    rs = RunningSummary((4,))
    for chunk in np.array_split(data, 9):
        rs.update(chunk)
    out = dict(zip(STATS, rs.result(), strict=True))
    ok = ~np.isnan(data)
    ref = np.where(ok, data, np.nan)
    # exact statistics: rounding only
    np.testing.assert_allclose(out["mean"], np.nanmean(ref, 0), rtol=1e-12)
    np.testing.assert_allclose(out["std"], np.nanstd(ref, 0, ddof=1), rtol=1e-12)
    np.testing.assert_array_equal(out["min"], np.nanmin(ref, 0))
    np.testing.assert_array_equal(out["max"], np.nanmax(ref, 0))
    for q in (5, 25, 50, 75, 95):
        exact = np.nanquantile(ref, q / 100, axis=0)
        # histogram estimate: within one bin (40 per decade, a factor 10**(1/40) = 1.06) of the empirical quantile
        np.testing.assert_allclose(out[f"q{q:02d}"], exact, rtol=0.06)


def test_running_summary_zero_bin_and_single_episode():
    rs = RunningSummary((2,))
    rs.update(np.array([[0.0, 3.0]]))
    out = dict(zip(STATS, rs.result(), strict=True))
    assert out["q50"][0] == 0.0 and out["std"][0] == 0.0 and out["mean"][1] == 3.0
    assert out["q50"][1] == 3.0  # clipped to the exact min/max


@pytest.fixture(scope="module")
def runs():
    cfg = paper_config().replace(episodes=24, steps=40)
    return (
        cfg,
        run_study(cfg),
        run_study(cfg, summary=True, chunk_episodes=5),
        run_study(cfg, summary=True, chunk_episodes=24),
    )


def test_summary_agrees_with_full_traces(runs):
    _cfg, full, s5, _s24 = runs
    T = 40
    for name in ("J_reg", "S", "G", "M_orc", "stage_cost"):
        np.testing.assert_allclose(
            s5[name].sel(stat="mean").values[:, :T], full[name].mean("episode").values[:, :T], rtol=1e-11, atol=1e-14
        )
        np.testing.assert_allclose(
            s5[name].sel(stat="std").values[:, :T],
            full[name].std("episode", ddof=1).values[:, :T],
            rtol=1e-9,
            atol=1e-12,
        )
        np.testing.assert_array_equal(s5[name].sel(stat="max").values[:, :T], full[name].max("episode").values[:, :T])
    np.testing.assert_allclose(
        s5["x"].sel(stat="mean").values, full["x"].mean("episode").values, rtol=1e-11, atol=1e-14
    )
    share = (full["qp_path_dual"].values[:, :, :T] == 2).mean(axis=1)
    np.testing.assert_allclose(s5["nonconvex_dual"].sel(stat="mean").values[:, :T], share, rtol=1e-12)
    np.testing.assert_allclose(
        s5["post_J_reg"].sel(stat="mean").values[:, :T], full["post_J_reg"].mean("episode").values[:, :T], rtol=1e-11
    )
    # per-episode claim statistics are computed from the same numbers: identical
    for name in [v for v in full.data_vars if str(v).startswith("ep_")] + ["post_E_par"]:
        np.testing.assert_array_equal(s5[name].values, full[name].values)


def test_chunk_size_does_not_change_results(runs):
    _cfg, _full, s5, s24 = runs
    for name in s5.data_vars:
        if "stat" in s5[name].dims:
            # mean/std merge in a different order: rounding. Compare variances, not standard deviations:
            # a zero variance (every episode equal, e.g. J_reg at t = 0) comes out as ~1e-28 * mean^2 in
            # one order and 0 in another, and the square root turns that into 1e-14 * |mean|.
            a, b = s5[name], s24[name]
            ma, mb = a.sel(stat="mean").values, b.sel(stat="mean").values
            np.testing.assert_allclose(ma, mb, rtol=1e-11, atol=1e-14)
            va, vb = a.sel(stat="std").values ** 2, b.sel(stat="std").values ** 2
            np.testing.assert_allclose(va, vb, rtol=1e-9, atol=1e-12 * np.nanmax(ma**2 + 1e-300))
            # min, max and the histogram quantiles do not depend on the merge order: exact
            np.testing.assert_array_equal(
                a.drop_sel(stat=["mean", "std"]).values, b.drop_sel(stat=["mean", "std"]).values
            )
        else:
            np.testing.assert_array_equal(s5[name].values, s24[name].values)


def test_report_is_the_same_from_either_form(runs):
    _cfg, full, s5, _ = runs
    a, b = evaluate_claims(full), evaluate_claims(s5)
    assert [c.key for c in a] == [c.key for c in b]
    for ca, cb in zip(a, b, strict=True):
        assert ca.verdict == cb.verdict and ca.wins == cb.wins
        np.testing.assert_allclose([ca.mean, ca.ci_low, ca.ci_high], [cb.mean, cb.ci_low, cb.ci_high], rtol=1e-12)


def test_episode_statistics_by_hand(runs):
    _cfg, full, _, _ = runs
    T = 40
    e = full.sel({"method": "dual"}).isel(episode=3)
    S = e["S"].values[:T]
    assert float(e["ep_S_early_late"]) == pytest.approx(S[:4].mean() - S[20:40].mean(), rel=1e-12)
    assert float(e["ep_J_final"]) == pytest.approx(float(e["J_reg"].values[T - 1]), rel=1e-15)
    import scipy.stats

    rho = scipy.stats.spearmanr(S, e["tr_Sigma"].values[:T]).statistic
    assert float(e["ep_corr_S_trSigma"]) == pytest.approx(rho, rel=1e-12)
    stats = episode_statistics({"S": np.ones((1, 1, 5)), "G": np.ones((1, 1, 5)), "M_orc": np.ones((1, 1, 5)),
                                "stage_cost": np.ones((1, 1, 5)), "tr_Sigma": np.ones((1, 1, 6)),
                                "E_par_final": np.ones((1, 1))}, np.arange(6) * 0.1)  # fmt: skip
    assert np.isnan(stats["ep_corr_S_trSigma"][0, 0])  # constant series: no rank correlation


@pytest.mark.slow
def test_cli_summary_flag_and_auto_switch(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["paper", "--episodes", "6", "--steps", "12", "--summary", "--out", str(out)]) == 0
    ds = read_results(out / "results.nc")
    assert ds.attrs["form"] == "summary" and "stat" in ds.dims and ds.sizes["episode"] == 6
    assert (out / "fig_mc.png").stat().st_size > 0 and (out / "report.md").exists()
    import dualmpc.study.run

    monkey = dualmpc.study.run.SUMMARY_THRESHOLD
    try:
        dualmpc.study.run.SUMMARY_THRESHOLD = 4
        assert main(["paper", "--episodes", "5", "--steps", "8", "--no-figures", "--out", str(tmp_path / "a")]) == 0
        assert "summary form" in capsys.readouterr().err
        assert read_results(tmp_path / "a" / "results.nc").attrs["form"] == "summary"
        assert (
            main(["paper", "--episodes", "5", "--steps", "8", "--full", "--no-figures", "--out", str(tmp_path / "b")])
            == 0
        )
        assert read_results(tmp_path / "b" / "results.nc").attrs["form"] == "full"
    finally:
        dualmpc.study.run.SUMMARY_THRESHOLD = monkey


def _hard_values(rng: np.random.Generator) -> np.ndarray:
    """Values spread over 28 decades with NaN, +-0, +-inf and values exactly on and next to bin edges."""
    from dualmpc.results.running import _EDGE_VALUES

    v = rng.standard_normal((700, 4, 9)) * 10.0 ** rng.uniform(-14, 14, (700, 4, 9))
    flat = v.reshape(-1)
    idx = rng.permutation(flat.size)
    edges = rng.choice(_EDGE_VALUES, 300)
    flat[idx[:300]] = edges * rng.choice([-1.0, 1.0], 300)
    flat[idx[300:600]] = np.nextafter(edges, 0.0)
    flat[idx[600:700]] = np.nan
    flat[idx[700:750]] = 0.0
    flat[idx[750:760]] = -0.0
    flat[idx[760:765]] = np.inf
    flat[idx[765:770]] = -np.inf
    return v


def test_compiled_summary_update_equals_the_numpy_path():
    rng = np.random.default_rng(np.random.SeedSequence(11))
    a, b = RunningSummary((4, 9)), RunningSummary((4, 9))
    for _ in range(3):
        v = _hard_values(rng)
        a.update(v)  # compiled (numba is a dependency)
        b._update_numpy(v.reshape(v.shape[0], -1))
    for name in ("count", "mean", "m2", "min", "max", "hist"):
        # the same sequential sums and the same edge-defined bins: identical numbers
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_bins_are_defined_by_the_edge_values():
    from dualmpc.results.running import _EDGE_VALUES, _NSIDE, bin_index

    rng = np.random.default_rng(np.random.SeedSequence(12))
    v = np.abs(_hard_values(rng).reshape(-1))
    v = v[np.isfinite(v) & (v >= 1e-12) & (v < 1e12)]
    j = bin_index(v) - (_NSIDE + 1)
    assert np.all(_EDGE_VALUES[j] <= v) and np.all(v < _EDGE_VALUES[j + 1])


def test_rankdata_equals_scipy():
    import scipy.stats

    from dualmpc.results.episodes import rankdata

    rng = np.random.default_rng(np.random.SeedSequence(13))
    for shape in [(1, 1), (6, 9), (3, 4, 100)]:
        ties = rng.integers(0, 4, shape).astype(float)  # many ties
        cont = rng.normal(size=shape)
        for a in (ties, cont):
            np.testing.assert_array_equal(rankdata(a), scipy.stats.rankdata(a, axis=-1))
    a = rng.normal(size=(3, 5))
    a[1, 2] = np.nan
    np.testing.assert_array_equal(rankdata(a), scipy.stats.rankdata(a, axis=-1))  # NaN rows give NaN


def test_compiled_summary_update_on_threads_equals_the_numpy_path():
    rng = np.random.default_rng(np.random.SeedSequence(14))
    v = rng.standard_normal((2048, 3, 200)) * 10.0 ** rng.uniform(-6, 6, (2048, 3, 200))  # > 2^20 values: threads
    v[rng.random(v.shape) < 0.01] = np.nan
    a, b = RunningSummary((3, 200)), RunningSummary((3, 200))
    for _ in range(2):
        a.update(v)
        b._update_numpy(v.reshape(v.shape[0], -1))
    for name in ("count", "mean", "m2", "min", "max", "hist"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("compiled", [True, False])
def test_update_with_episodes_on_axis_1_equals_episodes_first(compiled, monkeypatch):
    """A study's (methods, episodes, time, ...) output goes in as it lies: the same numbers as episodes first."""
    import dualmpc.results.running as SM

    monkeypatch.setattr(SM, "numba_available", lambda: compiled)
    rng = np.random.default_rng(np.random.SeedSequence(15))
    pool = _hard_values(rng).reshape(-1)
    a, b = RunningSummary((3, 13, 2)), RunningSummary((3, 13, 2))  # 26 inner cells: blocks of 8 end mid-row
    for e in (5, 1, 40):
        v = rng.choice(pool, size=(e, 3, 13, 2))  # episodes first
        a.update(np.moveaxis(v, 0, 1), episode_axis=1)  # (3, e, 13, 2), not contiguous: copied
        a.update(np.ascontiguousarray(np.moveaxis(v, 0, 1)), episode_axis=1)  # read where it lies
        b.update(v)
        b.update(v)
    for name in ("count", "mean", "m2", "min", "max", "hist"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.hist.sum() == a.count.sum() > 0.9 * 2 * 46 * 78  # every non-NaN value binned once
    with pytest.raises(dm.ShapeError, match=r"^values: expected cells of shape \(3, 13, 2\)"):
        a.update(np.zeros((3, 4, 13, 3)), episode_axis=1)
    with pytest.raises(dm.OutOfRangeError, match=r"^episode_axis: expected 0 or 1, found 2"):
        a.update(np.zeros((3, 4, 13, 2)), episode_axis=2)


def test_compiled_rankdata_equals_the_numpy_path(monkeypatch):
    import dualmpc.results.episodes as SM

    rng = np.random.default_rng(np.random.SeedSequence(16))
    a = rng.normal(size=(3, 1000, 100))  # above _RANK_COMPILED_SIZE: ranked compiled
    a[0] = rng.integers(0, 5, (1000, 100))  # many ties
    a[1, 7, 3] = np.nan  # a NaN row
    a[2, 9] = 1.5  # a constant row
    assert a.size >= SM._RANK_COMPILED_SIZE
    got = SM.rankdata(a)
    monkeypatch.setattr(SM, "numba_available", lambda: False)
    want = SM.rankdata(a)
    np.testing.assert_array_equal(got, want)
    assert np.isnan(got[1, 7]).all() and not np.isnan(got[1, 8]).any()
    np.testing.assert_array_equal(got[2, 9], np.full(100, 50.5))


def test_an_empty_chunk_changes_nothing():
    a, b = RunningSummary((3, 4)), RunningSummary((3, 4))
    v = np.arange(60.0).reshape(3, 5, 4)
    a.update(v, episode_axis=1)
    b.update(v, episode_axis=1)
    b.update(np.zeros((3, 0, 4)), episode_axis=1)
    b.update(np.zeros((0, 3, 4)))
    for name in ("count", "mean", "m2", "min", "max", "hist"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
