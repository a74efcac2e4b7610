"""Files: atomic writes with fsync, output-folder checks and TOML reading (one implementation of each).

Every file the package writes goes through :func:`atomic_target`: the content is written to a temporary
file beside the target (``.NAME.PID.tmp``), flushed to disk (``fsync``), renamed onto the target, and the
folder entry is synced, so an interruption at any moment leaves either the old file or the new one, never a
partial one. A failed or interrupted write removes its temporary file.
"""

from __future__ import annotations

import contextlib
import os
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from dualmpc.exceptions import ConfigError

__all__ = [
    "TMP_SUFFIX",
    "atomic_target",
    "check_writable_folder",
    "fsync_file",
    "read_toml",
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
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, target)
        _fsync_folder(target.parent)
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
