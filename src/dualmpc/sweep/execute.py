"""Running a sweep: the serial, process-pool and Dask runners, scheduler checks, progress, :func:`run_sweep`.

``scheduler = "processes"`` (default): a local process pool (spawned, one worker per usable core);
``"serial"``: in this process (debugging); ``"local"``: a new Dask ``LocalCluster``;
``"tcp://HOST:8786"`` (any ``PROTOCOL://`` address): an existing Dask distributed cluster, whose
workers need this package installed. Dask comes with the ``sweep`` extra
(``pip install 'dualmpc[sweep]'``). Workers compute units (:func:`~dualmpc.sweep.units.compute_unit`)
and return their results; this process writes every file (:mod:`dualmpc.sweep.store`), so workers
need no shared file system. Which worker computes a unit does not change a bit of the result
(D-SWEEP-EXACT).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, NamedTuple

import xarray as xr

from dualmpc import _validate as v
from dualmpc.exceptions import (
    ConfigError,
    DualMPCError,
    InvalidTypeError,
    OutOfRangeError,
    SweepError,
    SweepVersionChangedError,
)
from dualmpc.sweep.config import SweepConfig, SweepPoint
from dualmpc.sweep.merge import merge_folder, write_sweep
from dualmpc.sweep.store import (
    UNITS_DIR,
    folder_lock,
    open_folder,
    prepare_out,
    units_to_compute,
    version_changes,
    write_unit,
)
from dualmpc.sweep.units import UnitTask, compute_unit, runtime_versions

__all__ = ["SweepProgress", "check_scheduler", "run_sweep"]

logger = logging.getLogger(__name__)


class SweepProgress(NamedTuple):
    """What a progress callback gets after every finished unit (and once at the start).

    Attributes
    ----------
    units_done, units_total : int
        Finished units (those of earlier runs included) and all units of the sweep.
    points_done, points_total : int
        Points whose every unit is finished, and all points.
    units_this_run : int
        Units computed by this run so far.
    """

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
    """Check a scheduler name before any work is done.

    Parameters
    ----------
    scheduler : str
        ``"processes"``, ``"serial"``, ``"local"`` or a Dask address such as ``"tcp://HOST:8786"``.

    Returns
    -------
    str
        ``scheduler``, unchanged.

    Raises
    ------
    InvalidTypeError
        When it is not a string.
    OutOfRangeError
        When it is none of the above.
    ConfigError
        When it needs Dask and ``dask.distributed`` is not installed.
    """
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


ORPHAN_POLL_S = 1.0
"""How often a worker checks that its coordinator is alive (the fallback of ``PR_SET_PDEATHSIG``)."""


def _exit_with_coordinator(coordinator: int) -> None:  # pragma: no cover - runs in the worker processes
    """End this worker when the coordinator (process ``coordinator``) dies, even by SIGKILL.

    On Linux the kernel sends SIGTERM at the parent's death (``prctl(PR_SET_PDEATHSIG)``); the parent is
    checked right after, since it may have died before the call. Everywhere, a daemon thread also compares
    ``os.getppid()`` with the coordinator every :data:`ORPHAN_POLL_S` seconds and exits at once
    (``os._exit``) when it differs: an orphan is adopted by another process.
    """
    if os.getppid() != coordinator:
        os._exit(143)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            pr_set_pdeathsig = 1
            libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
            if os.getppid() != coordinator:  # died before prctl took effect
                os._exit(143)

    def watch() -> None:
        while True:
            time.sleep(ORPHAN_POLL_S)
            if os.getppid() != coordinator:
                os._exit(143)

    threading.Thread(target=watch, name="dualmpc-orphan-watch", daemon=True).start()


def _init_worker(coordinator: int) -> None:  # pragma: no cover - runs in the worker processes
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _exit_with_coordinator(coordinator)


OnResult = Callable[[UnitTask, dict[str, Any]], None]


def _failure(task: UnitTask, points: Sequence[SweepPoint], exc: BaseException) -> SweepError:
    u = task.unit
    return SweepError(
        f"sweep point {u.point} ({points[u.point].describe()}), episodes {u.lo}..{u.hi - 1} failed: "
        f"{type(exc).__name__}: {exc}"
    )


def _deliver(
    task: UnitTask, result: Callable[[], dict[str, Any]], points: Sequence[SweepPoint], on_result: OnResult
) -> None:
    """Hand a finished unit's result to ``on_result``; a unit that raised in its worker fails the sweep, naming it."""
    try:
        res = result()
    except Exception as exc:
        raise _failure(task, points, exc) from exc
    on_result(task, res)


def _run_serial(tasks: list[UnitTask], points: Sequence[SweepPoint], on_result: OnResult) -> None:
    for task in tasks:
        try:
            res = compute_unit(task)
        except DualMPCError as exc:
            raise _failure(task, points, exc) from exc
        on_result(task, res)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a process pool's running units now (its workers ignore SIGINT), so that nothing outlives this process.

    There is no public way before Python 3.14 (``terminate_workers``), so the pool's process table is read first.
    A worker stopped while it was sending a result leaves half a message in the result pipe, and the pool's
    manager thread then waits in ``recv()`` for the rest forever (this process holds the pipe's write end), so
    the interpreter, which joins that thread at exit, would hang. With the workers gone, closing our write end
    turns that wait into end-of-file, which the thread handles as a broken pool and exits.
    """
    procs = list((getattr(pool, "_processes", None) or {}).values())
    writer = getattr(getattr(pool, "_result_queue", None), "_writer", None)  # shutdown() drops the queue
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.terminate()
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.join(timeout=5)
    with contextlib.suppress(Exception):
        if writer is not None:
            writer.close()


def _run_processes(tasks: list[UnitTask], points: Sequence[SweepPoint], workers: int, on_result: OnResult) -> None:
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold threads
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(tasks)), mp_context=ctx, initializer=_init_worker, initargs=(os.getpid(),)
    )
    # Workers are spawned by submit(); with SIGINT ignored meanwhile they start with it ignored (kept across
    # exec), so Ctrl-C reaches only this process, which stops them (below) instead of tracebacks from each.
    main_thread = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
    try:
        pending: dict[Future[dict[str, Any]], UnitTask] = {pool.submit(compute_unit, t): t for t in tasks}
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, old)
    try:
        while pending:
            done, _ = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            for fut in sorted(done, key=lambda f: pending[f].unit):
                _deliver(pending.pop(fut), fut.result, points, on_result)
    except BaseException:
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)


def _run_dask(
    tasks: list[UnitTask], points: Sequence[SweepPoint], scheduler: str, workers: int, on_result: OnResult, key: str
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
                client.submit(compute_unit, t, key=f"dualmpc-{key[:12]}-{t.unit.name}", pure=False): t for t in tasks
            }
            try:
                for fut in as_completed(list(futures)):
                    _deliver(futures[fut], fut.result, points, on_result)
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
    allow_version_change: bool = False,
) -> xr.Dataset:
    """Run (or resume) a sweep, write ``sweep.nc`` into ``out`` and return the merged Dataset.

    Parameters
    ----------
    sweep : SweepConfig
    out : str or Path, optional
        Output folder (default ``sweep.out``, else ``results/sweep``). Units already finished
        there for the same config are kept; a folder of another config is refused
        (D-SWEEP-RESUME).
    scheduler : str
        ``"processes"`` (default), ``"serial"``, ``"local"`` (a new Dask LocalCluster) or a Dask
        scheduler address ``"tcp://HOST:8786"``.
    workers : int, optional
        Worker processes for ``"processes"`` and ``"local"`` (default: the usable cores).
    progress : callable, optional
        ``progress(SweepProgress)`` after every finished unit (and once at the start).
    log : callable, optional
        Receives one line for resumed and recomputed units (default: the ``logging`` logger of this module).
    command : str, optional
        Stored in the Dataset's attributes.
    allow_version_change : bool
        Resume a folder whose units were computed with other versions of dualmpc, numpy, numba or
        Python (mixing units of different code; said in ``log`` and recorded in the manifest). Refused
        by default (:class:`~dualmpc.exceptions.SweepVersionChangedError`).

    Returns
    -------
    xarray.Dataset
        The sweep Dataset (:mod:`dualmpc.sweep.merge`), ``attrs["complete"] == 1``; bit-identical
        for any chunking, worker count and scheduler (D-SWEEP-EXACT).

    Raises
    ------
    SweepConfigChangedError
        When ``out`` holds a sweep of another config (the message lists what changed).
    SweepError
        When another run holds the folder's lock, or a unit fails (naming its point and episodes;
        the finished units are kept).
    ConfigError
        When ``out`` is not writable or the scheduler needs Dask and it is missing.
    """
    if not isinstance(sweep, SweepConfig):
        raise InvalidTypeError(f"sweep: expected a SweepConfig, found {type(sweep).__name__}")
    scheduler = check_scheduler(scheduler)
    nworkers = _default_workers() if workers is None else v.integer("workers", workers, low=1)
    say = log if log is not None else logger.info
    folder = Path(out if out is not None else (sweep.out or Path("results") / "sweep"))
    prepare_out(folder)
    config_hash = sweep.config_hash()
    units = sweep.units()
    points = sweep.points
    with folder_lock(folder):
        resumed = open_folder(folder, sweep, allow_version_change=allow_version_change, say=say)
        versions = runtime_versions()
        todo = units_to_compute(folder, sweep, say)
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

        def on_result(task: UnitTask, res: dict[str, Any]) -> None:
            worker = res.get("_versions")
            if worker and worker != versions and not allow_version_change:  # a cluster's worker of other versions
                raise SweepVersionChangedError(
                    f"unit {task.unit.name}: computed with other versions than this process ("
                    + "; ".join(version_changes(versions, worker))
                    + "); refusing to mix them (dualmpc sweep --allow-version-change accepts it)"
                )
            write_unit(folder / UNITS_DIR / task.unit.name, res, config_hash=config_hash, unit=task.unit)
            state["done"] += 1
            state["run"] += 1
            per_point_left[task.unit.point] -= 1
            report()

        report()
        tasks = [UnitTask(u, points[u.point].config, sweep.traces, sweep.backend) for u in todo]
        if tasks:
            if scheduler == "serial":
                _run_serial(tasks, points, on_result)
            elif scheduler == "processes":
                _run_processes(tasks, points, nworkers, on_result)
            else:
                _run_dask(tasks, points, scheduler, nworkers, on_result, config_hash)
        ds = merge_folder(folder, sweep, allow_partial=False, command=command)
        write_sweep(ds, folder)
    return ds
