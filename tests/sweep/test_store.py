"""dualmpc.sweep.store: unit files, the manifest, the lock; resume after kill -9, corrupt units, changed config."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from dualmpc.cli import main
from dualmpc.exceptions import SweepConfigChangedError, SweepError
from dualmpc.study.config import paper_config
from dualmpc.sweep import SweepConfig, load_sweep_config, read_sweep, run_sweep
from dualmpc.sweep.store import SWEEP_SCHEMA_VERSION, read_unit, write_unit
from dualmpc.sweep.units import Unit
from tests.sweep.helpers import EPISODES, GRID, STEPS, assert_same_sweep, copy_folder, small_sweep

KILL_TOML = """
[study]
steps = 60
episodes = 16

[sweep]
chunk_episodes = 1

[sweep.grid]
"study.alpha" = [0.001, 0.1, 1.0]
"""


def test_unit_files_round_trip_and_leave_no_temporary_files(tmp_path):
    unit = Unit(point=2, lo=4, hi=6)
    result = {
        "node_mean": np.arange(6.0).reshape(2, 3),
        "hist_key": np.array([1, 5]),
        "_backend": "numba",
        "_seconds": 0.5,
    }
    path = tmp_path / unit.name
    write_unit(path, result, config_hash="abc", unit=unit)
    assert sorted(p.name for p in tmp_path.iterdir()) == [unit.name]
    arrays, why = read_unit(path, config_hash="abc", unit=unit)
    assert why == "ok" and arrays is not None
    np.testing.assert_array_equal(arrays["node_mean"], result["node_mean"])
    assert arrays["__meta__"]["backend"] == "numba" and arrays["__meta__"]["episodes"] == [4, 6]
    assert read_unit(path, config_hash="other", unit=unit) == (None, "from another sweep configuration")
    assert read_unit(path, config_hash="abc", unit=Unit(2, 4, 5)) == (None, "for another point or episode range")
    assert read_unit(tmp_path / "none.npz", config_hash="abc", unit=unit) == (None, "missing")


@pytest.mark.slow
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
    assert_same_sweep(resumed, uninterrupted)


def test_the_folder_holds_the_manifest_and_the_canonical_config(ref):
    out, _ = ref
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["format"] == "dualmpc-sweep" and manifest["schema_version"] == SWEEP_SCHEMA_VERSION == 3
    assert (
        manifest["config_hash"]
        == small_sweep().config_hash()
        == load_sweep_config(out / "sweep_config.toml").config_hash()
    )
    assert [u["file"] for u in manifest["units"]] == [u.name for u in small_sweep().units()]
    assert not list(out.rglob("*.tmp"))


def test_corrupt_and_truncated_units_are_recomputed(ref, tmp_path):
    out = copy_folder(ref[0], tmp_path)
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
    ds = run_sweep(small_sweep(), out=out, scheduler="serial", log=lines.append)
    assert sum("recomputing" in line for line in lines) == 3, lines
    assert any(files[0].name in line and "unreadable" in line for line in lines)
    assert "1 of 4 units already done, computing 3" in lines[-1]
    assert files[3].stat().st_mtime_ns == untouched
    assert_same_sweep(ds, ref[1])
    # a unit file whose content digest no longer matches (a valid zip, changed numbers)
    with np.load(files[0]) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["node_mean"] = arrays["node_mean"] + 1.0
    np.savez_compressed(files[0], **arrays)
    lines.clear()
    assert_same_sweep(run_sweep(small_sweep(), out=out, scheduler="serial", log=lines.append), ref[1])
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
    out = copy_folder(ref[0], tmp_path)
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


def test_a_second_run_on_the_same_folder_is_refused(ref, tmp_path):
    out = copy_folder(ref[0], tmp_path)
    with open(out / ".sweep.lock", "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(SweepError, match="another dualmpc sweep is writing to this folder"):
            run_sweep(small_sweep(), out=out, scheduler="serial")


# ----------------------------------------------------------------------------------------------------------------------
# versions: recorded in the manifest and every unit file; a resume with others refused unless asked


def _as_made_by(folder, versions):
    """The folder as if its units were computed with ``versions`` (None: a folder recording none)."""
    path = folder / "manifest.json"
    manifest = json.loads(path.read_text())
    if versions is None:
        manifest.pop("versions")
    else:
        manifest["versions"] = versions
    path.write_text(json.dumps(manifest))


def test_the_manifest_and_every_unit_record_the_versions(ref):
    from dualmpc.sweep.units import runtime_versions

    out, _ds = ref
    now = runtime_versions()
    assert set(now) == {"dualmpc", "numpy", "numba", "python"}
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["versions"] == now and manifest["version_changes"] == []
    sweep = small_sweep()
    for u in sweep.units():
        arrays, why = read_unit(out / "units" / u.name, config_hash=sweep.config_hash(), unit=u)
        assert why == "ok" and arrays is not None and arrays["__meta__"]["versions"] == now


def test_a_resume_with_other_versions_is_refused_unless_asked_and_then_recorded(ref, tmp_path, capsys):
    from dualmpc.exceptions import SweepVersionChangedError
    from dualmpc.sweep.units import runtime_versions

    folder = copy_folder(ref[0], tmp_path)
    old = {**runtime_versions(), "numpy": "1.0.0"}
    _as_made_by(folder, old)
    with pytest.raises(SweepVersionChangedError) as info:
        run_sweep(small_sweep(), out=folder, scheduler="serial")
    assert f"numpy: 1.0.0 -> {np.__version__}" in str(info.value) and "--allow-version-change" in str(info.value)
    args = ["sweep", "--config", str(folder / "sweep_config.toml"), "--out", str(folder), "--scheduler", "serial"]
    assert main([*args, "--no-figures"]) == 2
    assert "refusing to mix them. Changed: numpy: 1.0.0 ->" in capsys.readouterr().err
    assert main([*args, "--no-figures", "--allow-version-change"]) == 0
    err = capsys.readouterr().err
    assert "versions changed since this sweep's units were computed (numpy: 1.0.0 -> " in err
    manifest = json.loads((folder / "manifest.json").read_text())
    assert [(c["from"], c["to"]) for c in manifest["version_changes"]] == [(old, runtime_versions())]
    assert main([*args, "--no-figures"]) == 0  # the accepted versions are now the folder's
    assert len(json.loads((folder / "manifest.json").read_text())["version_changes"]) == 1


def test_a_folder_that_recorded_no_versions_is_refused(ref, tmp_path):
    from dualmpc.exceptions import SweepVersionChangedError

    folder = copy_folder(ref[0], tmp_path)
    _as_made_by(folder, None)
    with pytest.raises(SweepVersionChangedError, match=r"versions: not recorded \(a folder of an older dualmpc\)"):
        run_sweep(small_sweep(), out=folder, scheduler="serial")
