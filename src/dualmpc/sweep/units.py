"""Work units of a sweep and the exact merge of their statistics over a fixed binary tree of episodes.

A **unit** is (point, episodes ``lo .. hi-1``), ``hi - lo <= chunk_episodes``: one call of
:func:`~dualmpc.study.run.run_study` with ``episode_range = (lo, hi)`` and one kernel thread (its full
form, so a worker's memory grows with ``chunk_episodes``: about 0.2 MB per episode at T = 100). Episode
``e`` has its own noise stream (:func:`~dualmpc.study.noise.episode_noise`, D-NOISE-STREAMS), so its
numbers do not depend on the unit, the worker or the machine it runs on. A unit keeps

* the per-episode statistics ``ep_*``, ``post_E_par``, ``ep_post_J_final`` of its episodes, exactly
  (with constraints also the per-episode safety records ``ep_violation_steps``, ``ep_violation_max``,
  ``ep_failure``, ``ep_fallback_steps``, ``ep_slack_mean``, D-SAFETY);
* for the per-time variables (those of the summary form, :data:`dualmpc.results.schema.SUMMARY_VARIABLES`):
  the minimum, maximum and histogram counts (exact, order-free), and count, mean and M2 as
  nodes of one **fixed binary tree over the episode index**: leaf ``e`` is episode ``e``, node
  ``(j, k)`` covers episodes ``k 2^j .. (k+1) 2^j - 1`` and is Chan et al.'s pairwise merge of
  its two children. A unit stores the maximal aligned nodes inside its range
  (:func:`dyadic_cover`: at most about ``2 log2(chunk)``, one when the chunk is a power of two and
  aligned). The merge (:func:`combine_nodes`) joins sibling nodes bottom-up and folds the remaining
  ones in episode order.

Every node is computed by the same elementwise formula from the same numbers whoever computes
it, so the merged Dataset is **bit-identical** for any chunk size, any number of workers and any
scheduler (D-SWEEP-EXACT). This needs per-episode numbers that do not depend on the batch an
episode is computed in: the compiled kernels (``backend = "numba"``, the default, pinned for every
unit; ``run_study``'s ``"auto"`` would pick numpy or numba by job size) compute each episode on its
own; the numpy path vectorises over the batch and rounds differently with its size, so with
``backend = "numpy"`` results are bit-identical across workers and schedulers for a given
``chunk_episodes`` but agree only to rounding (~1e-15) across chunk sizes. Per-time statistics
agree with a single ``run_study(summary=True)`` to rounding, not bitwise, because that one adds
episodes sequentially. Caveat: a cluster whose workers differ in numpy/numba versions or CPU
instruction sets may round differently; the backend each unit used is recorded.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from dualmpc._codes import NONCONVEX_PATHS, STATUS_GAP
from dualmpc._runtime import Backend
from dualmpc.model.safety import violating, worst_violation
from dualmpc.results.running import NBINS, bin_index
from dualmpc.results.schema import CONSTRAINED_ONLY, CONSTRAINED_SUMMARY, EPISODE_VARIABLES, SUMMARY_VARIABLES
from dualmpc.study.config import StudyConfig
from dualmpc.study.run import run_study

__all__ = [
    "runtime_versions",
    "EP_MODEL_VARIABLES",
    "Moments",
    "Unit",
    "UnitTask",
    "cell_layout",
    "combine_nodes",
    "compute_unit",
    "dyadic_cover",
    "episode_variables",
    "reduce_node",
]

F64 = NDArray[np.float64]

Moments = tuple[F64, F64, F64]
"""Count, mean and M2 (sum of squared deviations) of a tree node, one entry per cell."""

EP_MODEL_VARIABLES = ("post_E_par", "ep_post_J_final", "post_diverged_step")
"""Per-episode variables over ``model`` (the post-learning evaluation), kept when ``study.post_learning``."""


@dataclass(frozen=True, order=True)
class Unit:
    """A work unit: episodes ``lo .. hi-1`` of point ``point``.

    Attributes
    ----------
    point : int
        Index of the sweep point (:attr:`dualmpc.sweep.config.SweepPoint.index`).
    lo, hi : int
        The unit's episodes are ``lo .. hi-1``.
    """

    point: int
    lo: int
    hi: int

    @property
    def name(self) -> str:
        """File name of the unit's result, ``pPPPPP_eAAAAAAA-BBBBBBB.npz``."""
        return f"p{self.point:05d}_e{self.lo:07d}-{self.hi:07d}.npz"


class UnitTask(NamedTuple):
    """What a worker needs to compute one unit (plain and picklable)."""

    unit: Unit
    config: StudyConfig
    traces: bool
    backend: str


# ---------------------------------------------------------------------------------------------
# the fixed binary tree over episodes
# ---------------------------------------------------------------------------------------------


def dyadic_cover(lo: int, hi: int) -> list[tuple[int, int]]:
    """The maximal aligned tree nodes covering episodes ``lo .. hi-1``, in episode order.

    Parameters
    ----------
    lo, hi : int
        The episode range, ``0 <= lo < hi``.

    Returns
    -------
    list of (int, int)
        Nodes ``(j, k)``; node ``(j, k)`` covers episodes ``k 2^j .. (k+1) 2^j - 1``.
    """
    out = []
    a = lo
    while a < hi:
        j = 0
        while a % (2 << j) == 0 and a + (2 << j) <= hi:
            j += 1
        out.append((j, a >> j))
        a += 1 << j
    return out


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


