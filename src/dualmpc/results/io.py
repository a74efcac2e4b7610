"""Reading and writing results files (netCDF, h5netcdf engine), atomically."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import xarray as xr

from dualmpc._files import write_with
from dualmpc.exceptions import ConfigError, ResultsError

__all__ = ["check_attrs_writable", "read_results", "write_results"]


def write_results(ds: xr.Dataset, path: str | Path) -> Path:
    """Write ``ds`` to netCDF atomically: a temporary file in the same folder, then a rename.

    An interrupted or failed write leaves no partial file at ``path`` (an existing file there
    stays as it was).
    """
    target = Path(path)
    folder = target.parent
    if not folder.exists():
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"out: expected a writable folder, found {exc.strerror}: {folder}") from None
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"out: expected a writable folder, found no write permission: {folder}")
    write_with(target, lambda tmp: ds.to_netcdf(tmp, engine="h5netcdf"))
    return target


def check_attrs_writable(attrs: Mapping[str, Any], *, names: Mapping[str, str] | None = None) -> None:
    """Dry-write ``attrs`` into an in-memory netCDF file, so that a value the results file cannot store fails now.

    Called before a study runs (a seed beyond 64 bits, a string that is not valid UTF-8 would otherwise
    fail only at the final write, after all the work).

    Parameters
    ----------
    attrs : mapping
        The Dataset attributes to be written.
    names : mapping, optional
        The argument or config key to name for an attribute (e.g. ``{"seed": "study.seed"}``).

    Raises
    ------
    ConfigError
        Naming the key, what the file can hold and what was found.
    """
    try:
        xr.Dataset(attrs=dict(attrs)).to_netcdf(engine="h5netcdf")
        return
    except Exception:  # find the attribute to blame, one at a time
        pass
    for key, value in attrs.items():
        try:
            xr.Dataset(attrs={key: value}).to_netcdf(engine="h5netcdf")
        except Exception as exc:
            shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
            raise ConfigError(
                f"{(names or {}).get(key, key)}: expected a value a netCDF attribute can hold (a number within 64 "
                f"bits, UTF-8 text, a list of those), found {shown} ({type(exc).__name__}: {exc})"
            ) from None
    xr.Dataset(attrs=dict(attrs)).to_netcdf(engine="h5netcdf")  # pragma: no cover - fails above, key by key


def read_results(path: str | Path) -> xr.Dataset:
    """Read a results file written by :func:`write_results` (loaded into memory)."""
    p = Path(path)
    if not p.is_file():
        raise ResultsError(f"results file: expected an existing netCDF file, found nothing at {p}")
    try:
        with xr.open_dataset(p, engine="h5netcdf") as ds:
            out = ds.load()
    except Exception as exc:
        raise ResultsError(f"results file: expected a readable netCDF file, found an error: {exc}") from None
    if "schema_version" not in out.attrs or "x" not in out:
        raise ResultsError(f"results file: expected a dualmpc results file, found other content in {p}")
    return out
