"""The sweep's output folder: unit files with digests, the manifest, the lock and the resume checks.

The output folder holds ``manifest.json`` (schema version, config hash = sha256 of the canonical
sweep TOML, the canonical config, the planned units), ``sweep_config.toml`` (the canonical
config; ``dualmpc sweep --config`` of it resumes the same sweep), ``units/pPPPPP_eAAAAAAA-BBBBBBB.npz``
(one per finished unit) and ``sweep.nc`` (the merged Dataset, :mod:`dualmpc.sweep.merge`). Every
file is written through :mod:`dualmpc._files` (a temporary file, fsynced, then renamed), so a
kill -9 leaves either a whole file or none. Each unit file carries its own manifest: schema
version, config hash, point, episode range and a sha256 digest of its arrays; a missing,
truncated, corrupt or foreign unit file is recomputed (and said so). A rerun computes only the
missing units and, by D-SWEEP-EXACT, gives the same Dataset as an uninterrupted run. A folder
whose manifest has another config hash is refused with the list of what changed
(``study.steps: 20 -> 30``); ``chunk_episodes``, ``traces`` and ``backend`` count as config, the
scheduler and worker count do not (D-SWEEP-RESUME). One run at a time may write to a folder (an
advisory lock).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dualmpc._files import TMP_SUFFIX, atomic_target, check_writable_folder, write_text_atomic
from dualmpc._version import __version__
from dualmpc.exceptions import SweepConfigChangedError, SweepError, SweepVersionChangedError
from dualmpc.sweep.config import SweepConfig, config_changes
from dualmpc.sweep.units import Unit, runtime_versions

__all__ = [
    "CONFIG_FILE",
    "MANIFEST",
    "PARTIAL_FILE",
    "RESULT_FILE",
    "SWEEP_SCHEMA_VERSION",
    "UNITS_DIR",
    "check_manifest",
    "check_versions",
    "folder_lock",
    "open_folder",
    "prepare_out",
    "read_unit",
    "recorded_versions",
    "stored_config",
    "units_to_compute",
    "version_changes",
    "write_unit",
]

SWEEP_SCHEMA_VERSION = 3
"""Version of the unit files, the manifest and the sweep Dataset layout."""

MANIFEST = "manifest.json"
UNITS_DIR = "units"
RESULT_FILE = "sweep.nc"
PARTIAL_FILE = "sweep_partial.nc"
CONFIG_FILE = "sweep_config.toml"

_UNIT_FORMAT = "dualmpc-sweep-unit"
_SWEEP_FORMAT = "dualmpc-sweep"


# ---------------------------------------------------------------------------------------------
# unit files
# ---------------------------------------------------------------------------------------------


def _digest(arrays: dict[str, NDArray[Any]]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_unit(path: Path, result: dict[str, Any], *, config_hash: str, unit: Unit) -> None:
    """Write a unit's result (:func:`~dualmpc.sweep.units.compute_unit`) with its manifest, atomically.

    Parameters
    ----------
    path : Path
        The unit file (``units/`` + :attr:`Unit.name`).
    result : dict
        Arrays, plus the plain entries ``_backend`` and ``_seconds`` (kept in the manifest).
    config_hash : str
        The sweep's :meth:`~dualmpc.sweep.config.SweepConfig.config_hash`.
    unit : Unit
    """
    arrays = {k: np.asarray(x) for k, x in result.items() if not k.startswith("_")}
    meta = {
        "format": _UNIT_FORMAT,
        "schema_version": SWEEP_SCHEMA_VERSION,
        "config_hash": config_hash,
        "point": unit.point,
        "episodes": [unit.lo, unit.hi],
        "backend": result.get("_backend", "?"),
        "seconds": float(result.get("_seconds", float("nan"))),
        "versions": result.get("_versions") or runtime_versions(),
        "digest": _digest(arrays),
    }
    payload: dict[str, Any] = {"__meta__": np.array(json.dumps(meta)), **arrays}
    with atomic_target(path) as tmp, open(tmp, "wb") as fh:  # a handle: numpy would add ".npz" to a name
        np.savez_compressed(fh, **payload)


def read_unit(path: Path, *, config_hash: str, unit: Unit) -> tuple[dict[str, Any] | None, str]:
    """Read a unit file and check that it is whole and this unit's.

    Returns
    -------
    arrays : dict or None
        The unit's arrays and, under ``"__meta__"``, its manifest; None when the file is not usable.
    why : str
        ``"ok"``, ``"missing"``, or why the file is not usable (unreadable, another schema or
        configuration, another unit, a content digest mismatch).
    """
    if not path.exists():
        return None, "missing"
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # our handle: closed even if np.load fails
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("__meta__")))
    except Exception as exc:  # a truncated or corrupt zip raises many kinds of error
        return None, f"unreadable ({type(exc).__name__}: {exc})"
    if meta.get("format") != _UNIT_FORMAT or meta.get("schema_version") != SWEEP_SCHEMA_VERSION:
        return None, f"not a unit file of sweep schema {SWEEP_SCHEMA_VERSION}"
    if meta.get("config_hash") != config_hash:
        return None, "from another sweep configuration"
    if meta.get("point") != unit.point or meta.get("episodes") != [unit.lo, unit.hi]:
        return None, "for another point or episode range"
    if _digest(arrays) != meta.get("digest"):
        return None, "corrupt (content digest mismatch)"
    arrays["__meta__"] = meta
    return arrays, "ok"


# ---------------------------------------------------------------------------------------------
# the folder: manifest, lock, resume
# ---------------------------------------------------------------------------------------------


def prepare_out(out: Path) -> None:
    """Create the output folder and its ``units/`` folder, and check that both are writable.

    Raises
    ------
    ConfigError
        Naming ``out``, before any work is done.
    """
    check_writable_folder(out, name="out")
    check_writable_folder(out / UNITS_DIR, name="out")


def _manifest(sweep: SweepConfig) -> dict[str, Any]:
    return {
        "format": _SWEEP_FORMAT,
        "schema_version": SWEEP_SCHEMA_VERSION,
        "config_hash": sweep.config_hash(),
        "config": sweep.canonical(),
        "points": len(sweep.points),
        "units": [{"file": u.name, "point": u.point, "episodes": [u.lo, u.hi]} for u in sweep.units()],
        "dualmpc_version": __version__,
        "versions": runtime_versions(),
        "version_changes": [],
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def check_manifest(out: Path, sweep: SweepConfig) -> bool:
    """Whether ``out`` already holds ``sweep``.

    Returns
    -------
    bool
        True if ``out`` holds this sweep, False if it holds no sweep manifest.

    Raises
    ------
    SweepConfigChangedError
        When ``out`` holds a sweep of another config (the message lists what changed) or schema.
    SweepError
        When the manifest is unreadable or not a sweep manifest.
    """
    path = out / MANIFEST
    if not path.exists():
        return False
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SweepError(f"{path}: expected a readable sweep manifest, found {exc}; use another --out") from None
    if not isinstance(old, dict) or old.get("format") != _SWEEP_FORMAT:
        raise SweepError(f"{path}: expected a dualmpc sweep manifest, found other content; use another --out")
    if old.get("schema_version") != SWEEP_SCHEMA_VERSION:
        raise SweepConfigChangedError(
            f"{out}: holds a sweep of schema version {old.get('schema_version')}, expected {SWEEP_SCHEMA_VERSION}; "
            "refusing to resume. Use another --out, or delete the folder to start over"
        )
    if old.get("config_hash") != sweep.config_hash():
        changes = config_changes(old.get("config", {}), sweep.canonical()) or ["(the canonical TOML differs)"]
        raise SweepConfigChangedError(
            f"{out}: holds a sweep of another configuration; refusing to resume. Changed: "
            + "; ".join(changes)
            + ". Use another --out, or delete the folder to start over"
        )
    return True


def stored_config(out: Path, *, expect: SweepConfig | None = None) -> SweepConfig:
    """The sweep recorded in the manifest of ``out``.

    Parameters
    ----------
    out : Path
    expect : SweepConfig, optional
        The folder must hold this sweep (:func:`check_manifest`).

    Raises
    ------
    SweepError
        When ``out`` has no manifest, or one that is unreadable or whose hash does not match its config.
    SweepConfigChangedError
        When ``expect`` is given and the folder holds another sweep.
    """
    path = out / MANIFEST
    if not path.exists():
        raise SweepError(f"{out}: expected a sweep folder with {MANIFEST}, found none")
    if expect is not None:
        check_manifest(out, expect)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
        stored = SweepConfig.from_dict(manifest["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SweepError(f"{path}: expected a readable sweep manifest, found {type(exc).__name__}: {exc}") from None
    if manifest.get("config_hash") != stored.config_hash():
        raise SweepError(f"{path}: the config hash does not match its config (edited by hand?)")
    return stored


@contextlib.contextmanager
def folder_lock(out: Path) -> Iterator[None]:
    """Hold the folder's advisory lock (``.sweep.lock``) for the block.

    Raises
    ------
    SweepError
        When another process holds it.
    """
    fh = open(out / ".sweep.lock", "a")  # held for the whole block
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SweepError(f"{out}: another dualmpc sweep is writing to this folder (lock held)") from None
        yield
    finally:
        fh.close()


def recorded_versions(manifest: dict[str, Any]) -> list[dict[str, Any]]:
    """Every set of versions a sweep folder's units may come from: the first, then each accepted change."""
    first = manifest.get("versions")
    return [v for v in [first, *(c.get("to") for c in manifest.get("version_changes", []))] if v]