def reduce_node(values: F64) -> Moments:
    """The tree node over ``2^j`` consecutive episodes, leaf pairs first.

    Parameters
    ----------
    values : ndarray, shape (2^j, cells)
        One row per episode; NaN counts as no value.

    Returns
    -------
    Moments
        Count, mean and M2 per cell.
    """
    n, mean, m2 = _leaves(values)
    while n.shape[0] > 1:
        n, mean, m2 = _merge((n[0::2], mean[0::2], m2[0::2]), (n[1::2], mean[1::2], m2[1::2]))
    return n[0], mean[0], m2[0]


def combine_nodes(nodes: dict[tuple[int, int], Moments], cells: int) -> Moments:
    """The fixed tree's root from any set of disjoint nodes: siblings joined bottom-up, the rest folded in order.

    Parameters
    ----------
    nodes : dict
        ``(j, k) -> Moments`` (see :func:`dyadic_cover`); not modified.
    cells : int
        Entries per node (the result of no nodes is zeros of this size).

    Returns
    -------
    Moments
        The same bits for any partition of the same episodes into units (D-SWEEP-EXACT).
    """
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


# ---------------------------------------------------------------------------------------------
# one unit
# ---------------------------------------------------------------------------------------------


def cell_layout(cfg: StudyConfig) -> list[tuple[str, tuple[int, ...]]]:
    """The per-time variables of a point and one episode's cell shape of each.

    Returns
    -------
    list of (str, tuple of int)
        ``(name, (method|model, time T+1[, state|input]))`` in the order of
        :data:`~dualmpc.results.schema.SUMMARY_VARIABLES`; an episode's cells are these, flattened
        and concatenated.
    """
    system = cfg.system.build()
    M, K, T = len(cfg.study.methods), len(cfg.study.methods) + 1, cfg.study.steps
    out = []
    for name, svar in SUMMARY_VARIABLES.items():
        dims = svar.dims
        if dims[1] == "model" and not cfg.study.post_learning:
            continue
        if name in CONSTRAINED_SUMMARY and cfg.constraints is None:
            continue
        shape = [M if dims[1] == "method" else K, T + 1]
        if "state" in dims:
            shape.append(system.n)
        if "input" in dims:
            shape.append(system.m)
        out.append((name, tuple(shape)))
    return out


def episode_variables(cfg: StudyConfig) -> list[str]:
    """The per-episode variables a unit of a point with config ``cfg`` keeps (the safety ones with constraints)."""
    names = [name for name in EPISODE_VARIABLES if cfg.constraints is not None or name not in CONSTRAINED_ONLY]
    return [*names, *(EP_MODEL_VARIABLES if cfg.study.post_learning else ())]


def compute_unit(task: UnitTask) -> dict[str, Any]:
    """Run one unit's episodes and reduce them to what the merge needs (runs in a worker).

    Parameters
    ----------
    task : UnitTask

    Returns
    -------
    dict
        Arrays ``node_level``, ``node_index``, ``node_count``, ``node_mean``, ``node_m2`` (the tree
        nodes of :func:`dyadic_cover`), ``min``, ``max``, ``hist_key``, ``hist_count`` (the sparse
        histogram), ``ep:NAME`` (per-episode variables), ``traces`` (with ``task.traces``), and the
        plain entries ``_backend`` and ``_seconds``.
    """
    t0 = time.perf_counter()
    unit, cfg = task.unit, task.config
    backend: Backend = "numpy" if task.backend == "numpy" else "numba"
    ds = run_study(cfg, episode_range=(unit.lo, unit.hi), threads=1, backend=backend)
    e = unit.hi - unit.lo
    blocks = []
    for name, _shape in cell_layout(cfg):
        if name == "nonconvex_dual":
            q = ds["qp_path_dual"].transpose("method", "episode", ...).values
            arr = np.where(q < 0, np.nan, np.isin(q, NONCONVEX_PATHS).astype(np.float64))
        elif name == "unproved_dual":
            q = ds["qp_status_dual"].transpose("method", "episode", ...).values
            arr = np.where(q < 0, np.nan, (q == STATUS_GAP).astype(np.float64))
        elif name in ("violation_worst", "violating"):  # the summary form's safety statistics (D-SAFETY)
            worst = worst_violation(ds["violation"].transpose("method", "episode", "time", "constraint").values)
            arr = worst if name == "violation_worst" else violating(worst)
        elif name == "fallback":
            q = ds["fallback"].transpose("method", "episode", ...).values
            arr = np.where(q < 0, np.nan, q.astype(np.float64))
        else:
            first = SUMMARY_VARIABLES[name].dims[1]
            arr = ds[name].transpose(first, "episode", ...).values.astype(np.float64)
        blocks.append(np.moveaxis(arr, 1, 0).reshape(e, -1))
    values = np.ascontiguousarray(np.concatenate(blocks, axis=1))
    cells = values.shape[1]
    out: dict[str, Any] = {}
    cover = dyadic_cover(unit.lo, unit.hi)
    nodes = [reduce_node(values[(k << j) - unit.lo : ((k + 1) << j) - unit.lo]) for j, k in cover]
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
    for name in episode_variables(cfg):
        out[f"ep:{name}"] = np.asarray(ds[name].values, dtype=np.float64)
    if task.traces:
        out["traces"] = values
    out["_backend"] = str(ds.attrs.get("backend", "?"))
    out["_seconds"] = time.perf_counter() - t0
    out["_versions"] = runtime_versions()  # the worker's: on a cluster it may differ from the coordinator's
    return out


def runtime_versions() -> dict[str, str | None]:
    """The versions that decide a unit's bits: ``dualmpc``, ``numpy``, ``numba`` (None if missing), ``python``.

    Looked up without importing numba (its metadata only).
    """
    import platform
    from importlib import metadata

    from dualmpc._version import __version__

    try:
        numba: str | None = metadata.version("numba")
    except metadata.PackageNotFoundError:
        numba = None
    return {"dualmpc": __version__, "numpy": np.__version__, "numba": numba, "python": platform.python_version()}
