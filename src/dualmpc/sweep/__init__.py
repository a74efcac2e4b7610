"""Parameter sweeps: a grid or a list over any config fields, each point a study; resumable, parallel, exact.

The modules, each one concept, import one way (``units <- config <- store <- merge <- execute``;
``report`` reads Datasets only):

* :mod:`dualmpc.sweep.units`: work units (point, chunk of episodes), computing one, and the merge of
  moments over one fixed binary tree of episodes (D-SWEEP-EXACT);
* :mod:`dualmpc.sweep.config`: :class:`SweepConfig`, the sweep file format, :func:`alpha_preset`,
  :func:`many_systems_preset`;
* :mod:`dualmpc.sweep.store`: the output folder: unit files, manifest, lock, resume (D-SWEEP-RESUME);
* :mod:`dualmpc.sweep.merge`: the sweep Dataset from the unit files, :func:`collect_sweep`, :func:`read_sweep`;
* :mod:`dualmpc.sweep.execute`: serial, process-pool and Dask runners, :func:`run_sweep`;
* :mod:`dualmpc.sweep.report`: the report, the paired comparisons per point and, over many systems,
  :func:`systems_summary`.

Examples
--------
>>> from dualmpc.study.config import paper_config
>>> from dualmpc.sweep import SweepConfig, run_sweep
>>> sweep = SweepConfig.create(paper_config(), grid={"study.alpha": {"log": [1e-6, 1, 13]}})
>>> ds = run_sweep(sweep, out="results/my_sweep")  # doctest: +SKIP
"""

from __future__ import annotations

from dualmpc.exceptions import SweepConfigChangedError, SweepError, SweepIncompleteError, SweepVersionChangedError
from dualmpc.sweep.config import (
    DEFAULT_CHUNK_EPISODES,
    SweepConfig,
    SweepPoint,
    alpha_preset,
    load_sweep_config,
    many_systems_preset,
)
from dualmpc.sweep.execute import SweepProgress, check_scheduler, run_sweep
from dualmpc.sweep.merge import collect_sweep, read_sweep
from dualmpc.sweep.report import (
    compare_points,
    render_sweep_report,
    systems_summary,
    where_dual_beats_ce,
    wilson_interval,
)
from dualmpc.sweep.store import PARTIAL_FILE, RESULT_FILE, SWEEP_SCHEMA_VERSION
from dualmpc.sweep.units import Unit

__all__ = [
    "DEFAULT_CHUNK_EPISODES",
    "PARTIAL_FILE",
    "RESULT_FILE",
    "SWEEP_SCHEMA_VERSION",
    "SweepConfig",
    "SweepConfigChangedError",
    "SweepError",
    "SweepIncompleteError",
    "SweepVersionChangedError",
    "SweepPoint",
    "SweepProgress",
    "Unit",
    "alpha_preset",
    "check_scheduler",
    "collect_sweep",
    "compare_points",
    "load_sweep_config",
    "many_systems_preset",
    "read_sweep",
    "render_sweep_report",
    "run_sweep",
    "systems_summary",
    "where_dual_beats_ce",
    "wilson_interval",
]
