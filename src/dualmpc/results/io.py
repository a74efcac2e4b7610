"""Reading and writing results files (netCDF, h5netcdf engine), atomically."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import xarray as xr

from dualmpc._files import write_with
from dualmpc.exceptions import ConfigError, ResultsError

__all__ = ["STUDY_FORMS", "check_attrs_writable", "file_form", "read_results", "write_results"]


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


STUDY_FORMS = ("full", "summary")
"""The forms of a study's results file; a sweep's merged file has form ``"sweep"``."""


def file_form(ds: xr.Dataset) -> str:
    """What a netCDF Dataset is: ``"full"``, ``"summary"``, ``"sweep"`` (``attrs["form"]``), else ``"foreign"``.

    A file without the package's ``schema_version`` attribute, or with a form the package does not
    write, is ``"foreign"`` (written by another program).
    """
    form = ds.attrs.get("form")
    if "schema_version" not in ds.attrs or form not in (*STUDY_FORMS, "sweep"):
        return "foreign"
    if form in STUDY_FORMS and "x" not in ds:
        return "foreign"
    return str(form)


def _wrong_form_message(p: Path, form: str, ds: xr.Dataset) -> str:
    if form == "sweep":
        dims = ds.attrs.get("point_dims", [])
        if isinstance(dims, str):  # a JSON list
            try:
                dims = json.loads(dims)
            except ValueError:
                dims = [dims]
        dims = [str(d) for d in (dims if isinstance(dims, list) else [dims])]
        points = 1
        for d in dims:
            points *= int(ds.sizes.get(d, 1))
        return (
            f"results file {p}: expected a study's results (form 'full' or 'summary'), found a sweep's merged file "
            f"(form 'sweep', {points} points over {', '.join(dims)}); a sweep's report and figure are re-made by "
            f"`dualmpc sweep --config {p.parent / 'sweep_config.toml'}` (it computes nothing when every unit is "
            "done), and the comparisons per point are in its sweep_report.md"
        )
    return (
        f"results file {p}: expected a dualmpc results file (attribute form = 'full' or 'summary'), found a netCDF "
        f"file of another program (attributes: {', '.join(sorted(ds.attrs)[:8]) or 'none'}); `dualmpc report` and "
        "`dualmpc plot` read the results.nc that `dualmpc paper` writes"
    )


def read_results(path: str | Path, *, forms: tuple[str, ...] | None = None) -> xr.Dataset:
    """Read a results file written by :func:`write_results` (loaded into memory).

    Parameters
    ----------
    path : str or Path
    forms : tuple of str, optional
        The file forms accepted (:func:`file_form`); default any form the package writes.

    Raises
    ------
    ResultsError
        No file, not readable netCDF, a netCDF file of another program, or a form outside ``forms``;
        the message says what the file is and which command reads it.
    """
    p = Path(path)
    if not p.is_file():
        raise ResultsError(f"results file: expected an existing netCDF file, found nothing at {p}")
    try:
        with xr.open_dataset(p, engine="h5netcdf") as ds:
            out = ds.load()
    except Exception as exc:
        raise ResultsError(f"results file: expected a readable netCDF file, found an error: {exc}") from None
    form = file_form(out)
    if form == "foreign" or (forms is not None and form not in forms):
        raise ResultsError(_wrong_form_message(p, form, out))
    return out
