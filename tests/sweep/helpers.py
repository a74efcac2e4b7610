"""Helpers shared by the sweep tests (imported as ``tests.sweep.helpers``; conftest holds fixtures only)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from dualmpc.study.config import paper_config
from dualmpc.sweep import SweepConfig

STEPS = 12
EPISODES = 6
GRID = {"study.alpha": [1e-3, 1.0], "cost.N": [2, 3]}  # 4 points, the dual QP non-convex at alpha = 1
VOLATILE = {"created", "command"}
"""Attributes of a sweep Dataset that record when and how it was made, not what it holds."""


def small_sweep(chunk: int = EPISODES, **kw: Any) -> SweepConfig:
    """The tests' 2 x 2 grid (:data:`GRID`) over a short paper study, ``chunk`` episodes per unit."""
    base = paper_config().replace(steps=STEPS, episodes=EPISODES)
    return SweepConfig.create(base, grid=GRID, chunk_episodes=chunk, **kw)


def from_tables(sweep: dict[str, Any], **tables: Any) -> SweepConfig:
    """A sweep of a 3-step, 2-episode study from a ``[sweep]`` table (and other config tables)."""
    return SweepConfig.from_dict({"study": {"steps": 3, "episodes": 2}, **tables, "sweep": sweep})


def assert_same_sweep(a: xr.Dataset, b: xr.Dataset) -> None:
    """Bit-identical values, coordinates and attributes (but the creation time and the command)."""
    xr.testing.assert_equal(a, b)  # exact: NaN == NaN, no tolerance
    for name in a.data_vars:
        if a[name].dtype.kind == "f":
            assert np.array_equal(a[name].values, b[name].values, equal_nan=True), name
    # attributes that name the chunking may differ (the values may not)
    chunking = {"chunk_episodes", "config_hash", "sweep_config_toml", "units_done", "units_total"}
    keys = (set(a.attrs) | set(b.attrs)) - VOLATILE - chunking
    assert {k: a.attrs.get(k) for k in keys} == {k: b.attrs.get(k) for k in keys}


def copy_folder(src: Path, tmp_path: Path) -> Path:
    """A copy of a sweep's output folder under ``tmp_path``."""
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst
