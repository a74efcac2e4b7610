"""Sweep configuration: a base study plus the swept fields, validated up front.

A sweep is a base :class:`~dualmpc.study.config.StudyConfig` plus a ``[sweep]`` table (TOML)::

    [study]                      # the base study (any of the tables of `dualmpc config`)
    episodes = 20
    steps = 100

    [sweep]
    mode = "grid"                # "grid" (every combination) or "list" (the given points); inferred when omitted
    chunk_episodes = 64          # episodes per work unit (a unit is a point's chunk of episodes)
    traces = false               # also keep every per-episode, per-time trace (memory ~ episodes)
    backend = "numba"            # the compiled kernels (default) or "numpy" (see dualmpc.sweep.units);
                                 # a sweep with a [constraints] section: "numpy" (its default; "numba" is refused)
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

Constraints (D-CONSTRAINTS, D-SAFETY): the base study may hold a ``[constraints]`` section, which every
point's study then carries, and its keys are swept like any other field (``"constraints.x_max" =
[[1.0, 1.5], [2.0, 2.0]]``; swept values must be finite, so an unbounded entry is a large number here).
Constrained studies run on the numpy path only: such a sweep's ``backend`` is ``"numpy"`` unless given,
and ``backend = "numba"`` is refused (:class:`~dualmpc.exceptions.OutOfRangeError` naming
``sweep.backend`` and ``constraints``). A bad constraint value raises the error of
:class:`~dualmpc.study.config.ConstraintsConfig`, naming ``constraints.<key>`` (and the point).

The canonical form (:meth:`SweepConfig.to_toml`) identifies a sweep's results: its sha256
(:meth:`SweepConfig.config_hash`) is what a resumed run must match (D-SWEEP-RESUME).
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from dualmpc import _validate as v
from dualmpc._files import read_toml
from dualmpc.exceptions import (
    ConfigError,
    DualMPCError,
    InvalidTypeError,
    NonFiniteError,
    OutOfRangeError,
    UnknownKeywordError,
)
from dualmpc.model.information import max_alpha_stage
from dualmpc.model.systems import SystemDistribution, random_system
from dualmpc.study.config import SECTIONS, StudyConfig, paper_config, toml_value
from dualmpc.sweep.units import Unit

__all__ = [
    "DEFAULT_CHUNK_EPISODES",
    "RESERVED_DIMS",
    "SweepConfig",
    "SweepPoint",
    "MANY_SYSTEMS_FRACTIONS",
    "MANY_SYSTEMS_SIZES",
    "alpha_preset",
    "config_changes",
    "field_value",
    "load_sweep_config",
    "many_systems_preset",
    "short_value",
]

DEFAULT_CHUNK_EPISODES = 64
"""Episodes per work unit unless ``[sweep] chunk_episodes`` says otherwise."""

RESERVED_DIMS = frozenset({"stat", "method", "model", "episode", "time", "state", "input", "point"})
"""Dimension names of the sweep Dataset that a swept field's key may not take (it is named "table_key" then)."""

_SWEEP_KEYS = ("mode", "grid", "list", "chunk_episodes", "traces", "backend", "out")
_NOT_SWEPT = {"study.methods": "every point must have the same applied methods (one `method` dimension)"}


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


def _constrained(data: dict[str, Any], sweep: dict[str, Any]) -> bool:
    """Whether a sweep's base tables or its swept fields hold constraints (a ``[constraints]`` table)."""
    if data.get("constraints") is not None:
        return True
    grid, entries = sweep.get("grid"), sweep.get("list")
    tables: list[dict[str, Any]] = []
    if isinstance(grid, dict):
        tables.append(grid)
    if isinstance(entries, list):
        tables += [e for e in entries if isinstance(e, dict)]
    return any(str(key).partition(".")[0] == "constraints" for t in tables for key in t)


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


def field_value(cfg: StudyConfig, path: str) -> Any:
    """The value of a field path ``"table.key"`` (or a whole ``"table"``, as a mapping) of ``cfg``, as plain data."""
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
    return ", ".join(f"{k} = {short_value(x)}" for k, x in assign.items()) or "the base config"


def short_value(value: Any, limit: int = 60) -> str:
    """A value as one short line (JSON, strings quoted), cut to ``limit`` characters with ``...``."""
    text = json.dumps(_plain(value)) if not isinstance(value, str) else repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass(frozen=True)
