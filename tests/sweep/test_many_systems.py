"""The many_systems preset and the many-systems summary (docs/sweeps.md, "The many_systems preset")."""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

from dualmpc.exceptions import ConfigError, InvalidTypeError, OutOfRangeError, ResultsError
from dualmpc.model.information import max_alpha_stage
from dualmpc.model.systems import random_system
from dualmpc.sweep import many_systems_preset, run_sweep, systems_summary, wilson_interval
from dualmpc.sweep.report import compare_points, is_systems_sweep, render_sweep_report, systems_points

FRACTIONS = (0.1, 0.5, 0.9)


def _amax(cfg):
    system = cfg.system.build()
    _theta0, Sigma0 = cfg.prior.build(system)
    return float(max_alpha_stage(Sigma0, Q=cfg.cost.Q, R=cfg.cost.R, sigma_w2=system.sigma_w2))


def test_preset_builds_K_systems_at_the_documented_alphas():
    K = 5
    sweep = many_systems_preset(systems=K, seed=3)
    assert sweep.mode == "list" and len(sweep.points) == 4 * K
    assert sweep.out == "results/sweep_many_systems"
    for i in range(K):
        n, m = [(2, 1), (3, 2)][i % 2]
        rs = random_system(3, i, n=n, m=m)
        pts = sweep.points[4 * i : 4 * i + 4]
        for j, p in enumerate(pts):
            cfg = p.config
            np.testing.assert_array_equal(cfg.system.A, rs.system.A)
            np.testing.assert_array_equal(cfg.system.B, rs.system.B)
            np.testing.assert_array_equal(cfg.prior.A_offset, rs.A_offset)
            np.testing.assert_array_equal(cfg.study.x0, rs.x0)
            assert cfg.study.episodes == 20 and cfg.study.steps == 100 and cfg.study.seed == 3
            amax = _amax(cfg)
            # W(Sigma_0) = n s / sigma_w2 I, so alpha_max = min(1, r) sigma_w2 / (n s) in closed form
            assert math.isclose(amax, min(1.0, 0.1) * 5e-4 / (n * 0.1), rel_tol=1e-12)
            if j < 3:
                # f * alpha_max, so below (at) the stated fraction of the largest convex alpha: rounding only
                assert cfg.study.alpha <= FRACTIONS[j] * amax * (1 + 1e-12)
                assert math.isclose(cfg.study.alpha / amax, FRACTIONS[j], rel_tol=1e-12)
                assert cfg.study.alpha < amax  # every dual QP convex
            else:
                assert cfg.study.alpha == 1.0  # the paper's alpha
    # system i does not depend on K
    small = many_systems_preset(systems=2, seed=3)
    for a, b in zip(small.points, sweep.points[:8], strict=True):
        assert a.assignment == b.assignment


