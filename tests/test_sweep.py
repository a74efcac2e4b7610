"""Parameter sweeps (issue 5): exactness across chunkings/workers/schedulers, resume after kill -9, bad input."""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from matplotlib.figure import Figure

from dualmpc.cli import main
from dualmpc.exceptions import ConfigError, NonFiniteError, OutOfRangeError, UnknownKeywordError
from dualmpc.plots.sweep import fig_alpha_sweep, is_alpha_sweep, save_alpha_figure
from dualmpc.results.running import EPISODE_VARIABLES, STATS
from dualmpc.study.config import StudyConfig, paper_config
from dualmpc.study.run import run_study
from dualmpc.sweep import (
    SweepConfig,
    SweepConfigChangedError,
    SweepError,
    SweepIncompleteError,
    alpha_preset,
    collect_sweep,
    compare_points,
    load_sweep_config,
    read_sweep,
    render_sweep_report,
    run_sweep,
    where_dual_beats_ce,
)
from dualmpc.sweep.units import _leaves, combine_nodes, dyadic_cover, reduce_node

STEPS = 12
EPISODES = 6
GRID = {"study.alpha": [1e-3, 1.0], "cost.N": [2, 3]}  # 4 points, the dual QP non-convex at alpha = 1
VOLATILE = {"created", "command"}


def _sweep(chunk: int = EPISODES, **kw) -> SweepConfig:
    base = paper_config().replace(steps=STEPS, episodes=EPISODES)
    return SweepConfig.create(base, grid=GRID, chunk_episodes=chunk, **kw)


def _assert_same(a: xr.Dataset, b: xr.Dataset) -> None:
    """Bit-identical values, coordinates and attributes (but the creation time and the command)."""
    xr.testing.assert_equal(a, b)  # exact: NaN == NaN, no tolerance
    for name in a.data_vars:
        if a[name].dtype.kind == "f":
            assert np.array_equal(a[name].values, b[name].values, equal_nan=True), name
    # attributes that name the chunking may differ (the values may not)
    chunking = {"chunk_episodes", "config_hash", "sweep_config_toml", "units_done", "units_total"}
    keys = (set(a.attrs) | set(b.attrs)) - VOLATILE - chunking
    assert {k: a.attrs.get(k) for k in keys} == {k: b.attrs.get(k) for k in keys}


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> tuple[Path, xr.Dataset]:
    """The reference: one unit per point, in this process."""
    out = tmp_path_factory.mktemp("ref")
    return out, run_sweep(_sweep(), out=out, scheduler="serial")


