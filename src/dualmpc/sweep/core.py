"""Parameter sweeps: a grid or a list over any config fields, each point a study; resumable, parallel, exact.

A sweep is a base :class:`~dualmpc.study.config.StudyConfig` plus a ``[sweep]`` table (TOML)::

    [study]                      # the base study (any of the tables of `dualmpc config`)
    episodes = 20
    steps = 100

    [sweep]
    mode = "grid"                # "grid" (every combination) or "list" (the given points); inferred when omitted
    chunk_episodes = 64          # episodes per work unit (a unit is a point's chunk of episodes)
    traces = false               # also keep every per-episode, per-time trace (memory ~ episodes)
    backend = "numba"            # the compiled kernels (default) or "numpy" (see Exactness below)
    out = "results/sweep"        # output folder (the command's --out wins)

    [sweep.grid]                 # field path "table.key" of StudyConfig -> values
    "study.alpha" = { log = [1e-6, 1.0, 13] }    # 13 log-spaced values 10 ** linspace(-6, 0, 13), 15 digits
    "cost.N" = [2, 3]                            # an explicit list
    # { lin = [lo, hi, n] } is numpy.linspace; a whole table ("system" = [{...}, {...}]) replaces that table

    # or, mode = "list": one table per point, fields not given keep the base value
    # [[sweep.list]]
    # "study.alpha" = 0.1
    # "cost.N" = 2

Everything is checked before any work starts (:meth:`SweepConfig.from_dict`): unknown tables
or keys raise :class:`~dualmpc.exceptions.UnknownKeywordError` naming them (with a close
match), an empty grid, field or list and repeated grid values raise
:class:`~dualmpc.exceptions.ConfigError`, NaN or infinity raise
:class:`~dualmpc.exceptions.NonFiniteError` naming the field and position, and the
:class:`StudyConfig` of every point is built and validated up front (an error names the point).

Work units and exactness
------------------------
A **unit** is (point, episodes ``a .. b-1``), ``b - a <= chunk_episodes``: one call of
:func:`~dualmpc.study.run.run_study` with ``episode_range = (a, b)`` and one kernel thread (its full
form, so a worker's memory grows with ``chunk_episodes``: about 0.2 MB per episode at T = 100). Episode
``e`` has its own noise stream (:func:`~dualmpc.study.closed_loop.episode_noise`), so its numbers do
not depend on the unit, the worker or the machine it runs on. A unit keeps

* the per-episode statistics ``ep_*``, ``post_E_par``, ``ep_post_J_final`` of its episodes, exactly;
* for the per-time variables (those of the summary form, :data:`dualmpc.results.dataset.SUMMARY_VARIABLES`):
  the minimum, maximum and histogram counts (exact, order-free), and count, mean and M2 as
  nodes of one **fixed binary tree over the episode index**: leaf ``e`` is episode ``e``, node
  ``(j, k)`` covers episodes ``k 2^j .. (k+1) 2^j - 1`` and is Chan et al.'s pairwise merge of
  its two children. A unit stores the maximal aligned nodes inside its range (at most about
  ``2 log2(chunk)``, one when the chunk is a power of two and aligned). The merge joins sibling
  nodes bottom-up and folds the remaining ones in episode order.

Every node is computed by the same elementwise formula from the same numbers whoever computes
it, so the merged Dataset is **bit-identical** for any chunk size, any number of workers and any
scheduler (the tests compare with ``==``). This needs per-episode numbers that do not depend on
the batch an episode is computed in: the compiled kernels (``backend = "numba"``, the default,
pinned for every unit; ``run_study``'s ``"auto"`` would pick numpy or numba by job size) compute
each episode on its own; the numpy path vectorises over the batch and rounds differently with
its size, so with ``backend = "numpy"`` results are bit-identical across workers and schedulers
for a given ``chunk_episodes`` but agree only to rounding (~1e-15) across chunk sizes.
Per-time statistics agree with a single ``run_study(summary=True)`` to rounding, not bitwise,
because that one adds episodes sequentially. Caveat: a cluster whose workers differ in
numpy/numba versions or CPU instruction sets may round differently; the backend each unit
used is recorded.

Storage and resume
------------------
The output folder holds ``manifest.json`` (schema version, config hash = sha256 of the canonical
sweep TOML, the canonical config, the planned units), ``sweep_config.toml`` (the canonical
config; ``dualmpc sweep --config`` of it resumes the same sweep), ``units/pPPPPP_eAAAAAAA-BBBBBBB.npz``
(one per finished unit, written to a temporary file, fsynced, then renamed, so a kill -9 leaves
either a whole file or none) and ``sweep.nc`` (the merged Dataset, atomic, netCDF chunked one
point per chunk, zlib). Each unit file carries its own manifest: schema version, config hash,
point, episode range and a sha256 digest of its arrays; a missing, truncated, corrupt or foreign
unit file is recomputed (and said so). A rerun computes only the missing units and, by the
exactness above, gives the same Dataset as an uninterrupted run. A folder whose manifest has
another config hash is refused with the list of what changed (``study.steps: 20 -> 30``);
``chunk_episodes``, ``traces`` and ``backend`` count as config, the scheduler and worker count do not. One
run at a time may write to a folder (an advisory lock).

A **partial** sweep (:func:`collect_sweep` with ``allow_partial=True``, ``dualmpc sweep --partial``)
merges the finished units only; it is labelled: ``attrs["complete"] = 0``, ``units_done`` /
``units_total``, per point ``episodes_done`` and ``point_complete``; missing episodes are NaN
in the ``ep_*`` variables and the per-time statistics of a point cover only its finished
episodes. Without ``allow_partial`` an incomplete folder raises :class:`SweepIncompleteError`.

Execution
---------
``scheduler = "processes"`` (default): a local process pool (spawned, one worker per usable core);
``"serial"``: in this process (debugging); ``"local"``: a new Dask ``LocalCluster``;
``"tcp://HOST:8786"`` (any ``PROTOCOL://`` address): an existing Dask distributed cluster, whose
workers need this package installed. Dask comes with the ``sweep`` extra
(``pip install 'dualmpc[sweep]'``). Workers return unit results; this process writes every file,
so workers need no shared file system.

The Dataset
-----------
Dimensions: one per swept field (named by its key, e.g. ``alpha``, ``N``; a whole table by the
table's name) in grid mode, or ``point`` in list mode (the swept fields are coordinates along it),
then the study dimensions ``stat``, ``method``, ``model``, ``episode``, ``time``, ``state``,
``input``. Per-time variables (names as in the summary form) have dims ``(*point_dims, stat,
method|model, time[, state|input])``; per-episode ones ``(*point_dims, method|model, episode)``.
Points with fewer steps, episodes, states or inputs than others are padded with NaN.
"""

from __future__ import annotations

import contextlib
import difflib
import fcntl
import hashlib
import itertools
import json
import logging
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from dualmpc import _validate as v
from dualmpc._runtime import Backend
from dualmpc.exceptions import (
    ConfigError,
    DualMPCError,
    InvalidTypeError,
    NonFiniteError,
    OutOfRangeError,
    SweepConfigChangedError,
    SweepError,
    SweepIncompleteError,
    UnknownKeywordError,
)
from dualmpc.results.io import write_results
from dualmpc.results.running import NBINS, RunningSummary, bin_index
from dualmpc.results.schema import EPISODE_VARIABLES, STATS, SUMMARY_VARIABLES, VARIABLES
from dualmpc.study.config import SECTIONS, StudyConfig, paper_config, toml_value