def version_changes(old: dict[str, Any] | None, new: dict[str, Any]) -> list[str]:
    """``["numpy: 1.26.4 -> 2.0.0", ...]``; every key for ``old = None`` (a folder that recorded none)."""
    if not old:
        return [
            "versions: not recorded (a folder of an older dualmpc) -> " + ", ".join(f"{k} {v}" for k, v in new.items())
        ]
    return [f"{k}: {old.get(k)} -> {new.get(k)}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def check_versions(
    out: Path, *, allow_version_change: bool, say: Callable[[str], None] | None = None, accept: bool = True
) -> None:
    """Refuse to resume in ``out`` with other versions of dualmpc, numpy, numba or Python than its units'.

    With ``allow_version_change`` the change is said (``say``) and appended to the manifest's
    ``version_changes`` (with ``accept``).

    Raises
    ------
    SweepVersionChangedError
        Listing what changed, and the way to accept it.
    """
    path = out / MANIFEST
    manifest = json.loads(path.read_text(encoding="utf-8"))
    now = runtime_versions()
    known = recorded_versions(manifest)
    if now in known and known[-1] == now:
        return
    changed = version_changes(known[-1] if known else None, now)
    if not allow_version_change:
        raise SweepVersionChangedError(
            f"{out}: holds units computed with other versions; refusing to mix them. Changed: " + "; ".join(changed)
            + ". Resume with the versions above, or accept the mix with dualmpc sweep --allow-version-change "
            "(recorded in the manifest), or use another --out"
        )  # fmt: skip
    if say is not None:
        say(f"versions changed since this sweep's units were computed ({'; '.join(changed)}); resuming as asked "
            f"(--allow-version-change), recorded in {path}")  # fmt: skip
    if accept:
        manifest.setdefault("version_changes", []).append(
            {"from": known[-1] if known else None, "to": now, "at": datetime.now(UTC).isoformat(timespec="seconds")}
        )
        write_text_atomic(path, json.dumps(manifest, indent=1) + "\n")