def _copy(ref_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(ref_dir, dst)
    return dst


# ---------------------------------------------------------------------------------------------
# exactness
# ---------------------------------------------------------------------------------------------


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
    _assert_same(read_sweep(out / "sweep.nc"), ds)
    with xr.open_dataset(out / "sweep.nc", engine="h5netcdf") as f:
        assert f["J_reg"].encoding["chunksizes"] == (1, 1, len(STATS), 3, STEPS + 1)


@pytest.mark.parametrize("chunk", [1, 3, 4])
def test_identical_for_any_chunk_size(ref, tmp_path, chunk):
    """Chunks of 1, 3 (not a power of two) and 4 episodes give the same bits as one unit per point."""
    ds = run_sweep(_sweep(chunk), out=tmp_path, scheduler="serial")
    assert ds.attrs["units_total"] == 4 * -(-EPISODES // chunk)
    _assert_same(ds, ref[1])


def test_identical_for_1_and_2_workers_and_dask(ref, tmp_path):
    """The process pool with 1 and 2 workers, a Dask LocalCluster, and a Dask cluster by address."""
    distributed = pytest.importorskip("distributed")
    sweep = _sweep(4)
    for name, kw in [
        ("p1", {"scheduler": "processes", "workers": 1}),
        ("p2", {"scheduler": "processes", "workers": 2}),
        ("local", {"scheduler": "local", "workers": 1}),
    ]:
        _assert_same(run_sweep(sweep, out=tmp_path / name, **kw), ref[1])
    # an existing cluster reached at tcp://HOST:PORT (here one started in this process, on the loopback)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, protocol="tcp://", host="127.0.0.1", dashboard_address=None
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        _assert_same(run_sweep(sweep, out=tmp_path / "tcp", scheduler=cluster.scheduler_address), ref[1])


def test_agrees_with_run_study(ref):
    """Per-episode statistics are run_study's bits; per-time statistics agree with its summary form."""
    _, ds = ref
    sweep = _sweep()
    for p in sweep.points:
        at = {"alpha": p.grid_index[0], "N": p.grid_index[1]}
        assert p.assignment == {"study.alpha": GRID["study.alpha"][at["alpha"]], "cost.N": GRID["cost.N"][at["N"]]}
        full = run_study(p.config, backend="numba")  # the sweep's pinned backend
        for name in [*EPISODE_VARIABLES, "post_E_par", "ep_post_J_final"]:
            np.testing.assert_array_equal(ds[name].isel(at).values, full[name].values, err_msg=name)
        summ = run_study(p.config, summary=True, backend="numba")
        for name in ("J_reg", "x", "S", "E_par", "tr_Sigma", "nonconvex_dual", "post_J_reg", "u"):
            a, b = ds[name].isel(at), summ[name]
            for stat in ("min", "max", "q05", "q25", "q50", "q75", "q95"):  # order-free: exact
                np.testing.assert_array_equal(a.sel(stat=stat).values, b.sel(stat=stat).values, err_msg=name)
            for stat in ("mean", "std"):
                # the fixed tree adds episodes pairwise, run_study sequentially: rounding only
                scale = np.nanmax(np.abs(b.sel(stat="mean").values)) + 1.0
                np.testing.assert_allclose(
                    a.sel(stat=stat).values, b.sel(stat=stat).values, rtol=1e-12, atol=1e-13 * scale, err_msg=name
                )


def test_fixed_tree_is_chunking_free():
    """The reduction alone: random values, random partitions of the episodes -> the same bits."""
    rng = np.random.default_rng(7)
    for E in (1, 2, 5, 13, 64, 100):
        values = rng.standard_normal((E, 5)) * 10.0 ** rng.integers(-3, 4, (E, 5))
        values[rng.random((E, 5)) < 0.1] = np.nan
        results = []
        for _ in range(6):
            cuts = sorted({0, E, *rng.integers(1, E, rng.integers(0, 6)).tolist()}) if E > 1 else [0, 1]
            nodes = {}
            for a, b in itertools.pairwise(cuts):
                cover = dyadic_cover(a, b)
                covered = [e for j, k in cover for e in range(k << j, (k + 1) << j)]
                assert covered == list(range(a, b))  # the cover is exact and ordered
                for j, k in cover:
                    nodes[(j, k)] = reduce_node(values[k << j : (k + 1) << j])
            results.append(combine_nodes(nodes, 5))
        for r in results[1:]:
            for x, y in zip(r, results[0], strict=True):
                assert np.array_equal(x, y)
        n, mean, m2 = results[0]
        assert np.array_equal(n, _leaves(values)[0].sum(axis=0))
        for c in range(5):
            col = values[:, c][~np.isnan(values[:, c])]
            if col.size:  # rounding of the pairwise merges vs numpy's two-pass sums only
                np.testing.assert_allclose(mean[c], col.mean(), rtol=1e-12, atol=1e-15 * np.abs(col).max())
                np.testing.assert_allclose(m2[c], ((col - col.mean()) ** 2).sum(), rtol=1e-10, atol=1e-300)


# ---------------------------------------------------------------------------------------------
# resume: kill -9, corrupt units, changed config, partial sweeps
# ---------------------------------------------------------------------------------------------

KILL_TOML = """
[study]
steps = 60
episodes = 16

[sweep]
chunk_episodes = 1

[sweep.grid]
"study.alpha" = [0.001, 0.1, 1.0]
"""


def test_kill_minus_9_then_rerun_gives_the_same_dataset(tmp_path):
    cfg_file = tmp_path / "sweep.toml"
    cfg_file.write_text(KILL_TOML)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "dualmpc", "sweep", "--config", str(cfg_file), "--out", str(out)]
    cmd += ["--workers", "1", "--no-figures"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    units = out / "units"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if units.is_dir() and len(list(units.glob("p*.npz"))) >= 3:
                break
            time.sleep(0.005)
        assert proc.poll() is None, "the sweep finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)  # kill -9 of the command itself, mid-run
        proc.wait(timeout=30)
    finally:
        with contextlib.suppress(ProcessLookupError):  # its worker process too (same session), if still there
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    survivors = {p.name: p.stat().st_mtime_ns for p in units.glob("p*.npz")}
    assert 3 <= len(survivors) < 48 and not (out / "sweep.nc").exists()
    # the same command again: only the missing units are computed
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"{len(survivors)} of 48 units already done, computing {48 - len(survivors)}" in res.stderr
    for name, mtime in survivors.items():
        assert (units / name).stat().st_mtime_ns == mtime, f"{name} was recomputed"
    resumed = read_sweep(out / "sweep.nc")
    uninterrupted = run_sweep(load_sweep_config(cfg_file), out=tmp_path / "clean", scheduler="serial")
    _assert_same(resumed, uninterrupted)


def test_corrupt_and_truncated_units_are_recomputed(ref, tmp_path):
    out = _copy(ref[0], tmp_path)
    files = sorted((out / "units").glob("p*.npz"))
    data = files[0].read_bytes()
    files[0].write_bytes(data[: len(data) // 2])  # truncated
    corrupt = bytearray(files[1].read_bytes())
    for i in range(len(corrupt) // 3, len(corrupt) // 3 + 64):
        corrupt[i] ^= 0xFF
    files[1].write_bytes(bytes(corrupt))  # bytes flipped inside
    files[2].write_bytes(b"")  # empty
    untouched = files[3].stat().st_mtime_ns
    (out / "sweep.nc").unlink()
    lines: list[str] = []
    ds = run_sweep(_sweep(), out=out, scheduler="serial", log=lines.append)
    assert sum("recomputing" in line for line in lines) == 3, lines
    assert any(files[0].name in line and "unreadable" in line for line in lines)
    assert "1 of 4 units already done, computing 3" in lines[-1]
    assert files[3].stat().st_mtime_ns == untouched
    _assert_same(ds, ref[1])
    # a unit file whose content digest no longer matches (a valid zip, changed numbers)
    with np.load(files[0]) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["node_mean"] = arrays["node_mean"] + 1.0
    np.savez_compressed(files[0], **arrays)
    lines.clear()
    _assert_same(run_sweep(_sweep(), out=out, scheduler="serial", log=lines.append), ref[1])
    assert any("digest mismatch" in line for line in lines)


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"steps": STEPS + 1}, f"study.steps: {STEPS} -> {STEPS + 1}"),
        ({"seed": 3}, "study.seed: 0 -> 3"),
        ({"chunk_episodes": 2}, f"sweep.chunk_episodes: {EPISODES} -> 2"),
        ({"grid": {"study.alpha": [1e-3, 0.5], "cost.N": [2, 3]}}, 'sweep.grid."study.alpha": [0.001, 1.0] -> [0.001, 0.5]'),
    ],
)  # fmt: skip
def test_changed_config_refuses_to_resume(ref, tmp_path, change, expected):
    out = _copy(ref[0], tmp_path)
    before = {p.name: p.stat().st_mtime_ns for p in (out / "units").iterdir()}
    grid = change.pop("grid", GRID)
    chunk = change.pop("chunk_episodes", EPISODES)
    base = paper_config().replace(steps=STEPS, episodes=EPISODES).replace(**change)
    sweep = SweepConfig.create(base, grid=grid, chunk_episodes=chunk)
    with pytest.raises(SweepConfigChangedError, match="refusing to resume") as info:
        run_sweep(sweep, out=out, scheduler="serial")
    assert expected in str(info.value)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "units").iterdir()} == before
    # the command says the same and exits 2
    cfg_file = tmp_path / "changed.toml"
    cfg_file.write_text(sweep.to_toml())
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out), "--scheduler", "serial"]) == 2


def test_partial_sweep_is_labelled_never_silently_averaged(ref, tmp_path, capsys):
    sweep = _sweep(4)
    run_sweep(sweep, out=tmp_path / "b", scheduler="serial")
    out = tmp_path / "b"
    (out / "sweep.nc").unlink()
    missing = out / "units" / "p00003_e0000004-0000006.npz"
    missing.unlink()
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
    # the command: --partial merges without computing; a plain rerun completes the sweep
    cfg_file = tmp_path / "s.toml"
    cfg_file.write_text(sweep.to_toml())
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out), "--partial"]) == 0
    assert "PARTIAL: 7 of 8 units merged" in capsys.readouterr().err
    assert not missing.exists()
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out), "--scheduler", "serial"]) == 0
    _assert_same(read_sweep(out / "sweep.nc"), ref[1])


def test_a_second_run_on_the_same_folder_is_refused(ref, tmp_path):
    out = _copy(ref[0], tmp_path)
    with open(out / ".sweep.lock", "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(SweepError, match="another dualmpc sweep is writing to this folder"):
            run_sweep(_sweep(), out=out, scheduler="serial")


def test_a_failing_unit_names_its_point_and_keeps_the_finished_ones(tmp_path):
    base = paper_config().replace(steps=STEPS, episodes=2, nonconvex="raise")
    sweep = SweepConfig.create(base, grid={"study.alpha": [0.0, 1.0]}, chunk_episodes=1)
    with pytest.raises(SweepError, match=r"sweep point 1 \(study.alpha = 1.0\), episodes 0..0 failed: NonConvexError"):
        run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert sorted(p.name for p in (tmp_path / "units").glob("p*.npz")) == [
        "p00000_e0000000-0000001.npz",
        "p00000_e0000001-0000002.npz",
    ]


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------


def _from(sweep: dict, **tables) -> SweepConfig:
    return SweepConfig.from_dict({"study": {"steps": 3, "episodes": 2}, **tables, "sweep": sweep})


@pytest.mark.parametrize(
    ("sweep", "error", "match"),
    [
        ({"grid": {"stdy.alpha": [1.0]}}, UnknownKeywordError, r"unknown field 'stdy.alpha'.*did you mean 'study.alpha'"),
        ({"grid": {"study.alpah": [1.0]}}, UnknownKeywordError, r"expected a key of \[study\].*did you mean 'study.alpha'"),
        ({"grid": {"study.alpha": [1.0]}, "chunk": 3}, UnknownKeywordError, r"\[sweep\]: expected keys .* found unknown \['chunk'\]"),
        ({"grid": {}}, ConfigError, "sweep.grid: expected at least one field to sweep, found an empty grid"),
        ({"grid": {"study.alpha": []}}, ConfigError, 'sweep.grid."study.alpha": expected at least one value, found an empty list'),
        ({"list": []}, ConfigError, "sweep.list: expected at least one point, found an empty list"),
        ({"list": [{}]}, ConfigError, r"sweep.list\[0\]: expected at least one field"),
        ({"grid": {"study.alpha": [0.1, float("nan")]}}, NonFiniteError, r'sweep.grid."study.alpha"\[1\]: expected a finite number, found nan'),
        ({"grid": {"study.alpha": {"log": [1e-6, float("inf"), 3]}}}, NonFiniteError, r"log\[1\]: expected a finite number"),
        ({"grid": {"prior.A_offset": [[[0.0, float("inf")], [0.0, 0.0]]]}}, NonFiniteError, r"A_offset\"\[0\]\[0\]\[1\]"),
        ({"list": [{"study.alpha": float("-inf")}]}, NonFiniteError, r'sweep.list\[0\]."study.alpha": expected a finite'),
        ({"grid": {"study.alpha": {"log": [0.0, 1.0, 3]}}}, OutOfRangeError, r"log\[0\]: expected a value > 0"),
        ({"grid": {"study.alpha": {"log": [1e-3, 1.0]}}}, ConfigError, r"expected \[lo, hi, n\]"),
        ({"grid": {"study.alpha": {"geom": [1e-3, 1.0, 3]}}}, UnknownKeywordError, r"found keys \['geom'\]"),
        ({"grid": {"study.alpha": [0.1, 0.1]}}, ConfigError, r"expected distinct values .* repeated \['0.1'\]"),
        ({"grid": {"study.alpha": [1.0]}, "list": [{"study.alpha": 1.0}]}, ConfigError, "expected either grid or list, found both"),
        ({"chunk_episodes": 2}, ConfigError, "expected a grid .* or a list of points .* found neither"),
        ({"grid": {"study.alpha": [1.0]}, "mode": "list"}, ConfigError, "mode = 'list' needs sweep.list"),
        ({"grid": {"study.alpha": [1.0]}, "mode": "cube"}, OutOfRangeError, "sweep.mode: expected 'grid' or 'list'"),
        ({"grid": {"study.alpha": [1.0]}, "chunk_episodes": 0}, OutOfRangeError, "sweep.chunk_episodes: expected an integer >= 1"),
        ({"grid": {"study.alpha": [1.0]}, "traces": "yes"}, TypeError, "sweep.traces: expected true or false"),
        ({"grid": {"study.methods": [["dual"], ["ce"]]}}, ConfigError, "'study.methods' cannot be swept"),
        ({"grid": {"study.alpha": [0.1, -1.0]}}, OutOfRangeError, r"sweep point 1 \(study.alpha = -1.0\): study.alpha: expected a value >= 0"),
        ({"grid": {"cost.N": [2, 2.5]}}, TypeError, r"sweep point 1 \(cost.N = 2.5\): cost.N: expected an integer"),
        ({"grid": {"study.alpha": 0.1}}, TypeError, "expected a list of values"),
    ],
)  # fmt: skip
def test_bad_sweep_configs(sweep, error, match):
    with pytest.raises(error, match=match):
        _from(sweep)


def test_bad_configs_fail_before_any_work(tmp_path, capsys):
    cfg_file = tmp_path / "bad.toml"
    cfg_file.write_text('[sweep.grid]\n"study.alpah" = [1e-3, 1.0]\n')
    out = tmp_path / "out"
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out)]) == 2
    assert "unknown field 'study.alpah'" in capsys.readouterr().err
    assert not out.exists()
    cfg_file.write_text('[sweep.grid]\n"study.alpha" = [1e-3, nan]\n')
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out)]) == 2
    assert "expected a finite number, found nan" in capsys.readouterr().err
    cfg_file.write_text("[study]\nsteps = 3\n")
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out)]) == 2
    assert "expected a [sweep] table" in capsys.readouterr().err
    with pytest.raises(OutOfRangeError, match="scheduler: expected 'processes', 'serial', 'local' or a Dask address"):
        run_sweep(_from({"grid": {"study.alpha": [1.0]}}), out=out, scheduler="threads")
    assert not out.exists()


