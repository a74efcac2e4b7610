"""Backend choice, thread count and splitting work over threads (the runtime of the compiled kernels)."""

from __future__ import annotations

import functools
import numbers
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Literal

from dualmpc.exceptions import ConfigError, OutOfRangeError

__all__ = [
    "SMALL_WORK",
    "Backend",
    "available_memory",
    "default_threads",
    "numba_available",
    "resolve_backend",
    "run_split",
]

Backend = Literal["auto", "numba", "numpy"]


@functools.cache
def numba_available() -> bool:
    """Whether the compiled kernels (numba) can be used (looked up once per process)."""
    import importlib.util

    # looked up, not imported: importing numba costs about 0.3 s, paid only when a kernel runs
    return importlib.util.find_spec("numba") is not None


SMALL_WORK = 50_000
"""With ``backend="auto"``, jobs below this size run on the numpy reference path.

Size is item-steps for a study (applied methods x episodes x steps of the whole study, not
of a chunk) and problems for :func:`~dualmpc.qp.box.solve_box_qp`. The compiled kernels take
10-20 s to compile the first time (then they are cached on disk); below this size the numpy
path finishes sooner than that. The choice depends on the job's size only, never on the
state of a cache, so the same configuration always runs the same arithmetic.
"""


def resolve_backend(
    backend: str,
    *,
    belief_form: str = "covariance",
    work: int | None = None,
    small: int = SMALL_WORK,
    constrained: bool = False,
) -> Literal["numba", "numpy"]:
    """``"numba"`` or ``"numpy"`` for a requested backend.

    ``"auto"`` picks the compiled kernels when numba is importable, except for small jobs
    (``work`` below ``small``, default :data:`SMALL_WORK`), which run on numpy. The two paths
    agree to rounding (about 1e-12). The compiled kernels implement the
    covariance and Joseph forms of the belief update; the information form always runs on
    the numpy reference path. The compiled kernels take no state or rate constraints:
    ``constrained=True`` (a study with a ``[constraints]`` section) runs on numpy with ``"auto"``
    and refuses ``"numba"``.

    Raises
    ------
    OutOfRangeError
        An unknown ``backend``; ``"numba"`` without numba, or with ``constrained=True`` (naming
        ``backend`` and ``constraints``).
    """
    if backend not in ("auto", "numba", "numpy"):
        raise OutOfRangeError(f"backend: expected 'auto', 'numba' or 'numpy', found {backend!r}")
    if constrained and backend == "numba":
        raise OutOfRangeError(
            "backend, constraints: expected backend 'auto' or 'numpy' for a study with constraints (the compiled "
            "kernels take no state or rate constraints; they run on the numpy path), found 'numba'"
        )
    if backend == "numpy" or belief_form == "information" or constrained:
        return "numpy"
    if not numba_available():
        if backend == "numba":
            raise OutOfRangeError("backend: expected numba to be importable for backend='numba', found it missing")
        return "numpy"
    if backend == "auto" and work is not None and work < small:
        return "numpy"
    return "numba"


def default_threads() -> int:
    """Worker threads for the compiled kernels: ``DUALMPC_THREADS`` or the number of usable cores.

    Raises
    ------
    ConfigError
        Naming ``DUALMPC_THREADS``, when it is set to anything but a positive integer.
    """
    env = os.environ.get("DUALMPC_THREADS")
    if env is not None and env.strip():
        try:
            value = int(env)
        except ValueError:
            raise ConfigError(f"DUALMPC_THREADS: expected a positive integer, found {env!r}") from None
        if value < 1:
            raise ConfigError(f"DUALMPC_THREADS: expected a positive integer, found {value}")
        return value
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def run_split(fn: Callable[[int, int], None], total: int, threads: int, *, block: int = 1024) -> None:
    """Call ``fn(start, stop)`` on contiguous blocks of ``range(total)`` on ``threads`` threads.

    Each item (a pair or a problem) is computed independently of the others, so neither the
    block size nor the thread count changes any number. The main thread waits with a timeout,
    so Ctrl-C is handled within one block: pending blocks are cancelled, running ones finish,
    and ``KeyboardInterrupt`` propagates.

    Raises
    ------
    OutOfRangeError
        Naming ``threads``, when it is not an integer >= 1 (it is never clamped silently).
    """
    if isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or threads < 1:
        raise OutOfRangeError(f"threads: expected an integer >= 1, found {threads!r}")
    threads = max(1, min(int(threads), total))
    starts = list(range(0, total, max(1, block)))
    if threads == 1 or len(starts) <= 1:
        # no pool for a single block or thread (a pool costs ~0.2 ms to start); Ctrl-C is
        # handled between blocks
        for a in starts:
            fn(a, min(total, a + block))
        return
    pool = ThreadPoolExecutor(max_workers=threads)
    futures = [pool.submit(fn, a, min(total, a + block)) for a in starts]
    try:
        for fut in futures:
            while True:
                try:
                    fut.result(timeout=0.2)
                    break
                except TimeoutError:
                    continue
    except BaseException:
        for fut in futures:
            fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation: ``MemAvailable`` of ``/proc/meminfo``, else physical memory.

    ``None`` where neither can be read.
    """
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):  # pragma: no cover - not POSIX
        return None