__all__ = [
    "DEFAULT_CHUNK_EPISODES",
    "SWEEP_SCHEMA_VERSION",
    "SweepConfig",
    "SweepConfigChangedError",
    "SweepError",
    "SweepIncompleteError",
    "SweepPoint",
    "SweepProgress",
    "alpha_preset",
    "collect_sweep",
    "compare_methods",
    "load_sweep_config",
    "read_sweep",
    "render_sweep_report",
    "run_sweep",
    "where_dual_beats_ce",
]

logger = logging.getLogger(__name__)

F64 = NDArray[np.float64]

SWEEP_SCHEMA_VERSION = 1
"""Version of the unit files, the manifest and the sweep Dataset layout."""

DEFAULT_CHUNK_EPISODES = 64
"""Episodes per work unit unless ``[sweep] chunk_episodes`` says otherwise."""

MANIFEST = "manifest.json"
UNITS_DIR = "units"
RESULT_FILE = "sweep.nc"
PARTIAL_FILE = "sweep_partial.nc"
CONFIG_FILE = "sweep_config.toml"

_SWEEP_KEYS = ("mode", "grid", "list", "chunk_episodes", "traces", "backend", "out")
_NOT_SWEPT = {"study.methods": "every point must have the same applied methods (one `method` dimension)"}
_RESERVED_DIMS = {"stat", "method", "model", "episode", "time", "state", "input", "point"}
_EP_MODEL_VARIABLES = ("post_E_par", "ep_post_J_final")


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------


def _known_paths() -> list[str]:
    return [f"{t}.{f.name}" for t, klass in SECTIONS.items() for f in fields(klass)] + list(SECTIONS)