def test_toml_forms_canonical_round_trip_and_hash(tmp_path):
    text = """
[study]
steps = 3
episodes = 2

[sweep]
chunk_episodes = 1

[sweep.grid]
study.alpha = { log = [1e-4, 1.0, 3] }   # a dotted key: the same field
"system.sigma_w2" = [5e-4, 1e-3]
"""
    f = tmp_path / "s.toml"
    f.write_text(text)
    sweep = load_sweep_config(f)
    assert sweep.fields == ("study.alpha", "system.sigma_w2") and sweep.dims == ("alpha", "sigma_w2")
    assert sweep.values[0] == (1e-4, 1e-2, 1.0)  # 10 ** linspace, rounded to 15 digits: exact decades
    assert len(sweep.points) == 6 and sweep.shape == (3, 2)
    assert sweep.points[1].config.system.sigma_w2 == 1e-3 and sweep.points[1].config.study.alpha == 1e-4
    g = tmp_path / "canonical.toml"
    g.write_text(sweep.to_toml())
    again = load_sweep_config(g)
    assert again.config_hash() == sweep.config_hash() and again.to_toml() == sweep.to_toml()
    assert sweep.replace(steps=4).config_hash() != sweep.config_hash()
    with pytest.raises(ConfigError, match=r"study\.alpha is swept"):
        sweep.replace(alpha=0.5)