def open_folder(
    out: Path, sweep: SweepConfig, *, allow_version_change: bool = False, say: Callable[[str], None] | None = None
) -> bool:
    """Start or resume ``sweep`` in ``out`` (call it holding :func:`folder_lock`).

    Checks the manifest (:func:`check_manifest`) and the versions its units were computed with
    (:func:`check_versions`), writes it for a new sweep, writes the canonical ``sweep_config.toml``
    and removes temporary unit files a killed run left behind.

    Returns
    -------
    bool
        True when the folder already held this sweep (a resume).

    Raises
    ------
    SweepVersionChangedError
        A resume with other versions of dualmpc, numpy, numba or Python, not allowed.
    """
    resumed = check_manifest(out, sweep)
    if resumed:
        check_versions(out, allow_version_change=allow_version_change, say=say)
    if not resumed:
        write_text_atomic(out / MANIFEST, json.dumps(_manifest(sweep), indent=1) + "\n")
    write_text_atomic(out / CONFIG_FILE, sweep.to_toml())
    for stale in (out / UNITS_DIR).glob(f".p*_e*.npz.*{TMP_SUFFIX}"):
        with contextlib.suppress(OSError):
            stale.unlink()
    return resumed


def units_to_compute(out: Path, sweep: SweepConfig, say: Callable[[str], None]) -> list[Unit]:
    """The units of ``sweep`` without a usable file in ``out``; ``say`` gets a line for each unusable one."""
    config_hash = sweep.config_hash()
    todo: list[Unit] = []
    for u in sweep.units():
        _arrays, why = read_unit(out / UNITS_DIR / u.name, config_hash=config_hash, unit=u)
        if why != "ok":
            todo.append(u)
            if why != "missing":
                say(f"unit {u.name}: {why}; recomputing it")
    return todo
