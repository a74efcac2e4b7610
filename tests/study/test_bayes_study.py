"""The method ``bayes_optimal`` in studies (decision D-BAYES-OPTIMAL): preset, checks, inputs, reports, sweeps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dualmpc.analysis.report import render_markdown
from dualmpc.analysis.yardstick import excess_costs, gap_share, policy_curves
from dualmpc.cli import _all_methods
from dualmpc.exceptions import ConfigError
from dualmpc.model.bayes import BayesDPSolution
from dualmpc.study.bayes import BayesGridConfig, bayes_solution, default_grid
from dualmpc.study.config import paper_config, preset_config
from dualmpc.study.run import run_study

COARSE = BayesGridConfig(n_x=9, n_mu=11, n_s2=4, n_quad=6, n_u=21)
"""A coarse DP grid for quick tests (the preset's default grid takes about 25 s)."""


def _cfg(episodes: int = 12, **study: object):
    cfg = dataclasses.replace(preset_config("scalar_gain"), bayes=COARSE)
    return cfg.replace(episodes=episodes, **study)


@pytest.fixture(scope="module")
def ds():
    return run_study(_cfg(), backend="numpy")


def test_the_preset_poses_the_problem_of_the_dp():
    cfg = preset_config("scalar_gain")
    problem, grid = cfg.bayes_solution_inputs()
    assert (problem.a, problem.sigma_w2, problem.q, problem.r, problem.q_T) == (1.0, 0.25, 1.0, 1.0, 0.0)
    assert (problem.u_min, problem.u_max, problem.T) == (-2.0, 2.0, cfg.study.steps) == (-2.0, 2.0, 20)
    assert grid == default_grid(problem, 0.5, 0.5, 1.0)
    assert cfg.study.true_model == "prior" and "bayes_optimal" in cfg.study.methods
    assert "bayes_optimal" in _all_methods(cfg) and "bayes_optimal" not in _all_methods(paper_config())
    # the [bayes] table round-trips through TOML, and an empty one is left out of it
    again = type(cfg).from_dict(__import__("tomllib").loads(_cfg().to_toml()))
    assert again.bayes == COARSE and "[bayes]" not in paper_config().to_toml()


def test_a_study_that_does_not_pose_the_problem_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"^study\.methods: expected a scalar system"):
        paper_config().replace(methods=["ce", "bayes_optimal"])
    base = _cfg()
    unknown_a = dataclasses.replace(base, prior=dataclasses.replace(base.prior, Sigma0=[[0.1, 0.0], [0.0, 0.5]]))
    with pytest.raises(ConfigError, match=r"^prior\.Sigma0: expected a prior that knows a"):
        unknown_a.validate()
    wrong_a = dataclasses.replace(base, prior=dataclasses.replace(base.prior, A_offset=[[0.1]]))
    with pytest.raises(ConfigError, match=r"^prior\.A_offset: expected the prior mean of a to be the true a = 1"):
        wrong_a.validate()
    bad_grid = dataclasses.replace(base, bayes=BayesGridConfig(n_x=2))
    with pytest.raises(ConfigError, match=r"^bayes\.n_x: expected an integer >= 4, found 2"):
        bad_grid.validate()


def test_the_method_applies_the_dps_input_at_its_own_belief(ds):
    sol = bayes_solution(*_cfg().bayes_solution_inputs())
    assert isinstance(sol, BayesDPSolution) and bayes_solution(*_cfg().bayes_solution_inputs()) is sol  # cached
    d = ds.sel({"method": "bayes_optimal"})
    x, th, Sig, u = (d[k].values for k in ("x", "theta_hat", "Sigma", "u"))
    div = d["diverged_step"].values
    for t in range(20):
        ok = (div < 0) | (div > t)
        want = sol.policy(t, x[ok, t, 0], th[ok, t, 1], Sig[ok, t, 1, 1])
        np.testing.assert_array_equal(u[ok, t, 0], want)
    # every method met each episode's drawn gain and the same noise
    assert np.all(np.isfinite(ds["theta_true"].values))


def test_the_report_measures_every_method_against_the_optimum(ds):
    rows = {r.method: r for r in excess_costs(ds)}
    assert set(rows) == {m for m in map(str, ds["method"].values) if m != "bayes_optimal"}
    J = ds["ep_J_final"]
    d = (J.sel({"method": "dual"}) - J.sel({"method": "bayes_optimal"})).values
    assert rows["dual"].test.mean == pytest.approx(np.nanmean(d), rel=1e-12)
    share = gap_share(
        J.sel({"method": "ce"}).values, J.sel({"method": "dual"}).values, J.sel({"method": "bayes_optimal"}).values,
        name="x",
    )  # fmt: skip
    ce_m, du_m, op_m = (float(J.sel({"method": k}).mean()) for k in ("ce", "dual", "bayes_optimal"))
    assert share[0] == pytest.approx((ce_m - du_m) / (ce_m - op_m), rel=1e-12) and share[1] <= share[0] <= share[2]
    text = render_markdown(ds)
    assert "## Against the Bayes-optimal controller" in text and "| oracle (knows the truth) |" in text


def test_the_policy_figure_data_are_the_controllers_inputs():
    cfg = _cfg()
    curves = policy_curves(cfg, points=7)
    sol = bayes_solution(*cfg.bayes_solution_inputs())
    x = curves["x"].values
    s2 = float(curves["s2"].values[1])
    np.testing.assert_array_equal(
        curves["u"].sel(controller="bayes_optimal", s2=s2).values, sol.policy(0, x, np.full(7, 0.5), np.full(7, s2))
    )
    assert curves["u"].shape == (3, 3, 7) and np.all(np.abs(curves["u"].values) <= 2.0 + 1e-12)


def test_a_sweep_over_alpha_reports_the_excess_per_point(tmp_path):
    from dualmpc.sweep import SweepConfig, render_sweep_report, run_sweep

    base = _cfg(episodes=4, steps=20, methods=["dual", "ce", "bayes_optimal"], post_learning=False)
    sweep = SweepConfig.create(base, grid={"study.alpha": [0.05, 0.25]}, chunk_episodes=4)
    ds = run_sweep(sweep, out=tmp_path / "s", scheduler="serial")
    text = render_sweep_report(ds)
    assert "## Against the Bayes-optimal controller" in text
    for i, alpha in enumerate((0.05, 0.25)):
        one = run_study(base.replace(alpha=alpha), backend="numpy")
        np.testing.assert_array_equal(ds["ep_J_final"].isel(alpha=i).values, one["ep_J_final"].values)


@pytest.mark.slow
def test_no_method_beats_the_bayes_optimal_controller_on_the_preset():
    """E = 3000 prior-drawn episodes, the preset's own grid: every method but the oracle costs at least as much."""
    ds = run_study(preset_config("scalar_gain").replace(episodes=3000, post_learning=False), summary=True)
    for row in excess_costs(ds):
        if row.method == "oracle":
            assert row.test.verdict == "opposite"  # it knows each episode's gain
            continue
        assert row.test.ci_high > 0.0, (row.method, row.test)  # not cheaper beyond the interval
        assert row.test.verdict != "opposite", (row.method, row.test)
