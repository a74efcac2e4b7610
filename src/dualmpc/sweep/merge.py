"""Merging a sweep's unit files into the sweep Dataset; :func:`collect_sweep` and :func:`read_sweep`.

Dimensions: one per swept field (named by its key, e.g. ``alpha``, ``N``; a whole table by the
table's name) in grid mode, or ``point`` in list mode (the swept fields are coordinates along it),
then the study dimensions ``stat``, ``method``, ``model``, ``episode``, ``time``, ``state``,
``input``. Per-time variables (names as in the summary form) have dims ``(*point_dims, stat,
method|model, time[, state|input])``; per-episode ones ``(*point_dims, method|model, episode)``.
Points with fewer steps, episodes, states or inputs than others are padded with NaN.
A sweep with constraints (D-SAFETY) also holds the per-episode safety records ``ep_violation_steps``,
``ep_violation_max``, ``ep_failure``, ``ep_fallback_steps``, ``ep_slack_mean`` ``(*point_dims, method,
episode)`` and, per point and method ``(*point_dims, method)``, the summary of the study report's safety
table (:func:`~dualmpc.analysis.report.safety_table`): ``failure_count``, ``safety_episodes`` (the
episodes counted: finished and not diverged), ``failure_rate`` with its 95% Wilson interval
``failure_rate_low`` / ``failure_rate_high`` (:func:`~dualmpc.analysis.stats.wilson_interval`),
``violation_cvar90`` (:func:`~dualmpc.analysis.stats.cvar` at level 0.9 of the episodes' largest
violation) and ``violation_max``; NaN at a point without constraints or without counted episodes. The
per-time statistics are the root of the fixed binary tree over episodes
(:func:`~dualmpc.sweep.units.combine_nodes`, D-SWEEP-EXACT). ``sweep.nc`` is netCDF chunked one
point per chunk, zlib-compressed, written atomically.

A **partial** sweep (:func:`collect_sweep` with ``allow_partial=True``, ``dualmpc sweep --partial``)
merges the finished units only; it is labelled: ``attrs["complete"] = 0``, ``units_done`` /
``units_total``, per point ``episodes_done`` and ``point_complete``; missing episodes are NaN
in the ``ep_*`` variables and the per-time statistics of a point cover only its finished
episodes (D-SWEEP-RESUME). Without ``allow_partial`` an incomplete folder raises
:class:`~dualmpc.exceptions.SweepIncompleteError`.
"""

from __future__ import annotations

import json
import logging
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from dualmpc._version import __version__
from dualmpc.analysis.report import CVAR_LEVEL, safety_table
from dualmpc.exceptions import SweepError, SweepIncompleteError
from dualmpc.results.io import write_results
from dualmpc.results.running import NBINS, RunningSummary
from dualmpc.results.schema import EPISODE_VARIABLES, STATS, SUMMARY_VARIABLES, VARIABLES
from dualmpc.sweep.config import RESERVED_DIMS, SweepConfig, SweepPoint, field_value
from dualmpc.sweep.store import (
    PARTIAL_FILE,
    RESULT_FILE,
    SWEEP_SCHEMA_VERSION,
    UNITS_DIR,
    read_unit,
    stored_config,
)
from dualmpc.sweep.units import (
    EP_MODEL_VARIABLES,
    Moments,
    Unit,
    cell_layout,
    combine_nodes,
    episode_variables,
)

__all__ = ["collect_sweep", "merge_folder", "read_sweep", "write_sweep"]

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]


