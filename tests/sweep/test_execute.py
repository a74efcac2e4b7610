"""dualmpc.sweep.execute: the same bits for any chunk size, worker count and scheduler; failures; the command."""

from __future__ import annotations

import json
import logging

import pytest

from dualmpc.cli import main
from dualmpc.exceptions import SweepError
from dualmpc.study.config import paper_config
from dualmpc.sweep import SWEEP_SCHEMA_VERSION, SweepConfig, load_sweep_config, read_sweep, run_sweep
from tests.sweep.helpers import EPISODES, STEPS, assert_same_sweep, from_tables, small_sweep


@pytest.mark.parametrize("chunk", [1, 3, 4])
def test_identical_for_any_chunk_size(ref, tmp_path, chunk):
    """Chunks of 1, 3 (not a power of two) and 4 episodes give the same bits as one unit per point."""
    ds = run_sweep(small_sweep(chunk), out=tmp_path, scheduler="serial")
    assert ds.attrs["units_total"] == 4 * -(-EPISODES // chunk)
    assert_same_sweep(ds, ref[1])


@pytest.mark.slow
def test_identical_for_1_and_2_workers_and_dask(ref, tmp_path):
    """The process pool with 1 and 2 workers, a Dask LocalCluster, and a Dask cluster by address."""
    distributed = pytest.importorskip("distributed")
    sweep = small_sweep(4)
    for name, kw in [
        ("p1", {"scheduler": "processes", "workers": 1}),
        ("p2", {"scheduler": "processes", "workers": 2}),
        ("local", {"scheduler": "local", "workers": 1}),
    ]:
        assert_same_sweep(run_sweep(sweep, out=tmp_path / name, **kw), ref[1])
    # an existing cluster reached at tcp://HOST:PORT (here one started in this process, on the loopback)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, protocol="tcp://", host="127.0.0.1", dashboard_address=None
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        assert_same_sweep(run_sweep(sweep, out=tmp_path / "tcp", scheduler=cluster.scheduler_address), ref[1])


def test_a_failing_unit_names_its_point_and_keeps_the_finished_ones(tmp_path):
    base = paper_config().replace(steps=STEPS, episodes=2, nonconvex="raise")
    sweep = SweepConfig.create(base, grid={"study.alpha": [0.0, 1.0]}, chunk_episodes=1)
    with pytest.raises(SweepError, match=r"sweep point 1 \(study.alpha = 1.0\), episodes 0..0 failed: NonConvexError"):
        run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert sorted(p.name for p in (tmp_path / "units").glob("p*.npz")) == [
        "p00000_e0000000-0000001.npz",
        "p00000_e0000001-0000002.npz",
    ]


def test_logging_default(tmp_path, caplog):
    sweep = from_tables({"grid": {"study.alpha": [1.0]}})
    run_sweep(sweep, out=tmp_path, scheduler="serial")
    with caplog.at_level(logging.INFO, logger="dualmpc.sweep"):
        run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert "1 of 1 units already done" in caplog.text


@pytest.mark.slow
def test_command_writes_results_and_resumes(tmp_path, capsys):
    cfg_file = tmp_path / "s.toml"
    cfg_file.write_text(from_tables({"grid": {"study.alpha": [1e-3, 1.0]}, "chunk_episodes": 1}).to_toml())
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
    assert manifest["schema_version"] == SWEEP_SCHEMA_VERSION == 3 and len(manifest["units"]) == 4
    assert manifest["config_hash"] == load_sweep_config(out / "sweep_config.toml").config_hash()
    first = read_sweep(out / "sweep.nc")
    assert first.attrs["command"].startswith("dualmpc sweep --config")
    assert main([*args, "--no-figures"]) == 0
    assert "4 of 4 units already done, computing 0" in capsys.readouterr().err
    assert_same_sweep(read_sweep(out / "sweep.nc"), first)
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


# ----------------------------------------------------------------------------------------------------------------------
# kill -9 of the coordinator: no orphaned workers, and the resumed sweep is bit-identical


@pytest.mark.slow
def test_kill_9_of_the_coordinator_leaves_no_workers_and_resume_is_bit_identical(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from tests.helpers import child_env, default_sigint, live_processes, warm_compiled_kernels

    warm_compiled_kernels()  # the workers load the kernels from the cache: units come within seconds
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(
        '[study]\nsteps = 30\nepisodes = 40\n[sweep]\nchunk_episodes = 5\ngrid = { "study.alpha" = [1e-3, 1e-2, 1.0] }\n'
    )
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "dualmpc", "sweep", "--config", str(cfg), "--workers", "2", "--no-figures"]
    proc = subprocess.Popen(
        [*cmd, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=child_env(),
        start_new_session=True, preexec_fn=default_sigint,
    )  # fmt: skip
    # wait until units are being computed: the workers are up and the first unit files appear
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if len(live_processes(parent=proc.pid)) >= 2 and any((out / "units").glob("*.npz")):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the sweep finished before it could be killed"
    assert any((out / "units").glob("*.npz")), "no unit file within 300 s"
    assert len(live_processes(parent=proc.pid)) >= 2
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    proc.stderr.close()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and live_processes(group=proc.pid):
        time.sleep(0.2)
    assert live_processes(group=proc.pid) == [], "worker processes outlived the killed coordinator by 10 s"
    assert not (out / "sweep.nc").exists()
    done_before = len(list((out / "units").glob("*.npz")))
    assert 0 < done_before < 24
    # resume, then compare with an uninterrupted run (in this process, serial: the same bits, D-SWEEP-EXACT)
    resumed = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, env=child_env(), timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {out}: {done_before} of 24 units already done" in resumed.stderr
    ref = run_sweep(load_sweep_config(cfg), out=tmp_path / "ref", scheduler="serial")
    assert_same_sweep(read_sweep(out / "sweep.nc"), ref)


def test_stopping_the_pool_frees_a_manager_thread_stuck_on_half_a_result():
    """A worker stopped mid-send leaves half a message; the pool's manager thread must not wait for it forever.

    The interpreter joins that thread at exit, so a stuck one hangs an interrupted ``dualmpc sweep`` (seen
    once in the signal tests). Half a message is written into the result pipe by hand here, then the pool is
    stopped as an interrupted sweep stops it; the thread must end within seconds.
    """
    import multiprocessing
    import os
    import struct
    import time
    from concurrent.futures import ProcessPoolExecutor

    from dualmpc.sweep.execute import _stop_pool

    pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
    fut = pool.submit(time.sleep, 30)
    deadline = time.monotonic() + 30
    while not fut.running() and time.monotonic() < deadline:  # the worker has started and taken the task
        time.sleep(0.05)
    manager = pool._executor_manager_thread
    assert manager is not None and manager.is_alive()
    writer = pool._result_queue._writer
    os.write(writer.fileno(), struct.pack("!i", 1000) + b"half")  # a header announcing 1000 bytes, then 4
    time.sleep(0.5)  # the manager thread is now in recv(), waiting for the other 996
    _stop_pool(pool)
    manager.join(timeout=10)
    assert not manager.is_alive(), "the pool's manager thread still waits for the rest of the message"
