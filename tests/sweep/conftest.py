"""Fixtures of the sweep tests: small sweeps run once per session (helpers live in ``tests.sweep.helpers``)."""

from __future__ import annotations

from pathlib import Path

import pytest
import xarray as xr

from dualmpc.study.config import paper_config
from dualmpc.sweep import SweepConfig, run_sweep
from tests.sweep.helpers import STEPS, small_sweep


@pytest.fixture(scope="session")
def ref(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, xr.Dataset]:
    """The reference: :func:`~tests.sweep.helpers.small_sweep` with one unit per point, in this process.

    Tests that change the folder work on a copy (``copy_folder``).
    """
    out = tmp_path_factory.mktemp("ref")
    return out, run_sweep(small_sweep(), out=out, scheduler="serial")


@pytest.fixture(scope="session")
def alpha_ds(tmp_path_factory: pytest.TempPathFactory) -> xr.Dataset:
    """A sweep over study.alpha alone (3 log-spaced values, 4 episodes): what the alpha figure draws."""
    base = paper_config().replace(steps=STEPS, episodes=4)
    sweep = SweepConfig.create(base, grid={"study.alpha": {"log": [1e-4, 1.0, 3]}})
    return run_sweep(sweep, out=tmp_path_factory.mktemp("alpha"), scheduler="serial")