def collect_sweep(
    out: str | Path,
    *,
    allow_partial: bool = False,
    write: bool = True,
    command: str | None = None,
    sweep: SweepConfig | None = None,
) -> xr.Dataset:
    """Merge the finished units of the sweep in ``out`` (no computing).

    Parameters
    ----------
    out : str or Path
        A sweep's output folder.
    allow_partial : bool
        Return the finished part of an incomplete sweep, labelled partial (``attrs["complete"] = 0``,
        ``units_done``, per point ``episodes_done``) instead of raising.
    write : bool
        Also write the Dataset: ``sweep.nc`` when complete, else ``sweep_partial.nc`` (never ``sweep.nc``).
    command : str, optional
        Stored in the Dataset's attributes.
    sweep : SweepConfig, optional
        The folder must hold this sweep.

    Returns
    -------
    xarray.Dataset
        Complete: the same Dataset as :func:`~dualmpc.sweep.execute.run_sweep`.

    Raises
    ------
    SweepIncompleteError
        When units are missing and not ``allow_partial``.
    SweepConfigChangedError
        When ``sweep`` is given and the folder holds another.
    SweepError
        When ``out`` holds no readable sweep manifest.
    """
    folder = Path(out)
    stored = stored_config(folder, expect=sweep)
    ds = merge_folder(folder, stored, allow_partial=allow_partial, command=command)
    if write:
        write_sweep(ds, folder)
    return ds


def read_sweep(path: str | Path) -> xr.Dataset:
    """Read a ``sweep.nc`` (or ``sweep_partial.nc``), loaded into memory.

    Raises
    ------
    SweepError
        When there is no file, it is not readable netCDF, or not a sweep Dataset (``attrs["form"]``).
    """
    p = Path(path)
    if not p.is_file():
        raise SweepError(f"sweep file: expected an existing netCDF file, found nothing at {p}")
    try:
        with xr.open_dataset(p, engine="h5netcdf") as ds:
            out = ds.load()
    except Exception as exc:
        raise SweepError(f"sweep file: expected a readable netCDF file, found an error: {exc}") from None
    if out.attrs.get("form") != "sweep":
        raise SweepError(f"sweep file: expected a dualmpc sweep file, found other content in {p}")
    return out


def write_sweep(ds: xr.Dataset, folder: Path) -> Path:
    """Write a merged Dataset into ``folder``: ``sweep.nc`` if complete, else ``sweep_partial.nc``.

    netCDF storage is chunked one point per chunk, zlib-compressed (set as the encoding of ``ds``);
    the write is atomic (:func:`~dualmpc.results.dataset.write_results`).

    Returns
    -------
    Path
        The file written.
    """
    target = folder / (RESULT_FILE if ds.attrs["complete"] else PARTIAL_FILE)
    return write_results(_with_encoding(ds), target)


def _pad_to(arr: F64, shape: tuple[int, ...]) -> F64:
    if arr.shape == shape:
        return arr
    full = np.full(shape, np.nan)
    full[tuple(slice(0, s) for s in arr.shape)] = arr
    return full


def _stack(per_point: list[F64 | None]) -> F64:
    present = [a for a in per_point if a is not None]
    ndim = present[0].ndim
    shape = tuple(max(a.shape[i] for a in present) for i in range(ndim))
    return np.stack([np.full(shape, np.nan) if a is None else _pad_to(a, shape) for a in per_point])


