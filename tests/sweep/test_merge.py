"""dualmpc.sweep.merge: the sweep Dataset's layout, padding, traces, and labelled partial sweeps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from dualmpc.cli import main
from dualmpc.exceptions import SweepIncompleteError
from dualmpc.results.schema import STATS
from dualmpc.study.run import run_study
from dualmpc.sweep import SweepConfig, collect_sweep, read_sweep, render_sweep_report, run_sweep
from tests.sweep.helpers import EPISODES, STEPS, assert_same_sweep, from_tables, small_sweep


def test_dataset_layout(ref):
    out, ds = ref
    assert ds.attrs["form"] == "sweep" and ds.attrs["complete"] == 1
    assert ds.attrs["units_done"] == ds.attrs["units_total"] == 4
    assert dict(ds.sizes) == {
        "alpha": 2, "N": 2, "stat": len(STATS), "method": 3, "model": 4, "episode": EPISODES,
        "time": STEPS + 1, "state": 2, "input": 1,
    }  # fmt: skip
    assert ds["J_reg"].dims == ("alpha", "N", "stat", "method", "time")
    assert ds["x"].dims == ("alpha", "N", "stat", "method", "time", "state")
    assert ds["ep_J_final"].dims == ("alpha", "N", "method", "episode")
    assert ds["ep_post_J_final"].dims == ("alpha", "N", "model", "episode")
    assert ds["alpha"].values.tolist() == [1e-3, 1.0] and ds["N"].values.tolist() == [2, 3]
    assert ds["alpha"].attrs["field"] == "study.alpha"
    assert (ds["episodes_done"].values == EPISODES).all() and (ds["point_complete"].values == 1).all()
    # the file on disk is the returned Dataset, chunked one point per chunk
    assert_same_sweep(read_sweep(out / "sweep.nc"), ds)
    with xr.open_dataset(out / "sweep.nc", engine="h5netcdf") as f:
        assert f["J_reg"].encoding["chunksizes"] == (1, 1, len(STATS), 3, STEPS + 1)


def _partial_folder(tmp_path: Path) -> tuple[SweepConfig, Path, Path]:
    """A finished sweep of 8 units with ``sweep.nc`` and the last unit file removed: (sweep, folder, missing file)."""
    sweep = small_sweep(4)
    out = tmp_path / "b"
    run_sweep(sweep, out=out, scheduler="serial")
    (out / "sweep.nc").unlink()
    missing = out / "units" / "p00003_e0000004-0000006.npz"
    missing.unlink()
    return sweep, out, missing


def test_partial_sweep_is_labelled_never_silently_averaged(ref, tmp_path):
    _sweep, out, _missing = _partial_folder(tmp_path)
    with pytest.raises(SweepIncompleteError, match="7 of 8 units are done"):
        collect_sweep(out)
    ds = collect_sweep(out, allow_partial=True)
    assert ds.attrs["complete"] == 0 and ds.attrs["units_done"] == 7 and ds.attrs["units_total"] == 8
    assert "PARTIAL" in ds.attrs["partial"]
    assert ds.attrs["episodes_done"] == 4 * EPISODES - 2
    last = {"alpha": 1, "N": 1}
    assert int(ds["episodes_done"].isel(last)) == 4 and int(ds["point_complete"].isel(last)) == 0
    assert int(ds["point_complete"].sum()) == 3
    assert np.isnan(ds["ep_J_final"].isel(last).values[:, 4:]).all()
    np.testing.assert_array_equal(
        ds["ep_J_final"].isel(last).values[:, :4], ref[1]["ep_J_final"].isel(last).values[:, :4]
    )
    # complete points are exactly the complete sweep's; the partial point's statistics cover its 4 episodes only
    np.testing.assert_array_equal(ds["J_reg"].isel(alpha=0).values, ref[1]["J_reg"].isel(alpha=0).values)
    np.testing.assert_array_equal(
        ds["J_reg"].isel(last).sel(stat="max").values[:, STEPS - 1],
        ref[1]["ep_J_final"].isel(last).values[:, :4].max(axis=-1),
    )
    assert (out / "sweep_partial.nc").exists() and not (out / "sweep.nc").exists()
    assert read_sweep(out / "sweep_partial.nc").attrs["complete"] == 0
    assert "PARTIAL" in render_sweep_report(ds)


@pytest.mark.slow
def test_the_command_merges_a_partial_sweep_and_completes_it(ref, tmp_path, capsys):
    """``--partial`` merges without computing; a plain rerun completes the sweep."""
    sweep, out, missing = _partial_folder(tmp_path)
    cfg_file = tmp_path / "s.toml"
    cfg_file.write_text(sweep.to_toml())
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out), "--partial"]) == 0
    assert "PARTIAL: 7 of 8 units merged" in capsys.readouterr().err
    assert not missing.exists()
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out), "--scheduler", "serial"]) == 0
    assert_same_sweep(read_sweep(out / "sweep.nc"), ref[1])


def test_list_mode_with_different_steps_pads_with_nan(tmp_path):
    sweep = from_tables(
        {"list": [{"study.steps": 3}, {"study.steps": 5, "study.alpha": 0.5}], "chunk_episodes": 1},
    )
    assert sweep.dims == ("point",)
    ds = run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert ds.sizes["point"] == 2 and ds.sizes["time"] == 6
    assert ds["steps"].values.tolist() == [3, 5] and ds["alpha"].values.tolist() == [1.0, 0.5]
    assert ds["steps"].dims == ("point",) and ds["steps"].attrs["field"] == "study.steps"
    first = ds["J_reg"].isel(point=0).sel(stat="mean")
    assert np.isfinite(first.values[:, :3]).all() and np.isnan(first.values[:, 3:]).all()
    np.testing.assert_array_equal(
        ds["ep_J_final"].isel(point=1).values, run_study(sweep.points[1].config, backend="numba")["ep_J_final"].values
    )
    assert "point_config_toml" in ds and "steps = 5" in str(ds["point_config_toml"].values[1])


def test_whole_table_sweep_over_systems(tmp_path):
    systems = [{"name": "double_integrator", "Ts": 0.1}, {"name": "double_integrator", "Ts": 0.2, "sigma_w2": 1e-3}]
    sweep = from_tables({"grid": {"system": systems}})
    assert sweep.dims == ("system",) and sweep.points[1].config.system.Ts == 0.2
    ds = run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert json.loads(str(ds["system"].values[1])) == {"Ts": 0.2, "name": "double_integrator", "sigma_w2": 1e-3}
    assert "t_seconds" not in ds.coords and ds["Ts"].values.tolist() == [0.1, 0.2]  # no common time axis in seconds


def test_optional_traces_keep_every_episode(tmp_path):
    sweep = from_tables({"grid": {"study.alpha": [1e-3, 1.0]}, "traces": True, "chunk_episodes": 1})
    ds = run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert ds["trace_J_reg"].dims == ("alpha", "method", "episode", "time")
    full = run_study(sweep.points[1].config, backend="numba")
    np.testing.assert_array_equal(ds["trace_J_reg"].isel(alpha=1).values, full["J_reg"].values)
    np.testing.assert_array_equal(ds["trace_post_x"].isel(alpha=1).values, full["post_x"].values)
    # the statistics are those of the traces (the mean to rounding: pairwise vs numpy's sum)
    np.testing.assert_allclose(
        ds["J_reg"].sel(stat="mean").values, ds["trace_J_reg"].mean("episode").values, rtol=1e-13, equal_nan=True
    )
