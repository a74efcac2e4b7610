"""Sweeps of constrained studies: constraints carried into every unit, safety in the merged result and the report."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import xarray as xr

from dualmpc.analysis.report import safety_table
from dualmpc.analysis.stats import cvar, wilson_interval
from dualmpc.exceptions import OutOfRangeError, ShapeError
from dualmpc.model.safety import worst_violation
from dualmpc.study.config import preset_config
from dualmpc.study.run import run_study
from dualmpc.sweep import SweepConfig, render_sweep_report, run_sweep
from tests.sweep.helpers import from_tables

STEPS, EPISODES = 10, 3
EP_SAFETY = ("ep_violation_steps", "ep_violation_max", "ep_failure", "ep_fallback_steps", "ep_slack_mean")
SUMMARY = ("failure_count", "safety_episodes", "failure_rate", "failure_rate_low", "failure_rate_high",
           "violation_cvar90", "violation_max")  # fmt: skip


def _base():
    return preset_config("paper_constrained").replace(
        steps=STEPS, episodes=EPISODES, methods=["dual", "ce"], post_learning=False
    )


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> tuple[SweepConfig, xr.Dataset]:
    """2 points (the velocity bound 1.5 of the preset and 0.5), 3 episodes of 10 steps, one unit per point."""
    sweep = SweepConfig.create(_base(), grid={"constraints.x_max": [[1.0, 1.5], [1.0, 0.5]]})
    return sweep, run_sweep(sweep, out=tmp_path_factory.mktemp("cons"), scheduler="serial")


def test_a_constrained_sweep_runs_on_numpy_and_carries_the_constraints(swept):
    sweep, ds = swept
    assert sweep.backend == "numpy" and ds.attrs["backend"] == "numpy" and ds.attrs["complete"] == 1
    assert sweep.dims == ("x_max",) and len(sweep.units()) == 2
    assert [p.config.constraints.x_max for p in sweep.points] == [[1.0, 1.5], [1.0, 0.5]]
    assert all(p.config.constraints.soft == ["x"] for p in sweep.points)  # the base's section, kept


def test_the_merged_sweep_holds_each_points_safety_records(swept):
    sweep, ds = swept
    for name in EP_SAFETY:
        assert ds[name].dims == ("x_max", "method", "episode"), name
    for name in SUMMARY:
        assert ds[name].dims == ("x_max", "method"), name
    for i, point in enumerate(sweep.points):
        # the unit's study is the point's own: the same per-episode safety as run_study of its config
        ref = run_study(point.config, backend="numpy")
        for name in EP_SAFETY:
            assert np.array_equal(ds[name].values[i], ref[name].values, equal_nan=True), (i, name)
        # the per-time statistics of the worst violation, as the summary form of a study keeps them
        worst = worst_violation(ref["violation"].transpose("method", "episode", "time", "constraint").values)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # t = 0: no state bound applies
            np.testing.assert_array_equal(ds["violation_worst"].sel({"stat": "max"}).values[i], np.nanmax(worst, 1))
            share = np.nanmean(np.where(np.isnan(worst), np.nan, worst > 0), 1)
        np.testing.assert_allclose(ds["violating"].sel({"stat": "mean"}).values[i], share, rtol=1e-12)
        rows = {r.method: r for r in safety_table(ref)}
        for j, mth in enumerate(str(x) for x in ds["method"].values):
            r = rows[mth]
            fails = int(np.sum(ref["ep_failure"].sel({"method": mth}).values > 0))
            assert ds["failure_count"].values[i, j] == r.failures == fails
            assert ds["safety_episodes"].values[i, j] == EPISODES
            assert ds["failure_rate"].values[i, j] == fails / EPISODES
            lo, hi = wilson_interval(fails, EPISODES)
            assert (ds["failure_rate_low"].values[i, j], ds["failure_rate_high"].values[i, j]) == (lo, hi)
            vmax = ref["ep_violation_max"].sel({"method": mth}).values
            assert ds["violation_cvar90"].values[i, j] == cvar(vmax, 0.9)
            assert ds["violation_max"].values[i, j] == np.max(vmax)
    # each point ran its own bounds: the dual MPC's exploration violates them at both, differently
    assert np.all(ds["failure_count"].sel({"method": "dual"}).values >= 1)
    assert not np.array_equal(ds["ep_violation_max"].values[0], ds["ep_violation_max"].values[1])


def test_the_sweep_report_shows_the_failure_rate(swept):
    _sweep, ds = swept
    text = render_sweep_report(ds)
    assert "## Safety (D-SAFETY)" in text
    assert (
        "| x_max | method | failures | failure rate [95% CI] | CVaR90 largest violation | largest violation |" in text
    )
    j = list(ds["method"].values).index("dual")
    lo, hi = float(ds["failure_rate_low"].values[1, j]), float(ds["failure_rate_high"].values[1, j])
    k = int(ds["failure_count"].values[1, j])
    assert f"| dual | {k}/{EPISODES} | {k / EPISODES:.4g} [{lo:.4g}, {hi:.4g}] |" in text


def test_an_unconstrained_sweep_has_no_safety_records_and_keeps_its_backend():
    sweep = from_tables({"grid": {"study.alpha": [0.1, 1.0]}})
    assert sweep.backend == "numba" and 'backend = "numba"' in sweep.to_toml()
    assert sweep.points[0].config.constraints is None


def test_numba_is_refused_for_a_constrained_sweep():
    with pytest.raises(OutOfRangeError, match=r"sweep\.backend, constraints: expected backend 'numpy'"):
        SweepConfig.create(_base(), grid={"study.alpha": [0.1, 1.0]}, backend="numba")
    with pytest.raises(OutOfRangeError, match=r"sweep\.backend, constraints"):  # constraints swept in, not in the base
        from_tables({"backend": "numba", "grid": {"constraints.x_max": [[1.0, 1.5], [2.0, 2.0]]}})
    # a sweep that adds constraints by a swept field gets the numpy path by default
    assert from_tables({"grid": {"constraints.x_max": [[1.0, 1.5], [2.0, 2.0]]}}).backend == "numpy"


@pytest.mark.parametrize(
    ("tables", "err", "match"),
    [
        ({"grid": {"constraints.kappa": [-1.0, 1.0]}}, OutOfRangeError, r"sweep point 0 .*constraints\.kappa"),
        ({"grid": {"constraints.x_max": [[1.0, 1.0, 1.0], [2.0, 2.0]]}}, ShapeError, r"constraints\.x_max"),
        ({"list": [{"constraints.fallback": "maybe"}]}, OutOfRangeError, r"constraints\.fallback"),
    ],
)
def test_a_bad_swept_constraint_names_the_key(tables, err, match):
    with pytest.raises(err, match=match):
        from_tables(tables)


def test_a_bad_base_constraints_section_names_the_key():
    base = _base()
    bad = dataclasses.replace(base, constraints=dataclasses.replace(base.constraints, x_min=[2.0, -1.5]))
    with pytest.raises(OutOfRangeError, match=r"constraints\.x_min, x_max"):
        SweepConfig.from_dict({**bad.to_dict(), "sweep": {"grid": {"study.alpha": [0.1, 1.0]}}})
    with pytest.raises(Exception, match=r"constraints\.soft"):
        from_tables({"grid": {"study.alpha": [0.1, 1.0]}}, constraints={"soft": ["y"]})
