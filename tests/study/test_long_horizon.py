"""Studies above the enumeration size: N * m > 12 decision variables (decision D-GLOBAL-BNB).

The paper's alpha at a long horizon makes every early dual QP non-convex and too large for face enumeration:
both backends solve them by branch and bound, record how each was proved, and the report and the command say
so; a node limit that is reached is recorded, reported, and named with the ways out.
"""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc import _codes as C
from dualmpc.analysis.report import render_markdown
from dualmpc.cli import main
from dualmpc.study.config import StudyConfig
from dualmpc.study.run import run_study

pytest.importorskip("numba")


def _config(**study):
    return StudyConfig.from_dict(
        {"cost": {"N": 13}, "study": {"steps": 6, "episodes": 2, "methods": ["dual", "ce", "oracle"], **study}}
    )


@pytest.fixture(scope="module")
def both():
    cfg = _config()
    return run_study(cfg, backend="numpy"), run_study(cfg, backend="numba")


def test_long_horizon_study_runs_on_both_backends_and_records_the_proofs(both):
    ds_np, ds_nb = both
    for ds in both:
        path = ds["qp_path_dual"].values
        status = ds["qp_status_dual"].values
        assert np.any(path == C.PATH_BNB)  # the paper's alpha at Sigma_0 = I: non-convex, 13 inputs
        bnb = path == C.PATH_BNB
        assert np.all(status[bnb] == C.STATUS_GLOBAL)
        assert np.all(ds["qp_gap_dual"].values[bnb] <= 1e-9) and np.all(ds["qp_nodes_dual"].values[bnb] >= 1)
        convex = (path == C.PATH_ACTIVE_SET) | (path == C.PATH_FALLBACK)
        assert np.all(ds["qp_nodes_dual"].values[convex] == 0) and np.all(ds["qp_gap_dual"].values[convex] == 0)
        assert ds.attrs["node_limit"] == C.BNB_NODE_LIMIT
    # the same search on both backends: the same decisions, inputs equal to rounding
    for name in ("qp_path_dual", "qp_path_dual_eps", "qp_status_dual", "qp_nodes_dual"):
        np.testing.assert_array_equal(ds_np[name].values, ds_nb[name].values, err_msg=name)
    np.testing.assert_allclose(ds_np["u"].values, ds_nb["u"].values, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ds_np["qp_gap_dual"].values, ds_nb["qp_gap_dual"].values, atol=1e-14)


def test_report_counts_the_solves_proved_globally_optimal(both):
    text = render_markdown(both[1])
    line = next(ln for ln in text.splitlines() if "non-convex dual QPs solved" in ln)
    ds = both[1]
    paths = np.concatenate([ds["qp_path_dual"].values.ravel(), ds["qp_path_dual_eps"].values.ravel()])
    n = int(np.sum(np.isin(paths, C.NONCONVEX_PATHS)))
    assert f"solved (shadow and perturbed, every step of every run): {n};" in line
    assert f"proved globally optimal: {n} (100.0%)" in line and "left at study.node_limit" not in line


def test_a_reached_node_limit_is_recorded_reported_and_named(tmp_path, capsys):
    cfg = _config(node_limit=1)
    ds = run_study(cfg, backend="numba")
    gap = ds["qp_status_dual"].values == C.STATUS_GAP
    assert np.any(gap)
    assert np.all(ds["qp_gap_dual"].values[gap] > 1e-9) and np.all(ds["qp_nodes_dual"].values[gap] == 1)
    text = render_markdown(ds)
    assert "left at study.node_limit with a certified gap" in text
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    assert main(["paper", "--config", str(path), "--out", str(tmp_path / "o"), "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "stopped at study.node_limit = 1" in err and "study.nonconvex = 'clip'" in err


def test_node_limit_is_validated():
    with pytest.raises(dm.OutOfRangeError, match=r"study\.node_limit"):
        _config(node_limit=0)
