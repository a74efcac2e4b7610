"""Reading and writing results files (netCDF, h5netcdf engine), atomically."""

from __future__ import annotations

import os
from pathlib import Path

import xarray as xr

from dualmpc._files import write_with
from dualmpc.exceptions import ConfigError, ResultsError

__all__ = ["read_results", "write_results"]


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