def test_list_mode_with_different_steps_pads_with_nan(tmp_path):
    sweep = _from(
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
    sweep = _from({"grid": {"system": systems}})
    assert sweep.dims == ("system",) and sweep.points[1].config.system.Ts == 0.2
    ds = run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert json.loads(str(ds["system"].values[1])) == {"Ts": 0.2, "name": "double_integrator", "sigma_w2": 1e-3}
    assert "t_seconds" not in ds.coords and ds["Ts"].values.tolist() == [0.1, 0.2]  # no common time axis in seconds


def test_optional_traces_keep_every_episode(tmp_path):
    sweep = _from({"grid": {"study.alpha": [1e-3, 1.0]}, "traces": True, "chunk_episodes": 1})
    ds = run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert ds["trace_J_reg"].dims == ("alpha", "method", "episode", "time")
    full = run_study(sweep.points[1].config, backend="numba")
    np.testing.assert_array_equal(ds["trace_J_reg"].isel(alpha=1).values, full["J_reg"].values)
    np.testing.assert_array_equal(ds["trace_post_x"].isel(alpha=1).values, full["post_x"].values)
    # the statistics are those of the traces (the mean to rounding: pairwise vs numpy's sum)
    np.testing.assert_allclose(
        ds["J_reg"].sel(stat="mean").values, ds["trace_J_reg"].mean("episode").values, rtol=1e-13, equal_nan=True
    )


def test_episode_range_of_run_study():
    """run_study(episode_range=(a, b)) gives episodes a..b-1 of the whole study, in both forms."""
    cfg = paper_config().replace(steps=8, episodes=5)
    full = run_study(cfg)
    part = run_study(cfg, episode_range=(2, 5))
    assert part.sizes["episode"] == 3
    for name in ("x", "u", "J_reg", "ep_J_final", "post_J_reg", "w"):
        np.testing.assert_array_equal(part[name].values, full[name].isel(episode=slice(2, 5)).values, err_msg=name)
    summ = run_study(cfg, summary=True, chunk_episodes=2, episode_range=(1, 4))
    np.testing.assert_array_equal(summ["ep_J_final"].values, full["ep_J_final"].isel(episode=slice(1, 4)).values)
    np.testing.assert_array_equal(
        summ["J_reg"].sel(stat="max").values[:, :8],
        full["J_reg"].isel(episode=slice(1, 4)).max("episode").values[:, :8],
    )
    for bad, match in [((3, 3), r"episode_range\[1\]: expected an integer >= 4"), ((0, 6), r"episode_range\[1\]: expected an integer <= 5"),
                       ((-1, 2), r"episode_range\[0\]: expected an integer >= 0")]:  # fmt: skip
        with pytest.raises(OutOfRangeError, match=match):
            run_study(cfg, episode_range=bad)


# ---------------------------------------------------------------------------------------------
# the alpha preset, figure, report, command
# ---------------------------------------------------------------------------------------------


def test_alpha_preset():
    sweep = alpha_preset()
    assert sweep.fields == ("study.alpha",) and len(sweep.values[0]) == 13
    alpha = np.array(sweep.values[0])
    assert alpha[0] == 1e-6 and alpha[-1] == 1.0 and alpha[6] == 1e-3
    np.testing.assert_allclose(np.diff(np.log10(alpha)), 0.5, rtol=1e-12)  # half decades (values rounded to 15 digits)
    base = sweep.base
    assert (base.study.episodes, base.study.steps) == (20, 100)
    assert base.replace(alpha=1.0) == paper_config()  # everything else is the paper's
    small = alpha_preset(episodes=3, steps=7)
    assert (small.base.study.episodes, small.base.study.steps) == (3, 7)


@pytest.fixture(scope="module")
def alpha_ds(tmp_path_factory) -> xr.Dataset:
    base = paper_config().replace(steps=STEPS, episodes=4)
    sweep = SweepConfig.create(base, grid={"study.alpha": {"log": [1e-4, 1.0, 3]}})
    return run_sweep(sweep, out=tmp_path_factory.mktemp("alpha"), scheduler="serial")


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


def test_report_and_comparisons(alpha_ds):
    cmp = compare_points(alpha_ds, "ep_J_final")
    d = (alpha_ds["ep_J_final"].sel({"method": "dual"}) - alpha_ds["ep_J_final"].sel({"method": "ce"})).values
    np.testing.assert_allclose(cmp["mean"].values, d.mean(axis=-1), rtol=1e-12)
    assert (cmp["ci_low"].values <= cmp["mean"].values).all() and (cmp["mean"].values <= cmp["ci_high"].values).all()
    np.testing.assert_array_equal(cmp["wins"].values, (d < 0).sum(axis=-1))
    where = where_dual_beats_ce(alpha_ds)
    assert where["significant"] == [
        float(a) for a, hi in zip(alpha_ds["alpha"].values, cmp["ci_high"].values, strict=True) if hi < 0
    ]
    text = render_sweep_report(alpha_ds, command="dualmpc sweep ...")
    assert "## Where dual beats CE" in text and "Status: complete; 3 of 3 units" in text
    assert "Cumulative cost (J_reg at T-1)" in text and "Post-learning cost" in text
    assert text.count("\n| ") == 4  # header and three points


def test_command_writes_results_and_resumes(tmp_path, capsys):
    cfg_file = tmp_path / "s.toml"
    cfg_file.write_text(_from({"grid": {"study.alpha": [1e-3, 1.0]}, "chunk_episodes": 1}).to_toml())
    out = tmp_path / "out"
    args = ["sweep", "--config", str(cfg_file), "--out", str(out), "--scheduler", "serial"]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "Where dual beats CE" in captured.out and "wrote" in captured.out
    for name in (
        "sweep.nc",
        "sweep_report.md",
        "manifest.json",
        "sweep_config.toml",
        "alpha_sweep.png",
        "alpha_sweep.pdf",
    ):
        assert (out / name).exists(), name
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["schema_version"] == 1 and len(manifest["units"]) == 4
    assert manifest["config_hash"] == load_sweep_config(out / "sweep_config.toml").config_hash()
    first = read_sweep(out / "sweep.nc")
    assert first.attrs["command"].startswith("dualmpc sweep --config")
    assert main([*args, "--no-figures"]) == 0
    assert "4 of 4 units already done, computing 0" in capsys.readouterr().err
    _assert_same(read_sweep(out / "sweep.nc"), first)
    # --episodes changes the config: refused in the same folder, fine in another
    assert main([*args, "--episodes", "3"]) == 2
    assert "study.episodes: 2 -> 3" in capsys.readouterr().err
    assert main(["sweep", "--config", str(cfg_file), "--out", str(tmp_path / "o3"), "--episodes", "3", "--scheduler", "serial", "--no-figures"]) == 0  # fmt: skip
    assert read_sweep(tmp_path / "o3" / "sweep.nc").sizes["episode"] == 3
    with pytest.raises(SystemExit):
        main(["sweep", "--out", str(out)])  # neither --config nor --preset
    assert main([*args[:-4], "--out", str(tmp_path / "never"), "--scheduler", "nope"]) == 2
    assert "scheduler: expected" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_logging_default(tmp_path, caplog):
    sweep = _from({"grid": {"study.alpha": [1.0]}})
    run_sweep(sweep, out=tmp_path, scheduler="serial")
    with caplog.at_level(logging.INFO, logger="dualmpc.sweep"):
        run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert "1 of 1 units already done" in caplog.text


def test_base_config_tables_in_the_sweep_file(tmp_path):
    sweep = SweepConfig.from_dict(
        {
            "system": {"sigma_w2": 1e-3},
            "study": {"steps": 3, "episodes": 1},
            "sweep": {"grid": {"prior.Sigma0_scale": [0.5, 2.0]}},
        }
    )
    assert all(p.config.system.sigma_w2 == 1e-3 for p in sweep.points)
    assert [p.config.prior.Sigma0_scale for p in sweep.points] == [0.5, 2.0]
    assert isinstance(sweep.base, StudyConfig) and sweep.dims == ("Sigma0_scale",)