def _merge_point(
    folder: Path, sweep: SweepConfig, point: SweepPoint, units: list[Unit], config_hash: str
) -> dict[str, Any]:
    """One point's statistics from its usable unit files (unusable ones are logged and left out)."""
    cfg = point.config
    layout = cell_layout(cfg)
    cells = sum(int(np.prod(s)) for _, s in layout)
    E = cfg.study.episodes
    M = len(cfg.study.methods)
    K = M + 1
    nodes: dict[tuple[int, int], Moments] = {}
    vmin, vmax = np.full(cells, np.inf), np.full(cells, -np.inf)
    hist = np.zeros(cells * NBINS, dtype=np.int64)
    ep: dict[str, F64] = {
        name: np.full((K if name in EP_MODEL_VARIABLES else M, E), np.nan) for name in episode_variables(cfg)
    }
    traces = np.full((E, cells), np.nan) if sweep.traces else None
    done = np.zeros(E, dtype=bool)
    units_done = 0
    backends: set[str] = set()
    for u in units:
        arrays, why = read_unit(folder / UNITS_DIR / u.name, config_hash=config_hash, unit=u)
        if arrays is None:
            if why != "missing":
                logger.warning("unit %s: %s; left out of the merge", u.name, why)
            continue
        if arrays["node_count"].shape[1] != cells:
            logger.warning(
                "unit %s: expected %d cells, found %d; left out", u.name, cells, arrays["node_count"].shape[1]
            )
            continue
        lacking = [name for name in ep if f"ep:{name}" not in arrays]
        if lacking:  # e.g. a constrained unit computed before units kept the safety records
            logger.warning("unit %s: expected the per-episode variables %s, found none; left out", u.name, lacking)
            continue
        units_done += 1
        backends.add(str(arrays["__meta__"].get("backend")))
        for i, (j, k) in enumerate(zip(arrays["node_level"], arrays["node_index"], strict=True)):
            nodes[(int(j), int(k))] = (arrays["node_count"][i], arrays["node_mean"][i], arrays["node_m2"][i])
        vmin = np.minimum(vmin, arrays["min"])
        vmax = np.maximum(vmax, arrays["max"])
        hist[arrays["hist_key"]] += arrays["hist_count"]
        for name in ep:
            ep[name][:, u.lo : u.hi] = arrays[f"ep:{name}"]
        if traces is not None:
            traces[u.lo : u.hi] = arrays["traces"]
        done[u.lo : u.hi] = True
    count, mean, m2 = combine_nodes(nodes, cells)
    rs = RunningSummary((cells,))
    rs.count, rs.mean, rs.m2, rs.min, rs.max = count, mean, m2, vmin, vmax
    rs.hist = hist.reshape(cells, NBINS)
    stats = rs.result()
    out: dict[str, Any] = {"stats": {}, "ep": ep, "traces": {}, "episodes_done": int(done.sum()),
                           "units_done": units_done, "units_total": len(units), "backends": backends}  # fmt: skip
    offset = 0
    for name, shape in layout:
        size = int(np.prod(shape))
        out["stats"][name] = stats[:, offset : offset + size].reshape(len(STATS), *shape)
        if traces is not None:
            tr = traces[:, offset : offset + size].reshape(E, *shape)
            out["traces"][name] = np.moveaxis(tr, 0, 1)  # (method|model, episode, time, ...)
        offset += size
    return out


def _coord_values(values: list[Any]) -> Any:
    if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in values):
        return np.array(values, dtype=np.int64 if all(isinstance(x, int) for x in values) else np.float64)
    if all(isinstance(x, str) for x in values):
        return np.array(values, dtype=str)
    return np.array([json.dumps(x, sort_keys=True) for x in values], dtype=str)


