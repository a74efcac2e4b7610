"""Tests of :mod:`dualmpc._files`: atomic writes under exceptions and signals, stale temporary files."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dualmpc import _files
from dualmpc._files import TMP_SUFFIX, atomic_target, remove_stale_temps, write_bytes_atomic
from dualmpc.exceptions import Terminated


def _temps(folder: Path) -> list[Path]:
    return sorted(folder.glob(f".*{TMP_SUFFIX}"))


@pytest.mark.parametrize("exc", [KeyboardInterrupt, Terminated, SystemExit, RuntimeError])
def test_any_exception_of_the_writer_removes_the_temporary_file_and_keeps_the_old_file(tmp_path, exc):
    target = tmp_path / "results.nc"
    target.write_bytes(b"old")
    with pytest.raises(exc), atomic_target(target) as tmp:
        tmp.write_bytes(b"half of the new")
        raise exc()
    assert target.read_bytes() == b"old" and _temps(tmp_path) == []


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_the_writer_swallowed_is_raised_again_before_the_rename(tmp_path, signum):
    """What h5py does with a KeyboardInterrupt raised in one of its callbacks: "Exception ignored in ..."."""
    target = tmp_path / "results.nc"
    target.write_bytes(b"old")

    def writer(tmp: Path) -> None:
        tmp.write_bytes(b"new, maybe partial")
        try:
            _files.signal_handler(signum, None)  # the signal arrives in a callback ...
        except BaseException:  # ... whose caller drops the exception
            pass

    expected = Terminated if signum == signal.SIGTERM else KeyboardInterrupt
    with pytest.raises(expected):
        _files.write_with(target, writer)
    assert target.read_bytes() == b"old" and _temps(tmp_path) == []


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_a_writers_clean_up_masked_is_raised_instead_of_the_clean_up_error(tmp_path, signum):
    """numpy's savez: the signal's exception in zlib, then zipfile's close() raises ValueError in a finally."""
    import numpy as np

    target = tmp_path / "unit.npz"
    target.write_bytes(b"old")
    expected = Terminated if signum == signal.SIGTERM else KeyboardInterrupt
    with pytest.raises(expected) as info, atomic_target(target) as tmp, open(tmp, "wb") as fh:
        try:
            np.savez_compressed(fh, a=np.zeros(3))
            _files.signal_handler(signum, None)  # the signal arrives inside the writer ...
        finally:
            raise ValueError("Can't close the ZIP file while there is an open writing handle on it")  # ... masked
    assert isinstance(info.value.__cause__, ValueError)
    assert target.read_bytes() == b"old" and _temps(tmp_path) == []
    # without a signal, the writer's own error goes through unchanged
    with pytest.raises(ValueError, match="plain"), atomic_target(target):
        raise ValueError("plain")


def test_a_signal_during_the_rename_is_deferred_then_raised_with_the_new_file_complete(tmp_path, monkeypatch):
    target = tmp_path / "results.nc"
    target.write_bytes(b"old")
    real_fsync = _files.fsync_file

    def fsync_then_signal(path: Path) -> None:
        real_fsync(path)
        _files.signal_handler(signal.SIGTERM, None)  # deferred: must not interrupt the rename

    monkeypatch.setattr(_files, "fsync_file", fsync_then_signal)
    with pytest.raises(Terminated):
        write_bytes_atomic(target, b"new")
    assert target.read_bytes() == b"new" and _temps(tmp_path) == []


def test_stale_temporary_files_of_dead_processes_are_removed_and_live_ones_kept(tmp_path):
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(done.stdout)  # that process has ended (a PID is not reused within this test)
    stale = tmp_path / f".results.nc.{dead}{TMP_SUFFIX}"
    live = tmp_path / f".report.md.{1}{TMP_SUFFIX}"  # PID 1 is always alive
    other = tmp_path / ".notes.tmp"  # not ours: no PID
    for f in (stale, live, other):
        f.write_bytes(b"x")
    assert remove_stale_temps(tmp_path) == [stale]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name])
    assert remove_stale_temps(tmp_path / "missing") == []