class SweepPoint:
    """One point of a sweep: its index, its position in the grid, the swept values and its config.

    Attributes
    ----------
    index : int
        Position in :attr:`SweepConfig.points` (and in the unit file names ``pPPPPP_...``).
    grid_index : tuple of int
        Grid: the index along each swept field. List: ``(index,)``.
    assignment : dict
        Swept field path -> the value at this point.
    config : StudyConfig
        The point's full, validated study config.
    """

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
        Compute backend of every unit (pinned, never chosen by job size: D-SWEEP-EXACT); ``"numpy"``
        for a sweep whose points have constraints (the compiled kernels take none).
    out : str or None
        Output folder named by the config (the command's ``--out`` wins).
    points : tuple of SweepPoint
        Every point, built and validated from the above (grid: in row-major order of the fields).

    Raises
    ------
    ConfigError
        When the points do not all have the same ``study.methods``; see :meth:`from_dict` for the rest.
    OutOfRangeError
        When ``backend`` is ``"numba"`` and a point has constraints (naming ``sweep.backend`` and ``constraints``).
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
        constrained = [p.index for p in self.points if p.config.constraints is not None]
        if constrained and self.backend == "numba":
            raise OutOfRangeError(
                f"sweep.backend, constraints: expected backend 'numpy' for a sweep with constraints (the compiled "
                f"kernels take no state or rate constraints), found 'numba' with constraints at point "
                f'{constrained[0]}; set sweep.backend = "numpy" or leave it out'
            )

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SweepConfig:
        """Build and validate from a mapping with the study tables and a ``[sweep]`` table.

        Parameters
        ----------
        data : dict
            The parsed TOML of a sweep file (see the module docstring).

        Returns
        -------
        SweepConfig

        Raises
        ------
        UnknownKeywordError
            An unknown ``[sweep]`` key or field path, naming a close match.
        ConfigError
            An empty or ambiguous grid or list, or repeated grid values.
        NonFiniteError
            NaN or infinity anywhere in the swept values, naming the position.
        DualMPCError
            Any error of a point's :class:`StudyConfig`, prefixed with the point.
        """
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
        backend = sweep.get("backend")
        if backend is None:  # the compiled kernels, but for constrained studies (the numpy path only)
            backend = "numpy" if _constrained(data, sweep) else "numba"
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
        backend: str | None = None,
        out: str | None = None,
    ) -> SweepConfig:
        """Build from keywords: ``SweepConfig.create(cfg, grid={"study.alpha": {"log": [1e-6, 1, 13]}})``.

        Parameters
        ----------
        base : StudyConfig, optional
            The base study (default :func:`~dualmpc.study.config.paper_config`).
        grid : dict, optional
            Field path -> values (a list, ``{"log": [lo, hi, n]}`` or ``{"lin": [lo, hi, n]}``).
        points : sequence of dict, optional
            List mode: one mapping field path -> value per point. Give ``grid`` or ``points``.
        chunk_episodes, traces, backend, out
            As the attributes of the same names; ``backend`` None (default): ``"numba"``, or ``"numpy"``
            when the base config or a swept field has constraints.

        Returns
        -------
        SweepConfig
            Validated as by :meth:`from_dict`.
        """
        base_cfg = paper_config() if base is None else base
        if not isinstance(base_cfg, StudyConfig):
            raise InvalidTypeError(f"base: expected a StudyConfig, found {type(base_cfg).__name__}")
        sweep: dict[str, Any] = {"chunk_episodes": chunk_episodes, "traces": traces}
        if backend is not None:
            sweep["backend"] = backend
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

        Parameters
        ----------
        chunk_episodes, traces, out : optional
            New sweep settings (None keeps the current one).
        **study
            Keys of the base config's ``[study]`` table.

        Returns
        -------
        SweepConfig

        Raises
        ------
        ConfigError
            When a ``[study]`` key given is swept (the sweep's values would win).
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
            f.replace(".", "_") if (names.count(n) > 1 or n in RESERVED_DIMS) else n
            for f, n in zip(self.fields, names, strict=True)
        )

    @property
    def shape(self) -> tuple[int, ...]:
        """Sizes of :attr:`dims`."""
        return tuple(len(x) for x in self.values) if self.mode == "grid" else (len(self.values),)

    def units(self) -> list[Unit]:
        """Every work unit, in (point, episode) order: each point's episodes in chunks of :attr:`chunk_episodes`."""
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
                    vals.append(field_value(pt.config, f))
                grid[f] = vals
            sweep["grid"] = grid
        else:
            sweep["list"] = [{f: field_value(p.config, f) for f in p.assignment} for p in pts]
        return json.loads(json.dumps({**self.base.to_dict(), "sweep": sweep}))

    def to_toml(self) -> str:
        """Canonical TOML (loads back with :func:`load_sweep_config` to the same :meth:`config_hash`)."""
        can = self.canonical()
        # The text is hashed, comments included: a changed comment changes every config hash and a folder
        # written before is refused. This one is what dualmpc 0.1.0 wrote.
        lines = [self.base.to_toml().rstrip("\n"), "", "# parameter sweep (see dualmpc.sweep)", "[sweep]"]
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
    """Read and validate a sweep TOML file (study tables plus ``[sweep]``).

    Parameters
    ----------
    path : str or Path
        The sweep file.

    Returns
    -------
    SweepConfig
        Validated by :meth:`SweepConfig.from_dict`, which raises for a bad sweep.

    Raises
    ------
    ConfigError
        When the file cannot be read, is not UTF-8 or not valid TOML; the message names the file.
    """
    return SweepConfig.from_dict(read_toml(path, what="sweep config file"))