def merge_folder(folder: Path, sweep: SweepConfig, *, allow_partial: bool, command: str | None) -> xr.Dataset:
    """The sweep Dataset from the unit files of ``sweep`` in ``folder`` (see the module docstring).

    Parameters
    ----------
    folder : Path
    sweep : SweepConfig
        The folder's sweep (its config hash selects the unit files).
    allow_partial : bool
        Merge the finished units of an incomplete sweep, labelled partial, instead of raising.
    command : str, optional
        Stored as ``attrs["command"]``.

    Raises
    ------
    SweepIncompleteError
        When units are missing and not ``allow_partial``.
    """
    config_hash = sweep.config_hash()
    units = sweep.units()
    by_point: dict[int, list[Unit]] = {p.index: [] for p in sweep.points}
    for u in units:
        by_point[u.point].append(u)
    merged = [_merge_point(folder, sweep, p, by_point[p.index], config_hash) for p in sweep.points]
    units_done = sum(m["units_done"] for m in merged)
    complete = units_done == len(units)
    if not complete and not allow_partial:
        missing = [u.name for u in units if not (folder / UNITS_DIR / u.name).exists()]
        raise SweepIncompleteError(
            f"{folder}: {units_done} of {len(units)} units are done (missing e.g. {missing[:3]}); run the sweep "
            "again to compute them, or collect with allow_partial=True (dualmpc sweep --partial) for a labelled "
            "partial result"
        )
    pdims, pshape = sweep.dims, sweep.shape

    def grid(a: NDArray[Any]) -> NDArray[Any]:
        return a.reshape(*pshape, *a.shape[1:])

    cfg0 = sweep.points[0].config
    methods = list(cfg0.study.methods)
    models = [*methods, "true"]
    data: dict[str, Any] = {}
    for name, svar in SUMMARY_VARIABLES.items():
        dims, desc = svar.dims, svar.meaning
        per = [m["stats"].get(name) for m in merged]
        if all(a is None for a in per):
            continue
        data[name] = xr.Variable(
            (*pdims, *dims),
            grid(_stack(per)),
            attrs={"long_name": name, "description": desc + " (statistics over episodes)"},
        )
        if sweep.traces:
            first = dims[1]
            tdims = (first, "episode", *dims[2:])
            data[f"trace_{name}"] = xr.Variable(
                (*pdims, *tdims), grid(_stack([m["traces"].get(name) for m in merged])),
                attrs={"long_name": f"trace_{name}", "description": desc + " (every episode)"},
            )  # fmt: skip
    for name in [*EPISODE_VARIABLES, *EP_MODEL_VARIABLES]:
        per = [m["ep"].get(name) for m in merged]
        if all(a is None for a in per):
            continue
        data[name] = xr.Variable((*pdims, *VARIABLES[name].dims), grid(_stack(per)), attrs=VARIABLES[name].attrs())
    P = len(sweep.points)

    def per_point(vals: list[Any], dtype: Any) -> NDArray[Any]:
        return np.array(vals, dtype=dtype).reshape(pshape)

    data["episodes"] = xr.Variable(pdims, per_point([p.config.study.episodes for p in sweep.points], np.int64),
                                   attrs={"description": "episodes of the point's study"})  # fmt: skip
    data["episodes_done"] = xr.Variable(pdims, per_point([m["episodes_done"] for m in merged], np.int64),
                                        attrs={"description": "episodes whose units are finished and merged"})  # fmt: skip
    data["point_complete"] = xr.Variable(
        pdims, per_point([int(m["units_done"] == m["units_total"]) for m in merged], np.int8),
        attrs={"description": "1 if every unit of the point is merged"},
    )  # fmt: skip
    data["point_index"] = xr.Variable(pdims, per_point(list(range(P)), np.int64),
                                      attrs={"description": "index of the point (unit files pPPPPP_...)"})  # fmt: skip
    data["point_config_toml"] = xr.Variable(pdims, per_point([p.config.to_toml() for p in sweep.points], object),
                                            attrs={"description": "the point's full study config"})  # fmt: skip
    T_max = max(p.config.study.steps for p in sweep.points)
    E_max = max(p.config.study.episodes for p in sweep.points)
    n_max = max(p.config.system.build().n for p in sweep.points)
    m_max = max(p.config.system.build().m for p in sweep.points)
    coords: dict[str, Any] = {
        "stat": list(STATS),
        "method": methods,
        "episode": np.arange(E_max),
        "time": np.arange(T_max + 1),
        "state": [f"x{i + 1}" for i in range(n_max)],
        "input": [f"u{i + 1}" for i in range(m_max)],
    }
    if any(p.config.study.post_learning for p in sweep.points):
        coords["model"] = models
    Ts = {p.config.system.Ts for p in sweep.points}
    if len(Ts) == 1:
        coords["t_seconds"] = ("time", Ts.pop() * np.arange(T_max + 1), {"long_name": "time", "units": "s"})
    else:
        data["Ts"] = xr.Variable(
            pdims, per_point([p.config.system.Ts for p in sweep.points], np.float64),
            attrs={"description": "sampling time Ts of the point (t = Ts * time)", "units": "s"},
        )  # fmt: skip
    if sweep.mode == "grid":
        for d, f in enumerate(sweep.fields):
            vals = sweep.canonical()["sweep"]["grid"][f]
            coords[pdims[d]] = (pdims[d], _coord_values(vals), {"field": f})
    else:
        for f in sweep.fields:
            name = f.partition(".")[2] or f
            name = f.replace(".", "_") if name in RESERVED_DIMS or name in coords else name
            vals = [field_value(p.config, f) for p in sweep.points]
            coords[name] = ("point", _coord_values(vals), {"field": f})
        coords["point"] = np.arange(P)
    ds = xr.Dataset(data, coords=coords)
    if "ep_failure" in ds:
        _add_safety_summary(ds, pdims, pshape, methods)
    backends = sorted(set().union(*(m["backends"] for m in merged)))
    ds.attrs.update(
        {
            "title": "dualmpc parameter sweep: dual vs certainty-equivalent MPC (Baltussen et al.)",
            "form": "sweep",
            "schema_version": SWEEP_SCHEMA_VERSION,
            "config_hash": config_hash,
            "sweep_config_toml": sweep.to_toml(),
            "mode": sweep.mode,
            "swept_fields": json.dumps(list(sweep.fields)),
            "point_dims": json.dumps(list(pdims)),
            "chunk_episodes": sweep.chunk_episodes,
            "complete": int(complete),
            "units_done": units_done,
            "units_total": len(units),
            "episodes_done": int(sum(m["episodes_done"] for m in merged)),
            "episodes_total": int(sum(p.config.study.episodes for p in sweep.points)),
            "backend": ",".join(backends),
            "exactness": "bit-identical for any chunking, worker count and scheduler (fixed binary tree over episodes)",
            "quantiles": "histogram estimates, 40 log bins per decade (relative error within one bin, ~6%)",
            "dualmpc_version": __version__,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "python": sys.version.split()[0],
            "numpy": np.__version__,
        }
    )
    if not complete:
        ds.attrs["partial"] = (
            f"PARTIAL: {units_done} of {len(units)} units; statistics of a point cover only its finished episodes "
            "(episodes_done); missing episodes are NaN"
        )
    if command is not None:
        ds.attrs["command"] = command
    return ds


