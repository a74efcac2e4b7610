"""SIGINT and SIGTERM at random (seeded) moments of ``dualmpc paper`` and ``dualmpc sweep``.

Each run is a child process in a session of its own, with Python's usual SIGINT (a background shell job
starts its children with SIGINT ignored). After the signal: exit code 130 (SIGINT) or 143 (SIGTERM), or 0
where the run had finished; no temporary file in the output folder; the results file absent, the older one
(byte-identical to the file placed there before), or complete and readable; no process of the run's
process group alive.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dualmpc.results.io import read_results
from dualmpc.sweep import read_sweep
from tests.helpers import child_env, default_sigint, live_processes, warm_compiled_kernels

pytestmark = pytest.mark.slow

EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}
SWEEP_TOML = '[study]\nsteps = 30\nepisodes = 40\n[sweep]\nchunk_episodes = 5\ngrid = { "study.alpha" = [1e-3, 1.0] }\n'


def _interrupt(args: list[str], ready: bytes, signum: int, delay: float) -> tuple[int, str]:
    """Start ``python -m dualmpc ARGS``, wait for the stderr line holding ``ready``, wait ``delay`` s, signal it."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "dualmpc", *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=child_env(),
        start_new_session=True, preexec_fn=default_sigint,
    )  # fmt: skip
    assert proc.stderr is not None
    head = b""
    while ready not in head:  # the line comes once the config is checked and the output folder made
        line = proc.stderr.readline()
        if not line:
            break
        head += line
    assert ready in head, head.decode(errors="replace")
    time.sleep(delay)
    t_signal = time.monotonic()
    proc.send_signal(signum)
    try:
        _out, tail = proc.communicate(timeout=60)  # a hung command fails the test instead of hanging the suite
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise AssertionError(f"the command did not end within 60 s of the signal {signum!r}") from None
    err = head + tail
    assert time.monotonic() - t_signal < 15, "the command did not end promptly after the signal"
    deadline = time.monotonic() + 10
    while live_processes(group=proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert live_processes(group=proc.pid) == [], "processes of the run outlived it"
    return proc.returncode, err.decode(errors="replace")


def _check_outcome(rc: int, err: str, signum: int, target: Path, old: bytes, read: object) -> str:
    folder = target.parent
    leftovers = [p for p in folder.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == [], leftovers
    if rc == 0:  # the signal came after the run had finished
        outcome = "finished"
    else:
        assert rc == EXIT[signum], err
        word = "terminated (SIGTERM)" if signum == signal.SIGTERM else "interrupted"
        assert f"dualmpc: {word};" in err, err
        outcome = "interrupted"
    if not target.exists():
        return outcome + ", no results file"
    if target.read_bytes() == old:
        return outcome + ", the older results file"
    read(target)  # type: ignore[operator]  # complete and readable, else this raises
    return outcome + ", a new complete results file"


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    """The children load the compiled kernels from the cache: a cold compile would delay their reaction."""
    warm_compiled_kernels()


@pytest.fixture(scope="module")
def old_results(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """The bytes of an older results file, placed in the output folder before every run."""
    out = tmp_path_factory.mktemp("old")
    rc = subprocess.run(
        [sys.executable, "-m", "dualmpc", "paper", "--episodes", "2", "--steps", "5", "--no-figures", "--out", str(out)],
        capture_output=True, env=child_env(), timeout=120,
    ).returncode  # fmt: skip
    assert rc == 0
    return (out / "results.nc").read_bytes()


def _delays(seed: int, k: int, lo: float, hi: float) -> list[float]:
    return [float(d) for d in np.random.default_rng(seed).uniform(lo, hi, k)]


@pytest.mark.parametrize(
    ("episodes", "steps", "lo", "hi", "seed"),
    [
        (20000, 100, 0.0, 2.5, 1),  # during the study
        (2001, 5, 1.8, 3.2, 2),  # a short study: around its write and the files after it
    ],
)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_paper_interrupted_at_random_moments(tmp_path, old_results, episodes, steps, lo, hi, seed, signum):
    outcomes = []
    for i, delay in enumerate(_delays(seed * 10 + int(signum), 2, lo, hi)):
        out = tmp_path / f"run{i}"
        out.mkdir()
        (out / "results.nc").write_bytes(old_results)
        args = ["paper", "--episodes", str(episodes), "--steps", str(steps), "--no-figures", "--out", str(out)]
        rc, err = _interrupt(args, b"keeping per-time statistics", signum, delay)
        outcomes.append(_check_outcome(rc, err, signum, out / "results.nc", old_results, read_results))
    print(f"paper E={episodes} {signal.Signals(signum).name}: {outcomes}")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_sweep_interrupted_at_random_moments(tmp_path, signum):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(SWEEP_TOML)
    old = b"an older sweep.nc"
    outcomes = []
    for i, delay in enumerate(_delays(30 + int(signum), 2, 0.0, 3.0)):
        out = tmp_path / f"run{i}"
        out.mkdir()
        (out / "sweep.nc").write_bytes(old)  # not a sweep file: only compared, never read
        args = ["sweep", "--config", str(cfg), "--workers", "2", "--no-figures", "--out", str(out)]
        rc, err = _interrupt(args, b"units ->", signum, delay)
        outcomes.append(_check_outcome(rc, err, signum, out / "sweep.nc", old, read_sweep))
        if rc != 0:  # the same command resumes and finishes
            done = subprocess.run([sys.executable, "-m", "dualmpc", *args], capture_output=True, env=child_env())
            assert done.returncode == 0, done.stderr.decode()
            read_sweep(out / "sweep.nc")
        shutil.rmtree(out)
    print(f"sweep {signal.Signals(signum).name}: {outcomes}")
