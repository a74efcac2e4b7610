"""Files: atomic writes with fsync, output-folder checks and TOML reading (one implementation of each).

Every file the package writes goes through :func:`atomic_target`: the content is written to a temporary
file beside the target (``.NAME.PID.tmp``), flushed to disk (``fsync``), renamed onto the target, and the
folder entry is synced, so an interruption at any moment leaves either the old file or the new one, never a
partial one. A failed or interrupted write (any exception, ``KeyboardInterrupt`` and SIGTERM included)
removes its temporary file.

Signals. The ``dualmpc`` command installs :func:`signal_handler` for SIGINT and SIGTERM: it records the
signal and raises ``KeyboardInterrupt`` (SIGINT) or :class:`~dualmpc.exceptions.Terminated` (SIGTERM). A
writer that runs Python code inside C callbacks (h5py, netCDF) may swallow that exception ("Exception
ignored in ..."); :func:`atomic_target` therefore checks the record when the writer returns and raises
again, removing the temporary file, before anything is renamed; and when a writer's clean-up replaces that
exception with another (zipfile's ``close`` in numpy's ``savez`` raises ``ValueError`` over it), the signal's
exception is raised instead, chained to it. The rename itself (fsync, rename, folder
sync) runs with signals deferred: one that arrives meanwhile is raised right after it, so the target is
then the complete new file. A killed run (SIGKILL) leaves its temporary file; :func:`remove_stale_temps`
removes those whose process is gone.
"""

from __future__ import annotations

import contextlib
import os
import signal
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from dualmpc.exceptions import ConfigError, Terminated

__all__ = [
    "TMP_SUFFIX",
    "atomic_target",
    "check_writable_folder",
    "fsync_file",
    "interrupt_for",
    "read_toml",
    "remove_stale_temps",
    "signal_handler",
    "write_with",
    "write_bytes_atomic",
    "write_text_atomic",
]

TMP_SUFFIX = ".tmp"
"""Temporary files are named ``.NAME.PID.tmp`` beside their target."""


def fsync_file(path: Path) -> None:
    """Flush a file's content to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be opened or synced
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


_signals: list[int] = []
"""Every signal :func:`signal_handler` received in this process, in order."""
_deferring = [0]
"""Depth of :func:`_signals_deferred` blocks (while > 0 the handler records and returns)."""


def interrupt_for(signum: int) -> KeyboardInterrupt:
    """The exception a signal stands for: ``KeyboardInterrupt`` for SIGINT, :class:`Terminated` for SIGTERM."""
    if signum == signal.SIGTERM:
        return Terminated(f"terminated by signal {signal.Signals(signum).name}")
    return KeyboardInterrupt()


def signal_handler(signum: int, frame: object) -> None:
    """The ``dualmpc`` command's handler of SIGINT and SIGTERM: record the signal, then raise (unless deferred)."""
    _signals.append(signum)
    if _deferring[0] == 0:
        raise interrupt_for(signum)


def _raise_if_signalled(since: int) -> None:
    if len(_signals) > since:
        raise interrupt_for(_signals[-1])


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    _deferring[0] += 1
    try:
        yield
    finally:
        _deferring[0] -= 1


@contextlib.contextmanager
def atomic_target(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on normal exit it is fsynced and renamed onto ``path``.

    Parameters
    ----------
    path : str or Path
        The file to write. Its folder must exist.

    Yields
    ------
    Path
        Where the caller writes the content (any writer that takes a path: numpy, h5netcdf, matplotlib).
    """
    target = Path(path)
    tmp = target.with_name(f".{target.name}.{os.getpid()}{TMP_SUFFIX}")
    since = len(_signals)
    try:
        try:
            yield tmp
        except Exception as exc:
            # a signal whose exception a writer's clean-up masked with another one (zipfile's close() in
            # numpy's savez raises ValueError over it): the signal is what ended the write
            if len(_signals) > since:
                raise interrupt_for(_signals[-1]) from exc
            raise
        with _signals_deferred():
            # a signal during the write whose exception the writer swallowed (h5py callbacks): raise it now
            _raise_if_signalled(since)
            fsync_file(tmp)
            os.replace(tmp, target)
            _fsync_folder(target.parent)
        _raise_if_signalled(since)  # one that arrived during the rename: the target is the whole new file
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_target`)."""
    with atomic_target(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_target`)."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_with(path: str | Path, writer: Callable[[Path], Any]) -> Path:
    """Call ``writer(tmp)`` inside :func:`atomic_target` and return ``path``."""
    with atomic_target(path) as tmp:
        writer(tmp)
    return Path(path)


def check_writable_folder(folder: str | Path, *, name: str = "--out") -> Path:
    """Create ``folder`` if needed and check that files can be written in it, before any work is done.

    Raises
    ------
    ConfigError
        Naming ``name`` (the argument or config key), when the folder cannot be created or written.
    """
    out = Path(folder)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{name}: expected a writable folder, found {exc.strerror or exc}: {out}") from None
    probe = out / f".dualmpc-write-test-{os.getpid()}"
    try:
        probe.write_bytes(b"")
    except OSError as exc:
        raise ConfigError(f"{name}: expected a writable folder, found {exc.strerror or exc}: {out}") from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()
    return out


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Remove the temporary files (``.NAME.PID.tmp``) that runs killed before their rename left in ``folder``.

    Only files whose PID is not a live process are removed (a running writer's are kept; a PID reused by
    an unrelated live process keeps its file until that process ends).

    Returns
    -------
    list of Path
        The files removed, for the caller to say so.
    """
    removed: list[Path] = []
    try:
        entries = list(Path(folder).glob(f".*{TMP_SUFFIX}"))
    except OSError:
        return removed
    for f in entries:
        parts = f.name[: -len(TMP_SUFFIX)].rsplit(".", 1)
        if len(parts) != 2 or not parts[1].isdigit() or int(parts[1]) == os.getpid():
            continue
        if _pid_alive(int(parts[1])):
            continue
        with contextlib.suppress(OSError):
            f.unlink()
            removed.append(f)
    return removed


def read_toml(path: str | Path, *, what: str = "config file") -> dict[str, Any]:
    """Read a TOML file, with errors that name ``what`` and the file.

    Raises
    ------
    ConfigError
        When the file cannot be read, is not UTF-8 or is not valid TOML.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{what}: expected a readable TOML file, found {exc.strerror}: {p}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {p}: expected UTF-8 text, found an undecodable byte at offset {exc.start}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {p}: expected valid TOML, found a syntax error: {exc}") from None