def test_preset_options():
    sweep = many_systems_preset(systems=3, sizes=[(3, 2)], fractions=[0.5], paper_alpha=False, episodes=4, steps=7)
    assert len(sweep.points) == 3
    for p in sweep.points:
        assert (p.config.system.build().n, p.config.system.build().m) == (3, 2)
        assert p.config.study.episodes == 4 and p.config.study.steps == 7
        assert math.isclose(p.config.study.alpha / _amax(p.config), 0.5, rel_tol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"systems": 0}, OutOfRangeError, "systems"),
        ({"seed": -1}, OutOfRangeError, "seed"),
        ({"fractions": [1.2]}, OutOfRangeError, r"fractions\[0\]"),
        ({"fractions": [0.5, 0.5]}, ConfigError, "fractions"),
        ({"fractions": [], "paper_alpha": False}, ConfigError, "fractions"),
        ({"sizes": [(2,)]}, InvalidTypeError, r"sizes\[0\]"),
        ({"sizes": [(2, 0)]}, OutOfRangeError, r"sizes\[0\]\[1\]"),
        ({"sizes": "2x1"}, InvalidTypeError, "sizes"),
        ({"episodes": 0}, OutOfRangeError, "study.episodes"),
    ],
)
def test_preset_bad_arguments_name_themselves(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        many_systems_preset(**{"systems": 2, **kwargs})


def test_wilson_interval_matches_its_closed_form():
    z = 1.959963984540054
    for K in (1, 5, 20, 100):
        # x = 0 and x = K: one end at 0 (1), the other z^2 / (K + z^2) from it
        lo, hi = wilson_interval(0, K)
        assert lo == 0.0 and math.isclose(hi, z**2 / (K + z**2), rel_tol=1e-14)
        lo, hi = wilson_interval(K, K)
        assert hi == 1.0 and math.isclose(lo, K / (K + z**2), rel_tol=1e-14)
        for x in range(K + 1):
            lo, hi = wilson_interval(x, K)
            c = (x + z**2 / 2) / (K + z**2)
            h = z / (K + z**2) * math.sqrt(x * (K - x) / K + z**2 / 4)
            assert math.isclose(lo, max(0.0, c - h), rel_tol=1e-12, abs_tol=1e-15)
            assert math.isclose(hi, min(1.0, c + h), rel_tol=1e-12, abs_tol=1e-15)
            # the interval holds the share; symmetric around 1/2 under x -> K - x
            assert lo <= x / K <= hi
            lo2, hi2 = wilson_interval(K - x, K)
            assert math.isclose(lo, 1 - hi2, abs_tol=1e-12) and math.isclose(hi, 1 - lo2, abs_tol=1e-12)
    # the textbook value: 8 of 10, 95% Wilson (0.4902, 0.9433) to 4 digits
    lo, hi = wilson_interval(8, 10)
    assert round(lo, 4) == 0.4902 and round(hi, 4) == 0.9433
    assert all(math.isnan(x) for x in wilson_interval(0, 0))
    with pytest.raises(OutOfRangeError, match="successes"):
        wilson_interval(3, 2)


@pytest.fixture(scope="module")
def small_ds(tmp_path_factory: pytest.TempPathFactory) -> xr.Dataset:
    sweep = many_systems_preset(systems=3, episodes=4, steps=8)
    return run_sweep(sweep, out=tmp_path_factory.mktemp("many"), scheduler="serial")


def test_summary_counts_equal_those_recomputed_from_compare_points(small_ds):
    ds = small_ds
    summary = systems_summary(ds)
    assert list(summary["level"].values) == ["0.1 x max", "0.5 x max", "0.9 x max", "alpha = 1 (paper)"]
    assert list(summary["measure"].values) == ["cumulative", "post_learning"]
    assert list(summary["group"].values) == [
        "all", "n=2, m=1", "n=3, m=2", "stable (rho < 1)", "unstable (rho >= 1)",
    ]  # fmt: skip
    sizes = [(2, 1), (3, 2), (2, 1)]
    rhos = [random_system(0, i, n=n, m=m).rho for i, (n, m) in enumerate(sizes)]
    for measure, var in (("cumulative", "ep_J_final"), ("post_learning", "ep_post_J_final")):
        cmp = compare_points(ds, var)
        verdict = cmp["verdict"].values  # the one rule of D-CLAIM-STATS, per point
        for j, level in enumerate(summary["level"].values):
            idx = [4 * i + j for i in range(3)]  # system-major points
            groups = {
                "all": [0, 1, 2],
                "n=2, m=1": [0, 2],
                "n=3, m=2": [1],
                "stable (rho < 1)": [i for i in range(3) if rhos[i] < 1],
                "unstable (rho >= 1)": [i for i in range(3) if rhos[i] >= 1],
            }
            for group, members in groups.items():
                cell = summary.sel(measure=measure, level=level, group=group)
                wins = sum(verdict[idx[i]] == "lower" for i in members)
                losses = sum(verdict[idx[i]] == "higher" for i in members)
                assert int(cell["systems"]) == len(members)
                assert int(cell["dual_beats"]) == wins
                assert int(cell["ce_beats"]) == losses
                if members:
                    assert float(cell["share"]) == wins / len(members)
                    assert (float(cell["share_low"]), float(cell["share_high"])) == wilson_interval(wins, len(members))
                else:
                    assert np.isnan(float(cell["share"]))


def test_points_know_their_system_size_and_level(small_ds):
    pts = systems_points(small_ds)
    assert [p["system"] for p in pts] == [i for i in range(3) for _ in range(4)]
    assert [(p["n"], p["m"]) for p in pts[::4]] == [(2, 1), (3, 2), (2, 1)]
    for p in pts:
        if p["level"] != "alpha = 1 (paper)":
            assert p["ratio"] < 1.0


def test_report_has_the_systems_section_only_for_a_sweep_over_systems(small_ds, ref):
    text = render_sweep_report(small_ds)
    assert "## Over systems" in text and "| 0.5 x max | n=3, m=2 | 1 |" in text
    _folder, ds = ref
    assert not is_systems_sweep(ds)
    assert "## Over systems" not in render_sweep_report(ds)


def test_summary_needs_dual_and_ce(small_ds):
    with pytest.raises(ResultsError, match="dual"):
        systems_summary(small_ds.sel({"method": ["oracle"]}))


def test_cli_refuses_systems_options_without_the_preset(capsys):
    from dualmpc.cli import main

    assert main(["sweep", "--preset", "alpha", "--systems", "3"]) == 2
    assert "--systems: expected only with --preset many_systems" in capsys.readouterr().err