_SAFETY_SUMMARY = {
    "failure_count": ("failures", "episodes whose true closed loop violates a state constraint (D-SAFETY)"),
    "safety_episodes": ("episodes", "episodes counted in the safety summary (finished, not diverged)"),
    "failure_rate": ("failure_rate", "share of the counted episodes that violate a state constraint"),
    "failure_rate_low": ("failure_low", "lower end of the 95% Wilson interval of failure_rate"),
    "failure_rate_high": ("failure_high", "upper end of the 95% Wilson interval of failure_rate"),
    "violation_cvar90": (
        "cvar_violation",
        f"CVaR at level {CVAR_LEVEL:g} of the episodes' largest violation (ep_violation_max)",
    ),
    "violation_max": ("max_violation", "largest violation over the counted episodes"),
}
"""Per point and method: sweep variable -> (field of :class:`~dualmpc.analysis.report.SafetyRow`, meaning)."""


def _add_safety_summary(ds: xr.Dataset, pdims: tuple[str, ...], pshape: tuple[int, ...], methods: list[str]) -> None:
    """Add the per-point safety summary (:data:`_SAFETY_SUMMARY`) from the per-episode records, in place."""
    out = {name: np.full((*pshape, len(methods)), np.nan) for name in _SAFETY_SUMMARY}
    for idx in np.ndindex(*pshape):
        point = ds.isel(dict(zip(pdims, idx, strict=True)))
        if not np.isfinite(point["ep_failure"].values).any():  # no constraints here, or nothing finished
            continue
        for row in safety_table(point):
            j = methods.index(row.method)
            for name, (key, _desc) in _SAFETY_SUMMARY.items():
                out[name][(*idx, j)] = float(getattr(row, key))
    for name, (_key, desc) in _SAFETY_SUMMARY.items():
        ds[name] = xr.Variable((*pdims, "method"), out[name], attrs={"long_name": name, "description": desc})


def _with_encoding(ds: xr.Dataset) -> xr.Dataset:
    """NetCDF storage chunked one point per chunk, zlib-compressed."""
    pdims = json.loads(ds.attrs["point_dims"])
    for name, var in ds.data_vars.items():
        if var.dtype.kind not in "fiu" or not var.dims:
            continue
        chunks = tuple(1 if d in pdims else var.sizes[d] for d in var.dims)
        ds[name].encoding = {"chunksizes": chunks, "zlib": True, "complevel": 4, "shuffle": True}
    return ds