def _check_path(where: str, path: Any) -> str:
    """A field path "table.key" (or a whole "table") of StudyConfig; unknown ones raise, naming them."""
    if not isinstance(path, str):
        raise InvalidTypeError(f"{where}: expected a field path 'table.key' (a string), found {path!r}")
    known = _known_paths()
    if path in known:
        if path in _NOT_SWEPT:
            raise ConfigError(f"{where}: {path!r} cannot be swept: {_NOT_SWEPT[path]}")
        return path
    table = path.partition(".")[0]
    close = difflib.get_close_matches(path, known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    if table not in SECTIONS:
        raise UnknownKeywordError(
            f"{where}: unknown field {path!r}: expected 'table.key' with table among {sorted(SECTIONS)}, "
            f"found table {table!r}{hint}"
        )
    keys = sorted(f.name for f in fields(SECTIONS[table]))
    raise UnknownKeywordError(f"{where}: unknown field {path!r}: expected a key of [{table}] among {keys}{hint}")


def _check_finite(where: str, value: Any) -> None:
    """NaN or infinity anywhere in a (nested) value raise, naming the position."""
    if isinstance(value, bool):
        return
    if value is None:
        raise ConfigError(f"{where}: expected a value, found None")
    if isinstance(value, float) and not math.isfinite(value):
        raise NonFiniteError(f"{where}: expected a finite number, found {value!r}")
    if isinstance(value, list):
        for i, x in enumerate(value):
            _check_finite(f"{where}[{i}]", x)
    if isinstance(value, dict):
        for k, x in value.items():
            _check_finite(f"{where}.{k}", x)


def _spaced(where: str, spec: dict[str, Any]) -> list[Any]:
    """``{log = [lo, hi, n]}`` (``10 ** linspace(log10 lo, log10 hi, n)``) or ``{lin = [lo, hi, n]}``, to 15 digits."""
    kinds = sorted(spec)
    if kinds not in (["log"], ["lin"]):
        raise UnknownKeywordError(
            f"{where}: expected a list of values, {{log = [lo, hi, n]}} or {{lin = [lo, hi, n]}}, found keys {kinds}"
        )
    kind = kinds[0]
    args = spec[kind]
    if not isinstance(args, list) or len(args) != 3:
        raise ConfigError(f"{where}.{kind}: expected [lo, hi, n], found {args!r}")
    _check_finite(f"{where}.{kind}", args)
    low = 0.0 if kind == "log" else None  # a log grid needs positive ends
    lo = v.scalar(f"{where}.{kind}[0]", args[0], low=low, low_open=True)
    hi = v.scalar(f"{where}.{kind}[1]", args[1], low=low, low_open=True)
    count = v.integer(f"{where}.{kind}[2]", args[2], low=1)
    vals = 10.0 ** np.linspace(math.log10(lo), math.log10(hi), count) if kind == "log" else np.linspace(lo, hi, count)
    # rounded to 15 significant digits, so that 1e-05 is 1e-05 and not 9.999999999999999e-06
    return [float(f"{x:.15g}") for x in vals]


def _flatten_grid(where: str, grid: dict[str, Any]) -> dict[str, Any]:
    """Accept both ``"study.alpha" = ...`` and TOML's dotted ``study.alpha = ...`` (a nested table)."""
    out: dict[str, Any] = {}
    for key, val in grid.items():
        if key in SECTIONS and isinstance(val, dict) and not ({"log", "lin"} & set(val)):
            for sub, x in val.items():
                out[f"{key}.{sub}"] = x
        else:
            out[key] = val
    return out


def _set_field(data: dict[str, Any], path: str, value: Any) -> None:
    table, _, key = path.partition(".")
    if key:
        data.setdefault(table, {})[key] = value
    else:
        data[table] = value


def _get_field(cfg: StudyConfig, path: str) -> Any:
    table, _, key = path.partition(".")
    return cfg.to_dict()[table].get(key) if key else cfg.to_dict()[table]


def _plain(value: Any) -> Any:
    """JSON/TOML-ready plain value (numpy scalars and tuples converted)."""
    if isinstance(value, dict):
        return {str(k): _plain(x) for k, x in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(x) for x in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _describe(assign: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {_short(x)}" for k, x in assign.items()) or "the base config"


def _short(value: Any, limit: int = 60) -> str:
    text = json.dumps(_plain(value)) if not isinstance(value, str) else repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _label(value: Any) -> str:
    """A value as shown in the report (floats to 4 significant digits)."""
    if isinstance(value, float):
        return f"{value:.4g}"
    return _short(value, 40)


@dataclass(frozen=True)
class SweepPoint:
    """One point of a sweep: its index, its position in the grid, the swept values and its config."""

    index: int
    grid_index: tuple[int, ...]
    assignment: dict[str, Any]
    config: StudyConfig

    def describe(self) -> str:
        """``"study.alpha = 0.001, cost.N = 2"``."""
        return _describe(self.assignment)


@dataclass(frozen=True)
class SweepConfig:
    """A validated sweep: base config, swept fields and their values, and the unit size.

    Build it with :meth:`from_dict` (a TOML mapping), :meth:`create` (keywords) or
    :func:`load_sweep_config`; every point's :class:`StudyConfig` is built and validated then.

    Attributes
    ----------
    base : StudyConfig
    mode : {"grid", "list"}
    fields : tuple of str
        Swept field paths ("table.key" or a whole "table"), in order (grid: the dimensions).
    values : tuple
        Grid: one tuple of values per field. List: one dict (field -> value) per point.
    chunk_episodes : int
        Episodes per work unit.
    traces : bool
        Keep every per-episode per-time trace too.
    backend : {"numba", "numpy"}
        Compute backend of every unit (pinned, never chosen by job size: see the module note).
    out : str or None
        Output folder named by the config (the command's ``--out`` wins).
    """

    base: StudyConfig
    mode: str
    fields: tuple[str, ...]
    values: tuple[Any, ...]
    chunk_episodes: int = DEFAULT_CHUNK_EPISODES
    traces: bool = False
    backend: str = "numba"
    out: str | None = None
    points: tuple[SweepPoint, ...] = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", tuple(self._build_points()))
        methods = {tuple(p.config.study.methods) for p in self.points}
        if len(methods) > 1:
            raise ConfigError(f"sweep: expected the same study.methods at every point, found {sorted(methods)}")

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SweepConfig:
        """Build and validate from a mapping with the study tables and a ``[sweep]`` table."""
        if not isinstance(data, dict):
            raise InvalidTypeError(f"sweep config: expected a table, found {type(data).__name__}")
        data = dict(data)
        sweep = data.pop("sweep", None)
        if sweep is None:
            raise ConfigError("sweep config: expected a [sweep] table with a grid or a list, found none")
        if not isinstance(sweep, dict):
            raise InvalidTypeError(f"[sweep]: expected a table, found {type(sweep).__name__}")
        bad = sorted(set(sweep) - set(_SWEEP_KEYS))
        if bad:
            close = difflib.get_close_matches(bad[0], _SWEEP_KEYS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise UnknownKeywordError(f"[sweep]: expected keys among {sorted(_SWEEP_KEYS)}, found unknown {bad}{hint}")
        base = StudyConfig.from_dict(data)
        has_grid, has_list = "grid" in sweep, "list" in sweep
        if has_grid and has_list:
            raise ConfigError("[sweep]: expected either grid or list, found both")
        if not has_grid and not has_list:
            raise ConfigError("[sweep]: expected a grid (sweep.grid) or a list of points (sweep.list), found neither")
        mode = sweep.get("mode", "grid" if has_grid else "list")
        if mode not in ("grid", "list"):
            raise OutOfRangeError(f"sweep.mode: expected 'grid' or 'list', found {mode!r}")
        if (mode == "grid") != has_grid:
            raise ConfigError(
                f"sweep.mode: mode = {mode!r} needs sweep.{mode}, found sweep.{'grid' if has_grid else 'list'}"
            )
        chunk = v.integer("sweep.chunk_episodes", sweep.get("chunk_episodes", DEFAULT_CHUNK_EPISODES), low=1)
        traces = sweep.get("traces", False)
        if not isinstance(traces, bool):
            raise InvalidTypeError(f"sweep.traces: expected true or false, found {traces!r}")
        backend = sweep.get("backend", "numba")
        if backend not in ("numba", "numpy"):
            raise OutOfRangeError(f"sweep.backend: expected 'numba' or 'numpy', found {backend!r}")
        out = sweep.get("out")
        if out is not None and not isinstance(out, str):
            raise InvalidTypeError(f"sweep.out: expected a folder name (string), found {out!r}")
        if mode == "grid":
            grid = sweep["grid"]
            if not isinstance(grid, dict):
                raise InvalidTypeError(f"sweep.grid: expected a table of field -> values, found {grid!r}")
            grid = _flatten_grid("sweep.grid", grid)
            if not grid:
                raise ConfigError("sweep.grid: expected at least one field to sweep, found an empty grid")
            flds, vals = [], []
            for path, spec in grid.items():
                where = f"sweep.grid.{json.dumps(path)}"
                path = _check_path(where, path)
                if isinstance(spec, dict) and ({"log", "lin"} & set(spec) or path.count(".") == 1):
                    values = _spaced(where, spec)
                elif isinstance(spec, list):
                    values = spec
                else:
                    raise InvalidTypeError(
                        f"{where}: expected a list of values, {{log = [lo, hi, n]}} or {{lin = [lo, hi, n]}}, found {spec!r}"
                    )
                if not values:
                    raise ConfigError(f"{where}: expected at least one value, found an empty list")
                _check_finite(where, values)
                seen = [json.dumps(_plain(x), sort_keys=True) for x in values]
                dup = sorted({s for s in seen if seen.count(s) > 1})
                if dup:
                    raise ConfigError(
                        f"{where}: expected distinct values (they label a dimension), found repeated {dup}"
                    )
                flds.append(path)
                vals.append(tuple(_plain(x) for x in values))
            return cls(base=base, mode="grid", fields=tuple(flds), values=tuple(vals), chunk_episodes=chunk,
                       traces=traces, backend=backend, out=out)  # fmt: skip
        entries = sweep["list"]
        if not isinstance(entries, list):
            raise InvalidTypeError(f"sweep.list: expected a list of tables (one per point), found {entries!r}")
        if not entries:
            raise ConfigError("sweep.list: expected at least one point, found an empty list")
        flds = []
        points = []
        for i, entry in enumerate(entries):
            where = f"sweep.list[{i}]"
            if not isinstance(entry, dict):
                raise InvalidTypeError(f"{where}: expected a table of field -> value, found {entry!r}")
            entry = _flatten_grid(where, entry)
            if not entry:
                raise ConfigError(f"{where}: expected at least one field, found an empty table")
            for path, val in entry.items():
                _check_path(where, path)
                _check_finite(f"{where}.{json.dumps(path)}", val)
                if path not in flds:
                    flds.append(path)
            points.append({k: _plain(x) for k, x in entry.items()})
        return cls(base=base, mode="list", fields=tuple(flds), values=tuple(points), chunk_episodes=chunk,
                   traces=traces, backend=backend, out=out)  # fmt: skip

    @classmethod
    def create(
        cls,
        base: StudyConfig | None = None,
        *,
        grid: dict[str, Any] | None = None,
        points: Sequence[dict[str, Any]] | None = None,
        chunk_episodes: int = DEFAULT_CHUNK_EPISODES,
        traces: bool = False,
        backend: str = "numba",
        out: str | None = None,
    ) -> SweepConfig:
        """Build from keywords: ``SweepConfig.create(cfg, grid={"study.alpha": {"log": [1e-6, 1, 13]}})``."""
        base_cfg = paper_config() if base is None else base
        if not isinstance(base_cfg, StudyConfig):
            raise InvalidTypeError(f"base: expected a StudyConfig, found {type(base_cfg).__name__}")
        sweep: dict[str, Any] = {"chunk_episodes": chunk_episodes, "traces": traces, "backend": backend}
        if grid is not None:
            sweep["grid"] = grid
        if points is not None:
            sweep["list"] = list(points)
        if out is not None:
            sweep["out"] = out
        return cls.from_dict({**base_cfg.to_dict(), "sweep": sweep})

    def replace(
        self,
        *,
        chunk_episodes: int | None = None,
        traces: bool | None = None,
        out: str | None = None,
        **study: Any,
    ) -> SweepConfig:
        """A copy with sweep settings or base ``[study]`` keys (``episodes``, ``steps``, ...) changed.

        A base key that is swept cannot be changed here (the sweep's values would win); that raises.
        """
        swept = [k for k in study if f"study.{k}" in self.fields]
        if swept:
            raise ConfigError(f"replace: study.{swept[0]} is swept ({self.fields}); change it in the sweep's values")
        data = self._source_dict()
        base = self.base.replace(**study) if study else self.base
        data.update(base.to_dict())
        if chunk_episodes is not None:
            data["sweep"]["chunk_episodes"] = chunk_episodes
        if traces is not None:
            data["sweep"]["traces"] = traces
        if out is not None:
            data["sweep"]["out"] = out
        return SweepConfig.from_dict(data)

    def _source_dict(self) -> dict[str, Any]:
        sweep: dict[str, Any] = {"mode": self.mode, "chunk_episodes": self.chunk_episodes, "traces": self.traces,
                                 "backend": self.backend}  # fmt: skip
        if self.mode == "grid":
            sweep["grid"] = {f: list(vals) for f, vals in zip(self.fields, self.values, strict=True)}
        else:
            sweep["list"] = [dict(p) for p in self.values]
        if self.out is not None:
            sweep["out"] = self.out
        return {**self.base.to_dict(), "sweep": sweep}

    def _build_points(self) -> Iterator[SweepPoint]:
        base = self.base.to_dict()
        if self.mode == "grid":
            combos: list[tuple[tuple[int, ...], dict[str, Any]]] = [
                (idx, {f: self.values[d][i] for d, (f, i) in enumerate(zip(self.fields, idx, strict=True))})
                for idx in itertools.product(*(range(len(vals)) for vals in self.values))
            ]
        else:
            combos = [((i,), dict(p)) for i, p in enumerate(self.values)]
        for index, (gidx, assign) in enumerate(combos):
            data = json.loads(json.dumps(base))
            for path, val in assign.items():
                _set_field(data, path, val)
            try:
                cfg = StudyConfig.from_dict(data)
            except DualMPCError as exc:
                raise type(exc)(f"sweep point {index} ({_describe(assign)}): {exc}") from None
            yield SweepPoint(index=index, grid_index=gidx, assignment=assign, config=cfg)

    # ---- shape of the result ------------------------------------------------------------
    @property
    def dims(self) -> tuple[str, ...]:
        """The point dimensions of the result: one per swept field (grid) or ``("point",)`` (list)."""
        if self.mode == "list":
            return ("point",)
        names = [f.partition(".")[2] or f for f in self.fields]
        return tuple(
            f.replace(".", "_") if (names.count(n) > 1 or n in _RESERVED_DIMS) else n
            for f, n in zip(self.fields, names, strict=True)
        )

    @property
    def shape(self) -> tuple[int, ...]:
        """Sizes of :attr:`dims`."""
        return tuple(len(x) for x in self.values) if self.mode == "grid" else (len(self.values),)

    def units(self) -> list[Unit]:
        """Every work unit, in (point, episode) order."""
        out = []
        for p in self.points:
            E = p.config.study.episodes
            for a in range(0, E, self.chunk_episodes):
                out.append(Unit(point=p.index, lo=a, hi=min(E, a + self.chunk_episodes)))
        return out

    # ---- canonical form -----------------------------------------------------------------
    def canonical(self) -> dict[str, Any]:
        """The plain mapping that identifies the sweep's results (the out folder excluded)."""
        sweep: dict[str, Any] = {"mode": self.mode, "chunk_episodes": self.chunk_episodes, "traces": self.traces,
                                 "backend": self.backend}  # fmt: skip
        pts = self.points
        if self.mode == "grid":
            grid = {}
            for d, f in enumerate(self.fields):
                vals = []
                for i in range(len(self.values[d])):
                    pt = next(p for p in pts if p.grid_index[d] == i)
                    vals.append(_get_field(pt.config, f))
                grid[f] = vals
            sweep["grid"] = grid
        else:
            sweep["list"] = [{f: _get_field(p.config, f) for f in p.assignment} for p in pts]
        return json.loads(json.dumps({**self.base.to_dict(), "sweep": sweep}))

    def to_toml(self) -> str:
        """Canonical TOML (loads back with :func:`load_sweep_config` to the same :meth:`config_hash`)."""
        can = self.canonical()
        lines = [self.base.to_toml().rstrip("\n"), "", "# parameter sweep (see dualmpc.sweep.core)", "[sweep]"]
        sw = can["sweep"]
        for key in ("mode", "chunk_episodes", "traces", "backend"):
            lines.append(f"{key} = {toml_value(sw[key])}")
        if self.mode == "grid":
            lines += ["", "[sweep.grid]"]
            lines += [f"{json.dumps(f)} = {toml_value(vals)}" for f, vals in sw["grid"].items()]
        else:
            for entry in sw["list"]:
                lines += ["", "[[sweep.list]]"]
                lines += [f"{json.dumps(f)} = {toml_value(x)}" for f, x in entry.items()]
        return "\n".join(lines) + "\n"

    def config_hash(self) -> str:
        """sha256 of the canonical TOML (:meth:`to_toml`)."""
        return hashlib.sha256(self.to_toml().encode("utf-8")).hexdigest()


def load_sweep_config(path: str | Path) -> SweepConfig:
    """Read and validate a sweep TOML file (study tables plus ``[sweep]``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"sweep config file: expected a readable TOML file, found {exc.strerror}: {p}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"sweep config file {p}: expected valid TOML, found a syntax error: {exc}") from None
    return SweepConfig.from_dict(data)


def alpha_preset(
    *, episodes: int | None = None, steps: int | None = None, chunk_episodes: int | None = None
) -> SweepConfig:
    """The built-in alpha study: the paper's config, ``study.alpha`` on 13 log-spaced values 1e-6 .. 1.

    The paper shows alpha = 1 only; every other setting is the paper's (E = 20, T = 100 unless given).
    """
    base = paper_config()
    changes = {k: x for k, x in (("episodes", episodes), ("steps", steps)) if x is not None}
    if changes:
        base = base.replace(**changes)
    return SweepConfig.create(
        base,
        grid={"study.alpha": {"log": [1e-6, 1.0, 13]}},
        chunk_episodes=DEFAULT_CHUNK_EPISODES if chunk_episodes is None else chunk_episodes,
        out=str(Path("results") / "sweep_alpha"),
    )


# ---------------------------------------------------------------------------------------------
# units: the fixed binary tree over episodes
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, order=True)
class Unit:
    """A work unit: episodes ``lo .. hi-1`` of point ``point``."""

    point: int
    lo: int
    hi: int

    @property
    def name(self) -> str:
        """File name of the unit's result."""
        return f"p{self.point:05d}_e{self.lo:07d}-{self.hi:07d}.npz"


def _dyadic_cover(lo: int, hi: int) -> list[tuple[int, int]]:
    """Maximal aligned nodes ``(j, k)`` (episodes ``k 2^j .. (k+1) 2^j - 1``) covering ``lo .. hi-1``."""
    out = []
    a = lo
    while a < hi:
        j = 0
        while a % (2 << j) == 0 and a + (2 << j) <= hi:
            j += 1
        out.append((j, a >> j))
        a += 1 << j
    return out


Moments = tuple[F64, F64, F64]


def _merge(left: Moments, right: Moments) -> Moments:
    """Chan et al.'s pairwise merge of (count, mean, M2); elementwise, so it rounds the same for any batch."""
    nA, mA, qA = left
    nB, mB, qB = right
    n = nA + nB
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(n > 0, nB / np.maximum(n, 1.0), 0.0)
    delta = mB - mA
    return n, mA + delta * frac, qA + qB + delta * delta * nA * frac


def _leaves(values: F64) -> Moments:
    ok = ~np.isnan(values)
    return ok.astype(np.float64), np.where(ok, values, 0.0), np.zeros_like(values)


def _reduce_node(values: F64) -> Moments:
    """The tree node over ``2^j`` consecutive episodes (rows of ``values``), leaf pairs first."""
    n, mean, m2 = _leaves(values)
    while n.shape[0] > 1:
        n, mean, m2 = _merge((n[0::2], mean[0::2], m2[0::2]), (n[1::2], mean[1::2], m2[1::2]))
    return n[0], mean[0], m2[0]


def _combine(nodes: dict[tuple[int, int], Moments], cells: int) -> Moments:
    """Join sibling nodes bottom-up, then fold the rest in episode order (the fixed tree's root)."""
    nodes = dict(nodes)
    level = 0
    while nodes and level <= max(j for j, _ in nodes):
        for k in sorted(k for j, k in nodes if j == level):
            if k % 2 == 0 and (level, k) in nodes and (level, k + 1) in nodes:
                nodes[(level + 1, k // 2)] = _merge(nodes.pop((level, k)), nodes.pop((level, k + 1)))
        level += 1
    order = sorted(nodes, key=lambda jk: jk[1] << jk[0])
    acc: Moments = (np.zeros(cells), np.zeros(cells), np.zeros(cells))
    for i, key in enumerate(order):
        acc = nodes[key] if i == 0 else _merge(acc, nodes[key])
    return acc


def _layout(cfg: StudyConfig) -> list[tuple[str, tuple[int, ...]]]:
    """Per-time variables of a point and one episode's cell shape ((method|model), time T+1, [state|input])."""
    system = cfg.system.build()
    M, K, T = len(cfg.study.methods), len(cfg.study.methods) + 1, cfg.study.steps
    out = []
    for name, svar in SUMMARY_VARIABLES.items():
        dims = svar.dims
        if dims[1] == "model" and not cfg.study.post_learning:
            continue
        shape = [M if dims[1] == "method" else K, T + 1]
        if "state" in dims:
            shape.append(system.n)
        if "input" in dims:
            shape.append(system.m)
        out.append((name, tuple(shape)))
    return out


def _episode_names(cfg: StudyConfig) -> list[str]:
    return [*EPISODE_VARIABLES, *(_EP_MODEL_VARIABLES if cfg.study.post_learning else ())]


class _Task(NamedTuple):
    unit: Unit
    config: StudyConfig
    traces: bool
    backend: str


def _compute_unit(task: _Task) -> dict[str, Any]:
    """One unit in a worker: the study on its episodes, reduced to what the merge needs (module level: picklable)."""
    from dualmpc.study.run import run_study

    t0 = time.perf_counter()
    unit, cfg = task.unit, task.config
    backend: Backend = "numpy" if task.backend == "numpy" else "numba"
    ds = run_study(cfg, episode_range=(unit.lo, unit.hi), threads=1, backend=backend)
    e = unit.hi - unit.lo
    blocks = []
    for name, _shape in _layout(cfg):
        if name == "nonconvex_dual":
            q = ds["qp_path_dual"].transpose("method", "episode", ...).values
            arr = np.where(q < 0, np.nan, (q == 2).astype(np.float64))
        else:
            first = SUMMARY_VARIABLES[name].dims[1]
            arr = ds[name].transpose(first, "episode", ...).values.astype(np.float64)
        blocks.append(np.moveaxis(arr, 1, 0).reshape(e, -1))
    values = np.ascontiguousarray(np.concatenate(blocks, axis=1))
    cells = values.shape[1]
    out: dict[str, Any] = {}
    cover = _dyadic_cover(unit.lo, unit.hi)
    nodes = [_reduce_node(values[(k << j) - unit.lo : ((k + 1) << j) - unit.lo]) for j, k in cover]
    out["node_level"] = np.array([j for j, _ in cover], dtype=np.int64)
    out["node_index"] = np.array([k for _, k in cover], dtype=np.int64)
    out["node_count"] = np.stack([nd[0] for nd in nodes])
    out["node_mean"] = np.stack([nd[1] for nd in nodes])
    out["node_m2"] = np.stack([nd[2] for nd in nodes])
    ok = ~np.isnan(values)
    out["min"] = np.where(ok, values, np.inf).min(axis=0)
    out["max"] = np.where(ok, values, -np.inf).max(axis=0)
    b = bin_index(values)
    keys = (b + NBINS * np.arange(cells, dtype=np.int64)[None, :])[b >= 0]
    out["hist_key"], out["hist_count"] = np.unique(keys, return_counts=True)
    out["hist_count"] = out["hist_count"].astype(np.int64)
    for name in _episode_names(cfg):
        out[f"ep:{name}"] = np.asarray(ds[name].values, dtype=np.float64)
    if task.traces:
        out["traces"] = values
    out["_backend"] = str(ds.attrs.get("backend", "?"))
    out["_seconds"] = time.perf_counter() - t0
    return out


# ---------------------------------------------------------------------------------------------
# files: unit results, manifest, lock
# ---------------------------------------------------------------------------------------------


def _digest(arrays: dict[str, NDArray[Any]]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _write_unit(path: Path, result: dict[str, Any], *, config_hash: str, unit: Unit) -> None:
    """Atomic: a temporary file in the same folder, fsynced, then renamed over ``path``."""
    arrays = {k: np.asarray(x) for k, x in result.items() if not k.startswith("_")}
    meta = {
        "format": "dualmpc-sweep-unit",
        "schema_version": SWEEP_SCHEMA_VERSION,
        "config_hash": config_hash,
        "point": unit.point,
        "episodes": [unit.lo, unit.hi],
        "backend": result.get("_backend", "?"),
        "seconds": float(result.get("_seconds", float("nan"))),
        "digest": _digest(arrays),
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            payload: dict[str, Any] = {"__meta__": np.array(json.dumps(meta)), **arrays}
            np.savez_compressed(fh, **payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _read_unit(path: Path, *, config_hash: str, unit: Unit) -> tuple[dict[str, Any] | None, str]:
    """The unit's arrays and meta, or ``(None, why)`` if the file is missing, unreadable or not this unit."""
    if not path.exists():
        return None, "missing"
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # our handle: closed even if np.load fails
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("__meta__")))
    except Exception as exc:  # a truncated or corrupt zip raises many kinds of error
        return None, f"unreadable ({type(exc).__name__}: {exc})"
    if meta.get("format") != "dualmpc-sweep-unit" or meta.get("schema_version") != SWEEP_SCHEMA_VERSION:
        return None, f"not a unit file of sweep schema {SWEEP_SCHEMA_VERSION}"
    if meta.get("config_hash") != config_hash:
        return None, "from another sweep configuration"
    if meta.get("point") != unit.point or meta.get("episodes") != [unit.lo, unit.hi]:
        return None, "for another point or episode range"
    if _digest(arrays) != meta.get("digest"):
        return None, "corrupt (content digest mismatch)"
    arrays["__meta__"] = meta
    return arrays, "ok"


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, x in d.items():
        key = json.dumps(k) if "." in k else k
        out.update(_flatten(x, f"{prefix}.{key}" if prefix else key))
    return out


def _config_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    fo, fn = _flatten(old), _flatten(new)
    changes = []
    for key in sorted(set(fo) | set(fn)):
        a, b = fo.get(key, "(absent)"), fn.get(key, "(absent)")
        if a != b:
            changes.append(f"{key}: {_short(a)} -> {_short(b)}")
    return changes


def _manifest(sweep: SweepConfig) -> dict[str, Any]:
    from dualmpc._version import __version__

    return {
        "format": "dualmpc-sweep",
        "schema_version": SWEEP_SCHEMA_VERSION,
        "config_hash": sweep.config_hash(),
        "config": sweep.canonical(),
        "points": len(sweep.points),
        "units": [{"file": u.name, "point": u.point, "episodes": [u.lo, u.hi]} for u in sweep.units()],
        "dualmpc_version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def _check_manifest(out: Path, sweep: SweepConfig) -> bool:
    """True if ``out`` already holds this sweep; raise if it holds another; False if it holds none."""
    path = out / MANIFEST
    if not path.exists():
        return False
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SweepError(f"{path}: expected a readable sweep manifest, found {exc}; use another --out") from None
    if not isinstance(old, dict) or old.get("format") != "dualmpc-sweep":
        raise SweepError(f"{path}: expected a dualmpc sweep manifest, found other content; use another --out")
    if old.get("schema_version") != SWEEP_SCHEMA_VERSION:
        raise SweepConfigChangedError(
            f"{out}: holds a sweep of schema version {old.get('schema_version')}, expected {SWEEP_SCHEMA_VERSION}; "
            "refusing to resume. Use another --out, or delete the folder to start over"
        )
    if old.get("config_hash") != sweep.config_hash():
        changes = _config_changes(old.get("config", {}), sweep.canonical()) or ["(the canonical TOML differs)"]
        raise SweepConfigChangedError(
            f"{out}: holds a sweep of another configuration; refusing to resume. Changed: "
            + "; ".join(changes)
            + ". Use another --out, or delete the folder to start over"
        )
    return True


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    fh = open(out / ".sweep.lock", "a")  # held for the whole block
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SweepError(f"{out}: another dualmpc sweep is writing to this folder (lock held)") from None
        yield
    finally:
        fh.close()


def _prepare_out(out: Path) -> None:
    try:
        (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"out: expected a writable folder, found {exc.strerror or exc}: {out}") from None
    if not os.access(out, os.W_OK) or not os.access(out / UNITS_DIR, os.W_OK):
        raise ConfigError(f"out: expected a writable folder, found no write permission: {out}")


# ---------------------------------------------------------------------------------------------
# execution
# ---------------------------------------------------------------------------------------------


class SweepProgress(NamedTuple):
    """What a progress callback gets after every finished unit."""

    units_done: int
    units_total: int
    points_done: int
    points_total: int
    units_this_run: int


def _default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def check_scheduler(scheduler: Any) -> str:
    if not isinstance(scheduler, str):
        raise InvalidTypeError(f"scheduler: expected a string, found {type(scheduler).__name__}")
    if scheduler in ("processes", "serial"):
        return scheduler
    if scheduler == "local" or "://" in scheduler:
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise ConfigError(
                f"scheduler {scheduler!r}: expected dask.distributed to be installed (pip install 'dualmpc[sweep]'), "
                "found it missing"
            ) from None
        return scheduler
    raise OutOfRangeError(
        f"scheduler: expected 'processes', 'serial', 'local' or a Dask address like 'tcp://HOST:8786', found {scheduler!r}"
    )


def _ignore_sigint() -> None:  # pragma: no cover - runs in the worker processes
    signal.signal(signal.SIGINT, signal.SIG_IGN)


OnResult = Callable[[_Task, dict[str, Any]], None]


def _failure(task: _Task, points: Sequence[SweepPoint], exc: BaseException) -> SweepError:
    u = task.unit
    return SweepError(
        f"sweep point {u.point} ({points[u.point].describe()}), episodes {u.lo}..{u.hi - 1} failed: "
        f"{type(exc).__name__}: {exc}"
    )


def _run_serial(tasks: list[_Task], points: Sequence[SweepPoint], on_result: OnResult) -> None:
    for task in tasks:
        try:
            res = _compute_unit(task)
        except DualMPCError as exc:
            raise _failure(task, points, exc) from exc
        on_result(task, res)


def _run_processes(tasks: list[_Task], points: Sequence[SweepPoint], workers: int, on_result: OnResult) -> None:
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold threads
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx, initializer=_ignore_sigint)
    # Workers are spawned by submit(); with SIGINT ignored meanwhile they start with it ignored (kept across
    # exec), so Ctrl-C reaches only this process, which stops them (below) instead of tracebacks from each.
    main_thread = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
    try:
        pending: dict[Future[dict[str, Any]], _Task] = {pool.submit(_compute_unit, t): t for t in tasks}
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, old)
    try:
        while pending:
            done, _ = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            for fut in sorted(done, key=lambda f: pending[f].unit):
                task = pending.pop(fut)
                try:
                    res = fut.result()
                except Exception as exc:
                    raise _failure(task, points, exc) from exc
                on_result(task, res)
    except BaseException:
        # stop the running units now (workers ignore SIGINT; finished units are already on disk). There is no
        # public way before Python 3.14 (terminate_workers), so the pool's process table is read first.
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            with contextlib.suppress(Exception):
                proc.terminate()
        raise
    pool.shutdown(wait=True)


def _run_dask(
    tasks: list[_Task], points: Sequence[SweepPoint], scheduler: str, workers: int, on_result: OnResult, key: str
) -> None:
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    try:
        if scheduler == "local":
            cluster = LocalCluster(
                n_workers=min(workers, len(tasks)), threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise SweepError(f"scheduler {scheduler!r}: expected a reachable Dask scheduler, found {exc}") from None
        try:
            futures = {
                client.submit(_compute_unit, t, key=f"dualmpc-{key[:12]}-{t.unit.name}", pure=False): t for t in tasks
            }
            try:
                for fut in as_completed(list(futures)):
                    task = futures[fut]
                    try:
                        res = fut.result()
                    except Exception as exc:
                        raise _failure(task, points, exc) from exc
                    on_result(task, res)
            except BaseException:
                client.cancel(list(futures))
                raise
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


def run_sweep(
    sweep: SweepConfig,
    *,
    out: str | Path | None = None,
    scheduler: str = "processes",
    workers: int | None = None,
    progress: Callable[[SweepProgress], None] | None = None,
    log: Callable[[str], None] | None = None,
    command: str | None = None,
) -> xr.Dataset:
    """Run (or resume) a sweep, write ``sweep.nc`` into ``out`` and return the merged Dataset.

    Parameters
    ----------
    sweep : SweepConfig
    out : path, optional
        Output folder (default ``sweep.out``, else ``results/sweep``). Units already finished
        there for the same config are kept; a folder of another config is refused
        (:class:`SweepConfigChangedError`, listing what changed).
    scheduler : str
        ``"processes"`` (default), ``"serial"``, ``"local"`` (a new Dask LocalCluster) or a Dask
        scheduler address ``"tcp://HOST:8786"``.
    workers : int, optional
        Worker processes for ``"processes"`` and ``"local"`` (default: the usable cores).
    progress : callable, optional
        ``progress(SweepProgress)`` after every finished unit (and once at the start).
    log : callable, optional
        Receives one line for resumed and recomputed units (default: this module's logger).
    command : str, optional
        Stored in the Dataset's attributes.

    Returns
    -------
    xarray.Dataset
        See the module docstring; ``attrs["complete"] == 1``.
    """
    if not isinstance(sweep, SweepConfig):
        raise InvalidTypeError(f"sweep: expected a SweepConfig, found {type(sweep).__name__}")
    scheduler = check_scheduler(scheduler)
    nworkers = _default_workers() if workers is None else v.integer("workers", workers, low=1)
    say = log if log is not None else logger.info
    folder = Path(out if out is not None else (sweep.out or Path("results") / "sweep"))
    _prepare_out(folder)
    config_hash = sweep.config_hash()
    units = sweep.units()
    points = sweep.points
    with _locked(folder):
        resumed = _check_manifest(folder, sweep)
        if not resumed:
            _write_text_atomic(folder / MANIFEST, json.dumps(_manifest(sweep), indent=1) + "\n")
        _write_text_atomic(folder / CONFIG_FILE, sweep.to_toml())
        udir = folder / UNITS_DIR
        for stale in udir.glob(".p*_e*.npz.*.tmp"):
            with contextlib.suppress(OSError):
                stale.unlink()
        todo: list[Unit] = []
        for u in units:
            _arrays, why = _read_unit(udir / u.name, config_hash=config_hash, unit=u)
            if why != "ok":
                todo.append(u)
                if why != "missing":
                    say(f"unit {u.name}: {why}; recomputing it")
        done_units = len(units) - len(todo)
        if resumed:
            say(f"resuming {folder}: {done_units} of {len(units)} units already done, computing {len(todo)}")
        per_point_left = {p.index: 0 for p in points}
        for u in todo:
            per_point_left[u.point] += 1
        state = {"done": done_units, "run": 0}

        def report() -> None:
            if progress is not None:
                left = sum(1 for c in per_point_left.values() if c)
                progress(SweepProgress(state["done"], len(units), len(points) - left, len(points), state["run"]))

        def on_result(task: _Task, res: dict[str, Any]) -> None:
            _write_unit(udir / task.unit.name, res, config_hash=config_hash, unit=task.unit)
            state["done"] += 1
            state["run"] += 1
            per_point_left[task.unit.point] -= 1
            report()

        report()
        tasks = [_Task(u, points[u.point].config, sweep.traces, sweep.backend) for u in todo]
        if tasks:
            if scheduler == "serial":
                _run_serial(tasks, points, on_result)
            elif scheduler == "processes":
                _run_processes(tasks, points, nworkers, on_result)
            else:
                _run_dask(tasks, points, scheduler, nworkers, on_result, config_hash)
        ds = _merge_folder(folder, sweep, allow_partial=False, command=command)
        write_results(_with_encoding(ds), folder / RESULT_FILE)
    return ds


# ---------------------------------------------------------------------------------------------
# merge
# ---------------------------------------------------------------------------------------------


def collect_sweep(
    out: str | Path,
    *,
    allow_partial: bool = False,
    write: bool = True,
    command: str | None = None,
    sweep: SweepConfig | None = None,
) -> xr.Dataset:
    """Merge the finished units of the sweep in ``out`` (no computing).

    Complete: the same Dataset as :func:`run_sweep`. Incomplete: raises
    :class:`SweepIncompleteError` unless ``allow_partial``, which returns the finished part
    labelled partial (``attrs["complete"] = 0``, ``units_done``, per point ``episodes_done``)
    and, with ``write``, writes it to ``sweep_partial.nc`` (never to ``sweep.nc``). Given
    ``sweep``, the folder must hold that sweep (else :class:`SweepConfigChangedError`).
    """
    folder = Path(out)
    path = folder / MANIFEST
    if not path.exists():
        raise SweepError(f"{folder}: expected a sweep folder with {MANIFEST}, found none")
    if sweep is not None:
        _check_manifest(folder, sweep)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
        stored = SweepConfig.from_dict(manifest["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SweepError(f"{path}: expected a readable sweep manifest, found {type(exc).__name__}: {exc}") from None
    if manifest.get("config_hash") != stored.config_hash():
        raise SweepError(f"{path}: the config hash does not match its config (edited by hand?)")
    ds = _merge_folder(folder, stored, allow_partial=allow_partial, command=command)
    if write:
        target = RESULT_FILE if ds.attrs["complete"] else PARTIAL_FILE
        write_results(_with_encoding(ds), folder / target)
    return ds


def read_sweep(path: str | Path) -> xr.Dataset:
    """Read a ``sweep.nc`` (or ``sweep_partial.nc``) written by :func:`run_sweep` (loaded into memory)."""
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
    cfg = point.config
    layout = _layout(cfg)
    cells = sum(int(np.prod(s)) for _, s in layout)
    E = cfg.study.episodes
    M = len(cfg.study.methods)
    K = M + 1
    nodes: dict[tuple[int, int], Moments] = {}
    vmin, vmax = np.full(cells, np.inf), np.full(cells, -np.inf)
    hist = np.zeros(cells * NBINS, dtype=np.int64)
    ep: dict[str, F64] = {
        name: np.full((K if name in _EP_MODEL_VARIABLES else M, E), np.nan) for name in _episode_names(cfg)
    }
    traces = np.full((E, cells), np.nan) if sweep.traces else None
    done = np.zeros(E, dtype=bool)
    units_done = 0
    backends: set[str] = set()
    for u in units:
        arrays, why = _read_unit(folder / UNITS_DIR / u.name, config_hash=config_hash, unit=u)
        if arrays is None:
            if why != "missing":
                logger.warning("unit %s: %s; left out of the merge", u.name, why)
            continue
        if arrays["node_count"].shape[1] != cells:
            logger.warning(
                "unit %s: expected %d cells, found %d; left out", u.name, cells, arrays["node_count"].shape[1]
            )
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
    count, mean, m2 = _combine(nodes, cells)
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


def _merge_folder(folder: Path, sweep: SweepConfig, *, allow_partial: bool, command: str | None) -> xr.Dataset:
    from dualmpc._version import __version__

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
    for name in [*EPISODE_VARIABLES, *_EP_MODEL_VARIABLES]:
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
            name = f.replace(".", "_") if name in _RESERVED_DIMS or name in coords else name
            vals = [_get_field(p.config, f) for p in sweep.points]
            coords[name] = ("point", _coord_values(vals), {"field": f})
        coords["point"] = np.arange(P)
    ds = xr.Dataset(data, coords=coords)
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


def _with_encoding(ds: xr.Dataset) -> xr.Dataset:
    """netCDF storage chunked one point per chunk, zlib-compressed."""
    pdims = json.loads(ds.attrs["point_dims"])
    for name, var in ds.data_vars.items():
        if var.dtype.kind not in "fiu" or not var.dims:
            continue
        chunks = tuple(1 if d in pdims else var.sizes[d] for d in var.dims)
        ds[name].encoding = {"chunksizes": chunks, "zlib": True, "complevel": 4, "shuffle": True}
    return ds


# ---------------------------------------------------------------------------------------------
# comparisons and the report
# ---------------------------------------------------------------------------------------------


def compare_methods(ds: xr.Dataset, variable: str = "ep_J_final", *, a: str = "dual", b: str = "ce") -> xr.Dataset:
    """Paired comparison over episodes at every point: ``d_e = variable[a] - variable[b]``.

    Returns a Dataset over the point dims with ``mean``, ``ci_low``, ``ci_high`` (95% Student-t
    interval of the mean of ``d_e``), ``wins`` (episodes with ``d_e < 0``), ``n`` (finite ``d_e``),
    and ``median_a``, ``median_b``.
    """
    from dualmpc.analysis.report import t_interval

    dim = "model" if "model" in ds[variable].dims else "method"
    x = ds[variable].sel({dim: a}).transpose(..., "episode")
    y = ds[variable].sel({dim: b}).transpose(..., "episode")
    d = (x - y).values
    pshape = d.shape[:-1]
    res = {k: np.full(pshape, np.nan) for k in ("mean", "ci_low", "ci_high", "wins", "n", "median_a", "median_b")}
    for idx in np.ndindex(*pshape):
        row = d[idx]
        row = row[np.isfinite(row)]
        res["mean"][idx], res["ci_low"][idx], res["ci_high"][idx] = t_interval(row)
        res["wins"][idx] = float(np.sum(row < 0))
        res["n"][idx] = float(row.size)
        with np.errstate(all="ignore"):
            xa, ya = x.values[idx], y.values[idx]
            res["median_a"][idx] = np.nanmedian(xa) if np.isfinite(xa).any() else np.nan
            res["median_b"][idx] = np.nanmedian(ya) if np.isfinite(ya).any() else np.nan
    pdims = list(x.dims[:-1])
    out = xr.Dataset(
        {k: (pdims, val) for k, val in res.items()}, coords={c: ds.coords[c] for c in pdims if c in ds.coords}
    )
    out.attrs.update({"variable": variable, "a": a, "b": b})
    return out


def where_dual_beats_ce(ds: xr.Dataset, variable: str = "ep_J_final") -> dict[str, list[Any]]:
    """Points where dual is lower than CE: ``"significant"`` (95% interval below 0) and ``"mean"`` (mean below 0).

    Each entry is the point's coordinate value for a one-dimensional sweep, else a dict of them.
    """
    cmp = compare_methods(ds, variable)
    pdims = json.loads(ds.attrs["point_dims"])
    out: dict[str, list[Any]] = {"significant": [], "mean": []}
    for idx in np.ndindex(*cmp["mean"].shape):
        label: Any = {d: ds[d].values[i].item() for d, i in zip(pdims, idx, strict=True)}
        if len(pdims) == 1:
            label = label[pdims[0]]
        if cmp["ci_high"].values[idx] < 0:
            out["significant"].append(label)
        if cmp["mean"].values[idx] < 0:
            out["mean"].append(label)
    return out


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "n/a"
    return f"{x:.4g}"


def _ranges(ds: xr.Dataset, labels: list[Any]) -> str:
    """Contiguous runs of grid values of a one-dimensional sweep as "[a, b]" pieces."""
    pdims = json.loads(ds.attrs["point_dims"])
    if not labels:
        return "nowhere on this grid"
    if len(pdims) != 1:
        return "; ".join(", ".join(f"{k} = {_label(x)}" for k, x in lab.items()) for lab in labels)
    values = [x.item() for x in ds[pdims[0]].values]
    idx = sorted(values.index(lab) for lab in labels)
    runs: list[list[int]] = []
    for i in idx:
        if runs and i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    parts = []
    for run in runs:
        lo, hi = values[run[0]], values[run[-1]]
        parts.append(f"{pdims[0]} = {_label(lo)}" if lo == hi else f"{pdims[0]} in [{_label(lo)}, {_label(hi)}]")
    return "; ".join(parts) + f" ({len(idx)} of {len(values)} grid values)"


def render_sweep_report(ds: xr.Dataset, *, command: str | None = None) -> str:
    """``sweep_report.md``: status, a table over points, and where dual beats CE (cumulative and post-learning cost)."""
    pdims = json.loads(ds.attrs["point_dims"])
    methods = [str(x) for x in ds["method"].values]
    lines = ["# dualmpc sweep report", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    status = "complete" if ds.attrs.get("complete") else f"**{ds.attrs.get('partial', 'PARTIAL')}**"
    lines += [
        f"Status: {status}; {ds.attrs['units_done']} of {ds.attrs['units_total']} units, "
        f"{ds.attrs['episodes_done']} of {ds.attrs['episodes_total']} episodes. Config hash `{ds.attrs['config_hash'][:16]}`.",
        f"Swept: {', '.join(json.loads(ds.attrs['swept_fields']))} ({' x '.join(str(ds.sizes[d]) for d in pdims)} points).",
        "",
    ]
    if not ("dual" in methods and "ce" in methods):
        lines.append("The comparison of dual and CE needs both methods in study.methods; not evaluated.")
        return "\n".join(lines) + "\n"
    cmp_j = compare_methods(ds, "ep_J_final")
    has_post = "ep_post_J_final" in ds
    cmp_p = compare_methods(ds, "ep_post_J_final") if has_post else None
    lines += [
        "Statistic: paired over episodes (the same noise drives dual and CE in an episode), d = dual - CE, "
        "mean with a 95% Student-t interval, wins = episodes with d < 0. Cumulative cost: J_reg at the final "
        "step t = T-1 of the learning phase. Post-learning cost: J_reg of CE MPC (alpha = 0) with the frozen "
        "learned model (design decision 9).",
        "",
    ]
    head = [*pdims, "E", "J_reg dual (median)", "J_reg CE (median)", "dual - CE [95% CI]", "wins"]
    if cmp_p is not None:
        head += ["post dual (median)", "post CE (median)", "post dual - CE [95% CI]", "wins "]
    head += ["E_par(T) dual", "tr Sigma(T) dual"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for idx in np.ndindex(*cmp_j["mean"].shape):
        sel = dict(zip(pdims, idx, strict=True))
        labels = [_label(ds[d].values[i].item()) for d, i in sel.items()]
        row = [*labels, str(int(ds["episodes_done"].values[idx]))]

        def cell(c: xr.Dataset, idx: tuple[int, ...] = idx) -> list[str]:
            return [
                _fmt(float(c["median_a"].values[idx])),
                _fmt(float(c["median_b"].values[idx])),
                f"{_fmt(float(c['mean'].values[idx]))} [{_fmt(float(c['ci_low'].values[idx]))}, "
                f"{_fmt(float(c['ci_high'].values[idx]))}]",
                f"{int(c['wins'].values[idx])}/{int(c['n'].values[idx])}",
            ]

        row += cell(cmp_j)
        if cmp_p is not None:
            row += cell(cmp_p)
        for var in ("ep_E_par_T", "ep_trSigma_T"):
            vals = ds[var].sel({"method": "dual"}).values[idx]
            row.append(_fmt(float(np.nanmedian(vals))) if np.isfinite(vals).any() else "n/a")
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "## Where dual beats CE", ""]
    wj = where_dual_beats_ce(ds, "ep_J_final")
    lines += [
        f"- Cumulative cost (J_reg at T-1), 95% interval of dual - CE below 0: {_ranges(ds, wj['significant'])}.",
        f"  Mean of dual - CE below 0 (significant or not): {_ranges(ds, wj['mean'])}.",
    ]
    if has_post:
        wp = where_dual_beats_ce(ds, "ep_post_J_final")
        lines += [
            f"- Post-learning cost, 95% interval of dual - CE below 0: {_ranges(ds, wp['significant'])}.",
            f"  Mean of dual - CE below 0 (significant or not): {_ranges(ds, wp['mean'])}.",
        ]
    return "\n".join(lines) + "\n"
