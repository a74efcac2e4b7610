"""dualmpc.sweep.report (paired comparisons, where dual beats CE, the report) and the alpha figure of a sweep."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.stats
import xarray as xr
from matplotlib.figure import Figure

from dualmpc.plots.sweep import fig_alpha_sweep, is_alpha_sweep, save_alpha_figure
from dualmpc.study.config import paper_config
from dualmpc.sweep import compare_points, render_sweep_report, where_dual_beats_ce


def test_report_and_comparisons(alpha_ds):
    cmp = compare_points(alpha_ds, "ep_J_final")
    d = (alpha_ds["ep_J_final"].sel({"method": "dual"}) - alpha_ds["ep_J_final"].sel({"method": "ce"})).values
    np.testing.assert_allclose(cmp["mean"].values, d.mean(axis=-1), rtol=1e-12)
    assert (cmp["ci_low"].values <= cmp["mean"].values).all() and (cmp["mean"].values <= cmp["ci_high"].values).all()
    np.testing.assert_array_equal(cmp["wins"].values, (d < 0).sum(axis=-1))
    where = where_dual_beats_ce(alpha_ds)
    assert where["t_interval"] == [
        float(a) for a, hi in zip(alpha_ds["alpha"].values, cmp["ci_high"].values, strict=True) if hi < 0
    ]
    # 4 episodes: no one-sided p of the sign or Wilcoxon test can be below 1/16, so no point is "lower"
    assert (cmp["p_sign"].values >= 1 / 16).all() and where["significant"] == []
    text = render_sweep_report(alpha_ds, command="dualmpc sweep ...")
    assert "## Where dual beats CE" in text and "Status: complete; 3 of 3 units" in text
    assert "Cumulative cost (J_reg at T-1)" in text and "Post-learning cost" in text
    assert text.count("\n| ") == 4  # header and three points
    assert "| p sign / W | verdict |" in text and "verdict 'lower' (D-CLAIM-STATS)" in text


def _synthetic_sweep() -> xr.Dataset:
    """Three alpha points, 20 episodes: dual lower in 20/20 with a heavy tail, symmetric noise, dual higher."""
    rng = np.random.default_rng(11)
    ce = rng.uniform(10.0, 20.0, (3, 20))
    lower = -np.abs(rng.normal(1.0, 0.2, 20))
    lower[5] = -900.0  # one tail: the t-interval of the mean straddles 0
    noise = rng.normal(0.0, 1.0, 10)
    diffs = np.stack([lower, np.concatenate([noise, -noise]), np.abs(rng.normal(1.0, 0.2, 20))])
    dual = ce + diffs
    data = np.stack([dual, ce], axis=1)  # (alpha, method, episode)
    ds = xr.Dataset(
        {"ep_J_final": (("alpha", "method", "episode"), data)},
        coords={"alpha": [0.1, 1.0, 10.0], "method": ["dual", "ce"], "episode": np.arange(20)},
    )
    ds.attrs["point_dims"] = json.dumps(["alpha"])
    return ds


def test_compare_points_uses_the_verdict_rule():
    ds = _synthetic_sweep()
    cmp = compare_points(ds)
    d = (ds["ep_J_final"].sel({"method": "dual"}) - ds["ep_J_final"].sel({"method": "ce"})).values
    assert list(cmp["verdict"].values) == ["lower", "no clear difference", "higher"]
    assert cmp["ci_low"].values[0] < 0 < cmp["ci_high"].values[0]  # the t-interval alone would not say lower
    for i in range(3):
        for alt, sign, wil in (("less", "p_sign", "p_wilcoxon"), ("greater", "p_sign_higher", "p_wilcoxon_higher")):
            k = int(np.sum(d[i] < 0)) if alt == "less" else int(np.sum(d[i] > 0))
            # exact binomial and exact signed-rank sums: equal to rounding
            np.testing.assert_allclose(
                cmp[sign].values[i], scipy.stats.binomtest(k, 20, 0.5, alternative="greater").pvalue, rtol=1e-12
            )
            # the symmetric point's |d| come in tied pairs: the normal approximation with the tie correction
            kw = (
                {"method": "exact"} if np.unique(np.abs(d[i])).size == 20 else {"method": "approx", "correction": False}
            )
            ref = scipy.stats.wilcoxon(d[i], alternative=alt, **kw).pvalue
            np.testing.assert_allclose(cmp[wil].values[i], ref, rtol=1e-10)
    assert cmp["boot_median_high"].values[0] < 0 < cmp["boot_median_low"].values[2]
    np.testing.assert_allclose(cmp["median"].values, np.median(d, axis=-1), rtol=1e-15)
    assert compare_points(ds).identical(cmp)  # the bootstrap is seeded: reproducible
    where = where_dual_beats_ce(ds)
    assert where == {"significant": [0.1], "t_interval": [], "mean": [0.1]}


def test_compare_points_pairs_any_two_methods_or_models(alpha_ds):
    """Over ``model`` too (the post-learning cost): the learned dual model against the true one."""
    cmp = compare_points(alpha_ds, "ep_post_J_final", a="dual", b="true")
    post = alpha_ds["ep_post_J_final"]
    d = (post.sel({"model": "dual"}) - post.sel({"model": "true"})).values
    assert cmp["mean"].dims == ("alpha",) and cmp.attrs == {"variable": "ep_post_J_final", "a": "dual", "b": "true"}
    np.testing.assert_allclose(cmp["mean"].values, d.mean(axis=-1), rtol=1e-12)
    np.testing.assert_array_equal(cmp["n"].values, np.isfinite(d).sum(axis=-1))
    np.testing.assert_array_equal(cmp["median_b"].values, np.median(post.sel({"model": "true"}).values, axis=-1))


@pytest.mark.slow
def test_alpha_figure(alpha_ds, ref, tmp_path):
    assert is_alpha_sweep(alpha_ds) and not is_alpha_sweep(ref[1])
    fig = fig_alpha_sweep(alpha_ds)
    assert isinstance(fig, Figure)
    axes = fig.get_axes()
    assert len(axes) == 4 and all(ax.get_xscale() == "log" for ax in axes)
    assert "alpha" in axes[2].get_xlabel() and "J_{reg}" in axes[0].get_ylabel()
    paths = save_alpha_figure(alpha_ds, tmp_path)
    assert [p.name for p in paths] == ["alpha_sweep.png", "alpha_sweep.pdf"] and all(
        p.stat().st_size > 0 for p in paths
    )
    with pytest.raises(TypeError, match=r"expected a sweep Dataset over study\.alpha alone"):
        fig_alpha_sweep(ref[1])


def test_diverged_episodes_are_carried_per_point_and_reported(tmp_path):
    """D-DIVERGENCE in a sweep: every point keeps its episodes' diverged_step; the report names the points."""
    from dualmpc.study.run import run_study
    from dualmpc.sweep import SweepConfig, run_sweep

    base = paper_config().replace(steps=20, episodes=4)
    sweep = SweepConfig.create(base, grid={"study.divergence_bound": [0.45, 1e6]}, chunk_episodes=2)
    ds = run_sweep(sweep, out=tmp_path / "s", scheduler="serial")
    for i, bound in enumerate((0.45, 1e6)):
        ref = run_study(base.replace(divergence_bound=bound), backend="numba")
        np.testing.assert_array_equal(ds["diverged_step"].isel(divergence_bound=i).values, ref["diverged_step"].values)
        np.testing.assert_array_equal(
            ds["post_diverged_step"].isel(divergence_bound=i).values, ref["post_diverged_step"].values
        )
        np.testing.assert_array_equal(ds["ep_J_final"].isel(divergence_bound=i).values, ref["ep_J_final"].values)
    first = ds["diverged_step"].isel(divergence_bound=0).values
    assert (first >= 0).any() and (ds["diverged_step"].isel(divergence_bound=1).values == -1).all()
    text = render_sweep_report(ds)
    per = ", ".join(f"{m} {int(c)}" for m, c in zip(ds["method"].values, (first >= 0).sum(axis=-1), strict=True) if c)
    assert (
        f"**Diverged episodes** (state beyond study.divergence_bound, D-DIVERGENCE; stopped and left out of every statistic below): divergence_bound = 0.45 ({per})."
        in text
    )