def alpha_preset(
    *, episodes: int | None = None, steps: int | None = None, chunk_episodes: int | None = None
) -> SweepConfig:
    """The built-in alpha study: the paper's config, ``study.alpha`` on 13 log-spaced values 1e-6 .. 1.

    The paper shows alpha = 1 only; every other setting is the paper's (E = 20, T = 100 unless given).

    Parameters
    ----------
    episodes, steps : int, optional
        Override the paper's ``study.episodes`` and ``study.steps``.
    chunk_episodes : int, optional
        Episodes per unit (default :data:`DEFAULT_CHUNK_EPISODES`).

    Returns
    -------
    SweepConfig
        With ``out = "results/sweep_alpha"``.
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


MANY_SYSTEMS_SIZES: tuple[tuple[int, int], ...] = ((2, 1), (3, 2))
"""Default ``(n, m)`` mix of :func:`many_systems_preset`: system ``i`` has size ``sizes[i % len(sizes)]``."""

MANY_SYSTEMS_FRACTIONS: tuple[float, ...] = (0.1, 0.5, 0.9)
"""Default alphas of :func:`many_systems_preset`, as fractions of each system's largest convex alpha."""


def many_systems_preset(
    *,
    systems: int = 100,
    sizes: Sequence[tuple[int, int]] = MANY_SYSTEMS_SIZES,
    seed: int = 0,
    fractions: Sequence[float] = MANY_SYSTEMS_FRACTIONS,
    paper_alpha: bool = True,
    distribution: SystemDistribution | None = None,
    episodes: int | None = None,
    steps: int | None = None,
    chunk_episodes: int | None = None,
) -> SweepConfig:
    """The built-in many-systems study: K random systems, each at several exploration weights (docs/sweeps.md).

    System ``i`` (``i = 0 .. systems - 1``) is ``random_system(seed, i, n=n_i, m=m_i)`` with
    ``(n_i, m_i) = sizes[i % len(sizes)]`` (:func:`dualmpc.model.systems.random_system`; the
    same whatever ``systems`` is). Each system is studied at ``alpha = f * alpha_max`` for every
    ``f`` in ``fractions``, with ``alpha_max = max_alpha_stage(Sigma_0, Q=Q, R=R, sigma_w2=sigma_w2)``
    the largest alpha that keeps ``L(Sigma_0)`` (and so every dual QP of the study) convex, and, with
    ``paper_alpha``, at the paper's ``alpha = 1`` (non-convex, D-NONCONVEX). Points are in list mode,
    system-major: point ``k * len(levels) + j`` is system ``k`` at level ``j``. Every other setting
    is the paper's: E = 20 episodes, T = 100 steps, ``study.seed = seed`` (the noise; the systems'
    streams are distinct from it), methods dual, CE and oracle, post-learning evaluation.

    Parameters
    ----------
    systems : int
        ``K``, the number of systems (>= 1).
    sizes : sequence of (int, int)
        The ``(n, m)`` mix, cycled over the systems.
    seed : int
        Root seed of the systems and of the studies' noise (>= 0).
    fractions : sequence of float
        Alphas relative to each system's largest convex alpha, each in ``(0, 1)``, distinct.
    paper_alpha : bool
        Also run every system at ``alpha = 1``.
    distribution : SystemDistribution, optional
        The distribution of systems (default :class:`~dualmpc.model.systems.SystemDistribution` ``()``).
    episodes, steps : int, optional
        Override ``study.episodes`` (20) and ``study.steps`` (100).
    chunk_episodes : int, optional
        Episodes per unit (default :data:`DEFAULT_CHUNK_EPISODES`).

    Returns
    -------
    SweepConfig
        List mode over ``system.A``, ``system.B``, ``cost.Q``, ``cost.R``, ``cost.u_min``, ``cost.u_max``,
        ``prior.A_offset``, ``prior.B_offset``, ``study.x0`` and ``study.alpha``, with
        ``out = "results/sweep_many_systems"``.

    Raises
    ------
    InvalidTypeError, OutOfRangeError, ConfigError
        For a bad argument, naming it.
    """
    K = v.integer("systems", systems, low=1)
    sd = v.integer("seed", seed, low=0)
    if not isinstance(paper_alpha, bool):
        raise InvalidTypeError(f"paper_alpha: expected true or false, found {paper_alpha!r}")
    if isinstance(sizes, (str, bytes)) or not isinstance(sizes, Sequence) or not sizes:
        raise InvalidTypeError(f"sizes: expected a non-empty sequence of (n, m) pairs, found {sizes!r}")
    size_list = []
    for j, nm in enumerate(sizes):
        if isinstance(nm, (str, bytes)) or not isinstance(nm, Sequence) or len(nm) != 2:
            raise InvalidTypeError(f"sizes[{j}]: expected a pair (n, m), found {nm!r}")
        size_list.append((v.integer(f"sizes[{j}][0]", nm[0], low=1), v.integer(f"sizes[{j}][1]", nm[1], low=1)))
    if isinstance(fractions, (str, bytes)) or not isinstance(fractions, Sequence):
        raise InvalidTypeError(f"fractions: expected a sequence of numbers, found {fractions!r}")
    fracs = [v.scalar(f"fractions[{j}]", f, low=0.0, high=1.0, low_open=True, high_open=True)
             for j, f in enumerate(fractions)]  # fmt: skip
    if len(set(fracs)) != len(fracs):
        raise ConfigError(f"fractions: expected distinct values, found {fracs}")
    if not fracs and not paper_alpha:
        raise ConfigError("fractions: expected at least one alpha level (or paper_alpha = True), found none")
    dist = SystemDistribution() if distribution is None else distribution
    if not isinstance(dist, SystemDistribution):
        raise InvalidTypeError(f"distribution: expected a SystemDistribution, found {type(dist).__name__}")
    points: list[dict[str, Any]] = []
    first: dict[str, Any] = {}
    for i in range(K):
        n, m = size_list[i % len(size_list)]
        rs = random_system(sd, i, n=n, m=m, distribution=dist)
        p = n * (n + m)
        amax = float(max_alpha_stage(rs.Sigma0_scale * np.eye(p), Q=rs.Q, R=rs.R, sigma_w2=rs.system.sigma_w2))
        common = {
            "system.A": rs.system.A.tolist(),
            "system.B": rs.system.B.tolist(),
            "cost.Q": rs.Q.tolist(),
            "cost.R": rs.R.tolist(),
            "cost.u_min": rs.u_min.tolist(),
            "cost.u_max": rs.u_max.tolist(),
            "prior.A_offset": rs.A_offset.tolist(),
            "prior.B_offset": rs.B_offset.tolist(),
            "study.x0": rs.x0.tolist(),
        }
        if i == 0:
            first = common
        alphas = [f * amax for f in fracs] + ([1.0] if paper_alpha else [])
        points += [{**common, "study.alpha": a} for a in alphas]
    base_dict = paper_config().to_dict()
    base_dict["system"] = {"name": "custom", "Ts": base_dict["system"]["Ts"], "sigma_w2": dist.sigma_w2,
                           "A": first["system.A"], "B": first["system.B"]}  # fmt: skip
    base_dict["cost"] = {"Q": first["cost.Q"], "R": first["cost.R"], "N": dist.N,
                         "u_min": first["cost.u_min"], "u_max": first["cost.u_max"]}  # fmt: skip
    base_dict["prior"] = {"A_offset": first["prior.A_offset"], "B_offset": first["prior.B_offset"],
                          "Sigma0_scale": dist.Sigma0_scale}  # fmt: skip
    base_dict["study"] = {**base_dict["study"], "x0": first["study.x0"], "seed": sd}
    if episodes is not None:
        base_dict["study"]["episodes"] = episodes
    if steps is not None:
        base_dict["study"]["steps"] = steps
    base = StudyConfig.from_dict(base_dict)
    return SweepConfig.create(
        base,
        points=points,
        chunk_episodes=DEFAULT_CHUNK_EPISODES if chunk_episodes is None else chunk_episodes,
        out=str(Path("results") / "sweep_many_systems"),
    )


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, x in d.items():
        key = json.dumps(k) if "." in k else k
        out.update(_flatten(x, f"{prefix}.{key}" if prefix else key))
    return out


def config_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """What differs between two canonical configs (:meth:`SweepConfig.canonical`), one line per leaf.

    Returns
    -------
    list of str
        ``"study.steps: 20 -> 30"``, sorted by key; a key on one side only shows ``(absent)``.
    """
    fo, fn = _flatten(old), _flatten(new)
    changes = []
    for key in sorted(set(fo) | set(fn)):
        a, b = fo.get(key, "(absent)"), fn.get(key, "(absent)")
        if a != b:
            changes.append(f"{key}: {short_value(a)} -> {short_value(b)}")
    return changes
