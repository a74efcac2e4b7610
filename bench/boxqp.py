"""Benchmark: the batched box-QP solver (``dualmpc.qp.box.solve_box_qp``) against DAQP.

Prints QPs per second and microseconds per QP of

* ``default``: ``solve_box_qp(H, f, lb, ub)`` (validate=True, compute_lambda_min=True, threads default);
* ``lean``: ``solve_box_qp(H, f, lb, ub, validate=False, compute_lambda_min=False)`` (same threads);
* ``kernel``: the compiled batch kernel of ``solve_box_qp``'s numba path, ``dualmpc._numba.boxqp.boxqp_range``,
  called directly, single-threaded, on the whole batch in preallocated contiguous arrays (outputs included),
  without lambda_min (what the kernel itself costs per QP);
* ``single`` (batch 1 rows only): ``dualmpc.BoxQPWorkspace(k).solve(H, f, lb, ub, out=...)``, the single-problem
  entry point, one problem at a time in a Python loop like DAQP's, cold starts, outputs preallocated (one
  ``(pool, k)`` array, ``out`` a row of it), the workspace built before timing; its defaults (convexity by Cholesky,
  no lambda_min, KKT certificate, errors on failure, only the checks made in the kernel);
* ``DAQP``: ``daqp.solve`` on the same problems, one at a time in a Python loop, in the same process;

for random strictly convex problems of 3, 12 and 50 variables and a "paper-like" 3-variable set (the CE
condensed QP of the paper's double integrator), at batch sizes 1, 100, 10^4 and 10^5, and the ratio
ours/DAQP in QPs/s (> 1: ours is faster), DAQP being timed in the same process and run. Every measured solution
is checked against DAQP's to 1e-8, and the workspace's against the batch kernel's bit for bit (the same kernel
code).

Problems (seeded with ``numpy.random.SeedSequence(seed, spawn_key=(set,))``):

* random, k variables: ``H = G G' / k + I`` with ``G`` standard normal (eigenvalues in about [1, 5]),
  ``f = -s H z`` with ``z`` standard normal, box ``[-1, 1]``; the scale ``s`` is calibrated so that about
  40 % of the bounds are active at the solution (the unconstrained minimiser is ``s z``);
* paper-like: ``dualmpc.qp.condense.condense`` of ``A = [[1, .1], [0, 1]]``, ``B = [[.005], [.1]]``,
  ``L = blkdiag(diag(10, 1), 1)``, ``P = diag(10, 1)``, ``N = 3`` at random ``x0 = s * normal``, box
  ``|u| <= 10`` (the paper's), ``s`` calibrated the same way.

Batch size ``b < pool`` (pool = 2000, 300 with ``--quick``): one repeat is ``pool / b`` calls on consecutive
slices of the first ``pool`` problems (batch 1: 2000 single calls with ``H`` of shape (k, k)), so even tiny
batches are timed over many calls; 5 repeats. Larger batches: one call per repeat, 3 repeats. Best repeat
counts; the garbage collector is off while timing (as in timeit). Rows whose estimated time exceeds
``--budget`` seconds (default 20) skip their slowest methods (reported below the table); DAQP, whose
per-QP cost does not depend on the batch, is then timed on the first problems of the batch only. With
``--repeat R`` every row is run R times (interleaving the methods within each run): the table keeps the best
time of all runs, and the range over the runs (of the times, and of each run's ratio to DAQP) is printed below
it, since on a shared machine the best of 5 still moves by 5-10 % from run to run.

DAQP runs with ``primal_tol = 1e-10`` (``--daqp-primal-tol``): with its default 1e-6 it returned, on one of
10^5 random 12-variable problems, a point 9.9e-7 outside the box (a near-degenerate bound with multiplier
~2e-6), which fails the 1e-8 comparison; the tighter tolerance costs it about 2 %.

Usage::

    python bench/boxqp.py                      # full run (a few minutes)
    python bench/boxqp.py --quick              # smoke run, < 20 s
    python bench/boxqp.py --markdown           # also print the table as Markdown
    python bench/boxqp.py --overhead           # also break down the batch-size-1 time of solve_box_qp and BoxQPWorkspace
    python bench/boxqp.py --sizes 3 12 --batches 1 --no-paper --repeat 5   # batch 1 only, 5 runs of the rows
    python bench/boxqp.py --sizes 3 12 --batches 1 10000 --threads 1 --no-paper
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import io
import os
import platform
import pstats
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib.metadata import version
from typing import Any

# isort: split
import _cache  # noqa: F401  (numba's cache folder keyed on the compiled sources, before numba is imported)

# isort: split
import daqp
import numba
import numpy as np

from dualmpc._numba import boxqp as FK
from dualmpc._runtime import default_threads
from dualmpc.qp.box import BoxQPSolution, BoxQPWorkspace, solve_box_qp
from dualmpc.qp.condense import condense

PD_TOL = 1e-12  # solve_box_qp's defaults, passed to the raw kernel
TOL = 1e-10
MAX_ENUM = 12
AGREE_TOL = 1e-8  # max |u_ours - u_daqp| accepted
ACTIVE_TARGET = 0.4  # fraction of active bounds the f scaling aims at
METHODS = ("default", "lean", "kernel", "single", "daqp")
PRIORITY = ("daqp", "single", "lean", "kernel", "default")  # order in which a row's budget is handed out
SINGLE_ONLY_AT = 1  # the batch size whose rows time the single-problem workspace (its cost per QP ignores b)
TARGETS = {3: 5e6, 12: 5e5}  # QPs/s at large batches (the project's targets, docs/performance.md)
# DAQP's default primal_tol = 1e-6 lets a bound be violated by up to 1e-6 on near-degenerate problems (seen:
# 9.9e-7 on one of 10^5 random k = 12 problems, where our KKT-certified solution sits on the bound), which fails a
# 1e-8 comparison; a tighter primal_tol costs DAQP ~2 %. Settable with --daqp-primal-tol.
DAQP_KW: dict[str, float] = {"primal_tol": 1e-10}


# ----------------------------------------------------------------------------------------------
# machine
# ----------------------------------------------------------------------------------------------
def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_lines(threads: int) -> list[str]:
    u = platform.uname()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count() or 1
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    coretype = os.environ.get("OPENBLAS_CORETYPE")
    return [
        f"machine : {u.system} {u.release} {u.machine}, CPU {_cpu_model()!r} (platform.processor() = "
        f"{platform.processor()!r})",
        f"cores   : os.cpu_count() = {os.cpu_count()}, usable = {usable}, load average (1/5/15 min) = {load}",
        f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, "
        f"daqp {version('daqp')}",
        f"threads : NUMBA_NUM_THREADS env = {os.environ.get('NUMBA_NUM_THREADS')!r} "
        f"(numba.config = {numba.config.NUMBA_NUM_THREADS}), DUALMPC_THREADS = "
        f"{os.environ.get('DUALMPC_THREADS')!r}, solve_box_qp threads = {threads}",
        f"OPENBLAS_CORETYPE = {coretype!r} (set on some machines; it affects numpy's LAPACK/BLAS, used here "
        "only to generate problems, not by the compiled solver path)",
    ]


# ----------------------------------------------------------------------------------------------
# problems
# ----------------------------------------------------------------------------------------------
@dataclass
class ProblemSet:
    """``n`` problems of one kind; ``f = scale * f0``."""

    name: str
    k: int
    H: np.ndarray
    f0: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    scale: float = 1.0
    f: np.ndarray = field(init=False)
    note: str = ""

    def __post_init__(self) -> None:
        self.f = self.scale * self.f0

    def rescale(self, scale: float) -> None:
        self.scale = scale
        self.f = np.ascontiguousarray(scale * self.f0)

    @property
    def n(self) -> int:
        return self.f0.shape[0]


def random_set(k: int, n: int, seed: int) -> ProblemSet:
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k,)))
    H = np.empty((n, k, k))
    z = np.empty((n, k))
    chunk = max(1, 2_000_000 // (k * k))
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        G = rng.standard_normal((b - a, k, k)) / np.sqrt(k)
        Hc = G @ np.swapaxes(G, -1, -2)
        Hc = 0.5 * (Hc + np.swapaxes(Hc, -1, -2))  # exactly symmetric
        Hc[:, np.arange(k), np.arange(k)] += 1.0
        H[a:b] = Hc
        z[a:b] = rng.standard_normal((b - a, k))
    f0 = -np.einsum("bij,bj->bi", H, z)
    lam = np.linalg.eigvalsh(H[: min(n, 1000)])
    cond = lam[:, -1] / lam[:, 0]
    note = f"H = G G'/k + I, cond(H) in [{cond.min():.2f}, {cond.max():.2f}]; box [-1, 1]"
    return ProblemSet(f"k={k}", k, H, f0, -np.ones((n, k)), np.ones((n, k)), note=note)


def paper_set(n: int, seed: int) -> ProblemSet:
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    Q = np.diag([10.0, 1.0])
    L = np.zeros((3, 3))
    L[:2, :2] = Q
    L[2, 2] = 1.0
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1_000_003,)))
    x0 = rng.standard_normal((n, 2))
    qp = condense(A, B, x0, L, Q, 3)
    H = np.ascontiguousarray(np.broadcast_to(qp.H, (n, 3, 3)))
    lam = np.linalg.eigvalsh(qp.H)
    note = f"CE condensed QP of the double integrator, N = 3, one H (cond {lam[-1] / lam[0]:.2f}); box [-10, 10]"
    return ProblemSet(
        "paper3", 3, H, np.ascontiguousarray(qp.f), -10 * np.ones((n, 3)), 10 * np.ones((n, 3)), note=note
    )


BACKEND = ["numba"]
"""Backend of the ``default`` and ``lean`` rows (``--backend``); ``auto`` would send batches below 20,000 to numpy."""


def active_fraction(u: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float:
    return float(np.mean((u <= lb + 1e-12) | (u >= ub - 1e-12)))


def calibrate(ps: ProblemSet, m: int, target: float = ACTIVE_TARGET) -> float:
    """Set ``ps.scale`` so that about ``target`` of the bounds are active (bisection in log scale)."""
    m = min(m, ps.n)
    lo, hi = np.log(0.01), np.log(100.0)
    frac = 0.0
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        sol = solve_box_qp(
            ps.H[:m], np.exp(mid) * ps.f0[:m], ps.lb[:m], ps.ub[:m], validate=False, compute_lambda_min=False
        )
        frac = active_fraction(sol.u, ps.lb[:m], ps.ub[:m])
        if frac < target:
            lo = mid
        else:
            hi = mid
    ps.rescale(float(np.exp(0.5 * (lo + hi))))
    return frac


# ----------------------------------------------------------------------------------------------
# the four methods: each builds a "run" callable over slices of the first n problems
# ----------------------------------------------------------------------------------------------
def _chunks(ps: ProblemSet, n: int, b: int) -> list[tuple[np.ndarray, ...]]:
    if b == 1:  # one problem, as a user would pass it: H (k, k), f (k,)
        return [(ps.H[i], ps.f[i], ps.lb[i], ps.ub[i]) for i in range(n)]
    return [(ps.H[a : a + b], ps.f[a : a + b], ps.lb[a : a + b], ps.ub[a : a + b]) for a in range(0, n, b)]


@dataclass
class Runner:
    """``run()`` solves ``n`` problems (in calls of batch ``b``) and returns what ``solutions`` turns into u."""

    run: Callable[[], Any]
    solutions: Callable[[Any], np.ndarray]
    reset: Callable[[], None] = lambda: None
    n: int = 0


def sbqp_runner(ps: ProblemSet, n: int, b: int, threads: int | None, lean: bool) -> Runner:
    chunks = _chunks(ps, n, b)
    kw: dict[str, Any] = {"threads": threads, "backend": BACKEND[0]}
    if lean:
        kw.update(validate=False, compute_lambda_min=False)

    def run() -> list[BoxQPSolution]:
        out = []
        append = out.append
        for H, f, lb, ub in chunks:
            append(solve_box_qp(H, f, lb, ub, **kw))
        return out

    def solutions(out: list[BoxQPSolution]) -> np.ndarray:
        if not all(s.certified for s in out):
            raise RuntimeError("solve_box_qp returned an uncertified solution")
        return np.concatenate([s.u.reshape(-1, ps.k) for s in out])

    return Runner(run, solutions, n=n)


def kernel_runner(ps: ProblemSet, n: int, b: int) -> Runner:
    """``dualmpc._numba.boxqp.boxqp_range`` (the kernel of solve_box_qp's numba path) on calls of b problems, 1 thread."""
    k = ps.k
    mi = max(10, 2 * k)
    H, f, lb, ub = (np.ascontiguousarray(a[:n]) for a in (ps.H, ps.f, ps.lb, ps.ub))
    warm = np.zeros((1, k), dtype=np.int8)  # not read: cold starts
    u = np.empty((n, k))
    objective, kkt, lam = np.empty(n), np.empty(n), np.empty(n)
    status, path, code = (np.empty(n, dtype=np.int8) for _ in range(3))
    iters = np.empty(n, dtype=np.int32)
    active = np.empty((n, k), dtype=np.int8)
    outs = (u, objective, status, path, kkt, lam, iters, code, active)
    fn = FK.boxqp_range
    starts = list(range(0, n, b))

    def run() -> int:
        flags = 0
        for a in starts:
            flags |= fn(
                H, f, lb, ub, warm, False, a, min(n, a + b), PD_TOL, TOL, mi, MAX_ENUM, False, False, False, *outs
            )
        return flags

    def solutions(flags: int) -> np.ndarray:
        if flags or np.any(status != 0):
            raise RuntimeError(f"kernel: {int(np.sum(status != 0))} problems not certified optimal")
        return u.copy()

    return Runner(run, solutions, n=n)


def daqp_runner(ps: ProblemSet, n: int) -> Runner:
    k = ps.k
    A = np.zeros((0, k))
    sense = np.zeros(k, dtype=np.int32)
    items = [(ps.H[i], ps.f[i], A, ps.ub[i], ps.lb[i], sense) for i in range(n)]
    solve = daqp.solve
    kw = dict(DAQP_KW)

    def run() -> tuple[list[np.ndarray], list[int]]:
        xs: list[np.ndarray] = []
        flags: list[int] = []
        for args in items:
            x, _fval, flag, _info = solve(*args, **kw)
            xs.append(x)
            flags.append(flag)
        return xs, flags

    def solutions(out: tuple[list[np.ndarray], list[int]]) -> np.ndarray:
        u = np.array(out[0], dtype=float).reshape(-1, k)
        u[np.asarray(out[1]) != 1] = np.nan  # exitflag 1: optimal
        return u

    return Runner(run, solutions, n=n)


def single_runner(ps: ProblemSet, n: int) -> Runner:
    """``BoxQPWorkspace.solve`` in a Python loop, one problem per call, into rows of one preallocated array."""
    ws = BoxQPWorkspace(ps.k)
    U = np.empty((n, ps.k))
    items = [(ps.H[i], ps.f[i], ps.lb[i], ps.ub[i], U[i]) for i in range(n)]  # C-contiguous views: the fast path
    solve = ws.solve

    def run() -> np.ndarray:
        for H, f, lb, ub, out in items:
            solve(H, f, lb, ub, out=out)  # on_failure="raise": an uncertified solution would raise here
        return U

    def solutions(out: np.ndarray) -> np.ndarray:
        return out.copy()

    return Runner(run, solutions, n=n)


def make_runner(method: str, ps: ProblemSet, n: int, b: int, threads: int | None) -> Runner:
    if method == "default":
        return sbqp_runner(ps, n, b, threads, lean=False)
    if method == "lean":
        return sbqp_runner(ps, n, b, threads, lean=True)
    if method == "kernel":
        return kernel_runner(ps, n, b)
    if method == "single":
        return single_runner(ps, n)
    return daqp_runner(ps, n)


def pilot(ps: ProblemSet, threads: int | None, m: int) -> dict[str, tuple[float, float]]:
    """Warm up every method (numba compile, first calls) and estimate (seconds per call at b=1, per QP at b=m)."""
    m = min(m, ps.n)
    est = {}
    for meth in METHODS:
        one = make_runner(meth, ps, min(m, 20), 1, threads)
        many = make_runner(meth, ps, m, m, threads)
        for r in (one, many):  # warm-up
            r.reset()
            r.run()
        one.reset()
        t0 = time.perf_counter()
        one.run()
        t1 = (time.perf_counter() - t0) / one.n
        many.reset()
        t0 = time.perf_counter()
        many.run()
        tm = (time.perf_counter() - t0) / m
        est[meth] = (t1, tm)
    return est


def estimate(est: tuple[float, float], n: int, b: int) -> float:
    """Seconds for one repeat: n / b calls of batch b."""
    t1, tm = est
    return (n / b) * (max(t1 - tm, 0.0) + b * tm)


# ----------------------------------------------------------------------------------------------
# one row of the table
# ----------------------------------------------------------------------------------------------
@dataclass
class Row:
    set_name: str
    batch: int
    n: int
    best: dict[str, float] = field(default_factory=dict)  # seconds per QP
    reps: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, float] = field(default_factory=dict)  # method -> estimated seconds
    n_daqp: int = 0
    mismatch: list[str] = field(default_factory=list)
    daqp_failed: int = 0
    maxdiff: float = np.nan
    diffs: dict[str, float] = field(default_factory=dict)
    runs: list[dict[str, float]] = field(default_factory=list)  # best seconds per QP of each run (--repeat)
    kernels_differ: int = -1  # problems whose u differs between workspace and kernel in any bit (-1: not compared)


def merge_runs(runs: Sequence[Row]) -> Row:
    """One row from ``--repeat`` runs of it: the best time of all runs, the worst agreement, every run's times."""
    per_run = [dict(r.best) for r in runs]
    row = runs[0]
    for r in runs[1:]:
        for m, t in r.best.items():
            row.best[m] = min(row.best.get(m, np.inf), t)
            row.reps[m] = row.reps.get(m, 0) + r.reps.get(m, 0)
        row.maxdiff = max(row.maxdiff, r.maxdiff)
        row.mismatch += [x for x in r.mismatch if x not in row.mismatch]
        row.daqp_failed = max(row.daqp_failed, r.daqp_failed)
        row.kernels_differ = max(row.kernels_differ, r.kernels_differ)
    row.runs = per_run
    return row


def print_repeats(rows: Sequence[Row]) -> None:
    """Range over the runs of each row: us/QP per method and, run by run, the ratio to DAQP timed in the same run."""
    print(f"\nrepeats ({len(rows[0].runs)} runs of every row; each run best of its repeats):")
    for r in rows:
        for m in METHODS:
            ts = [run[m] for run in r.runs if m in run]
            if not ts:
                continue
            line = f"  {r.set_name:7s} x {r.batch:>7,} {m:8s} {_us(min(ts)):>8s} .. {_us(max(ts)):>8s} us/QP"
            if m != "daqp":
                ratios = [run["daqp"] / run[m] for run in r.runs if m in run and "daqp" in run]
                line += f"   vs DAQP {min(ratios):.2f}x .. {max(ratios):.2f}x"
            print(line)


def bench_row(
    ps: ProblemSet, b: int, pool: int, threads: int | None, est: dict[str, tuple[float, float]], budget: float
) -> Row:
    n = max(b, pool)
    n = min(n, ps.n)
    reps_max = 5 if b < pool else 3
    row = Row(ps.name, b, n)
    # DAQP solves one problem at a time, so its cost per QP does not depend on b: cap it at a quarter of the budget
    n_daqp = min(n, max(pool, int(0.25 * budget / max(est["daqp"][1], 1e-9))))
    row.n_daqp = n_daqp
    remaining = budget
    plan = []
    for meth in PRIORITY:
        if meth == "single" and b != SINGLE_ONLY_AT:
            continue
        e = estimate(est[meth], n_daqp if meth == "daqp" else n, b)
        if e <= remaining or meth == "daqp":
            plan.append(meth)
            remaining -= e
        else:
            row.skipped[meth] = e
    runners = {m: make_runner(m, ps, n_daqp if m == "daqp" else n, b, threads) for m in plan}
    outs: dict[str, Any] = {}
    spent = 0.0
    last: dict[str, float] = {}
    for rep in range(reps_max):
        for meth in plan:
            if rep and spent + last[meth] > budget:
                continue
            r = runners[meth]
            r.reset()
            outs.pop(meth, None)
            gc.collect()
            gc.disable()  # as timeit does: a loop that keeps 10^5 results would otherwise pay for collections
            try:
                t0 = time.perf_counter()
                out = r.run()
                dt = time.perf_counter() - t0
            finally:
                gc.enable()
            spent += dt
            last[meth] = dt
            outs[meth] = out
            row.reps[meth] = row.reps.get(meth, 0) + 1
            row.best[meth] = min(row.best.get(meth, np.inf), dt / r.n)
    # correctness: every method against DAQP on the problems DAQP solved
    ud = runners["daqp"].solutions(outs["daqp"])
    ok = np.all(np.isfinite(ud), axis=1)
    row.daqp_failed = int(np.sum(~ok))
    worst = 0.0
    for meth in plan:
        if meth == "daqp":
            continue
        u = runners[meth].solutions(outs[meth])[:n_daqp]
        dev = np.max(np.abs(u - ud), axis=1, initial=0.0)
        d = float(np.max(dev[ok], initial=0.0))
        row.diffs[meth] = d
        worst = max(worst, d)
        for i in np.flatnonzero(ok & (dev > AGREE_TOL))[:3]:  # who is right? feasibility and objective of both
            H, f, lb, ub = ps.H[i], ps.f[i], ps.lb[i], ps.ub[i]
            J = [0.5 * x @ H @ x + f @ x for x in (u[i], ud[i])]
            viol = [float(max(np.max(lb - x), np.max(x - ub), 0.0)) for x in (u[i], ud[i])]
            row.mismatch.append(
                f"problem {i} ({meth}): |du| = {dev[i]:.2e}; ours J = {J[0]:.15g}, bound violation {viol[0]:.1e}; "
                f"DAQP J = {J[1]:.15g}, bound violation {viol[1]:.1e}"
            )
    row.maxdiff = worst
    if "kernel" in outs and "single" in outs:  # the same kernel code: the same bits
        un = runners["kernel"].solutions(outs["kernel"])[: runners["single"].n]
        us = runners["single"].solutions(outs["single"])
        row.kernels_differ = int(np.sum(np.any(un != us, axis=1)))
    return row


# ----------------------------------------------------------------------------------------------
# output
# ----------------------------------------------------------------------------------------------
def _rate(x: float) -> str:
    if x >= 1e6:
        return f"{x / 1e6:.2f} M"
    if x >= 1e3:
        return f"{x / 1e3:.1f} k"
    return f"{x:.0f}"


def _us(sec: float) -> str:
    us = sec * 1e6
    return f"{us:.3f}" if us < 10 else (f"{us:.1f}" if us < 1000 else f"{us:.0f}")


HEADER = [
    "set", "batch",
    "default QP/s", "us/QP", "vs DAQP",
    "lean QP/s", "us/QP", "vs DAQP",
    "kernel 1T QP/s", "us/QP", "vs DAQP",
    "single QP/s", "us/QP", "vs DAQP",
    "DAQP QP/s", "us/QP",
    "max|du|",
]  # fmt: skip


def table_cells(rows: Sequence[Row]) -> tuple[list[list[str]], list[str]]:
    cells = []
    notes = []
    for r in rows:
        c = [r.set_name, f"{r.batch:,}"]
        td = r.best.get("daqp", np.nan)
        for meth in ("default", "lean", "kernel", "single"):
            if meth in r.best:
                t = r.best[meth]
                c += [_rate(1 / t), _us(t), f"{td / t:.2f}x"]
            elif meth == "single" and r.batch != SINGLE_ONLY_AT:
                c += ["-", "-", "-"]  # one problem per call: timed at batch 1 only
            else:
                c += ["skipped", "-", "-"]
                notes.append(
                    f"{r.set_name} x {r.batch:,} {meth}: skipped, estimated {r.skipped.get(meth, np.nan):.0f} s "
                    f"(over the row budget)"
                )
        daqp_mark = "*" if r.n_daqp < r.n else ""
        c += [_rate(1 / td) + daqp_mark, _us(td)]
        flag = "" if r.maxdiff <= AGREE_TOL else " FAIL"
        c.append(f"{r.maxdiff:.1e}{flag}")
        cells.append(c)
        if r.n_daqp < r.n:
            notes.append(f"{r.set_name} x {r.batch:,}: * DAQP timed on the first {r.n_daqp:,} of the {r.n:,} problems")
        notes += [f"{r.set_name} x {r.batch:,}: MISMATCH {m}" for m in r.mismatch]
        if r.kernels_differ > 0:
            notes.append(f"{r.set_name} x {r.batch:,}: kernel and workspace differ on {r.kernels_differ} problems")
        if r.daqp_failed:
            notes.append(f"{r.set_name} x {r.batch:,}: DAQP exitflag != 1 on {r.daqp_failed} problems (not compared)")
    return cells, notes


def print_plain(cells: list[list[str]]) -> None:
    w = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h) for i, h in enumerate(HEADER)]
    groups = [
        ("", 2),
        ("(a) default", 3),
        ("(b) lean", 3),
        ("(c) raw kernel, 1 thread", 3),
        ("(e) BoxQPWorkspace loop", 3),
        ("(d) DAQP loop", 2),
        ("", 1),
    ]
    line = []
    i = 0
    for title, span in groups:
        width = sum(w[i : i + span]) + 2 * (span - 1)
        line.append(title.center(width))
        i += span
    print("  ".join(line).rstrip())
    print("  ".join(h.rjust(w[i]) for i, h in enumerate(HEADER)))
    print("  ".join("-" * x for x in w))
    for c in cells:
        print("  ".join(s.rjust(w[i]) for i, s in enumerate(c)))


def print_markdown(cells: list[list[str]]) -> None:
    hdr = ["set", "batch"]
    for g in ("default", "lean", "kernel (1 thread)", "single (BoxQPWorkspace)"):
        hdr += [f"{g} QP/s", "us/QP", "vs DAQP"]
    hdr += ["DAQP QP/s", "us/QP", "max abs du"]
    print("| " + " | ".join(hdr) + " |")
    print("|" + "|".join(["---"] + ["---:"] * (len(hdr) - 1)) + "|")
    for c in cells:
        print("| " + " | ".join(c) + " |")


def print_targets(rows: Sequence[Row], ps_by_name: dict[str, ProblemSet]) -> None:
    print("\ntargets (docs/performance.md):")
    for k, target in TARGETS.items():
        big = [r for r in rows if ps_by_name[r.set_name].k == k and r.batch >= 10_000]
        if not big:
            continue
        for meth in ("lean", "default", "kernel"):
            vals = [(1 / r.best[meth], r) for r in big if meth in r.best]
            if not vals:
                continue
            best, r = max(vals, key=lambda t: t[0])
            verdict = "met" if best >= target else "NOT met"
            print(
                f"  >= {_rate(target)}QP/s at {k} variables, large batches: {meth:10s} best {_rate(best)}QP/s "
                f"({r.set_name} x {r.batch:,}) -> {verdict}"
            )
    ones = [r for r in rows if r.batch == 1]
    for r in ones:
        for meth in ("single", "lean", "default"):
            if meth not in r.best:
                continue
            tm, td = r.best[meth], r.best["daqp"]
            verdict = "met" if tm <= td else f"NOT met ({tm / td:.1f}x slower)"
            print(
                f"  batch 1 no slower than DAQP, {r.set_name:7s} {meth:7s}: {_us(tm)} us vs DAQP {_us(td)} us -> "
                f"{verdict}"
            )


# ----------------------------------------------------------------------------------------------
# batch-size-1 overhead of solve_box_qp
# ----------------------------------------------------------------------------------------------
def _per_call(fn: Callable[[], Any], n: int = 5000, repeats: int = 5) -> float:
    fn()
    best = np.inf
    for _ in range(repeats):
        gc.collect()
        gc.disable()
        try:
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best = min(best, (time.perf_counter() - t0) / n)
        finally:
            gc.enable()
    return best


def workspace_overhead(ps: ProblemSet) -> None:
    """Where the time of one ``BoxQPWorkspace.solve`` goes: Python wrapper, numba dispatch, the solve itself."""
    k = ps.k
    # the cost per QP of the code the workspace runs (the batch kernel's): boxqp_range over the whole set, 1 thread
    kr = kernel_runner(ps, ps.n, ps.n)
    kr.run()
    per_qp_batch = np.inf
    for _ in range(3):
        kr.reset()
        t0 = time.perf_counter()
        kr.run()
        per_qp_batch = min(per_qp_batch, (time.perf_counter() - t0) / kr.n)
    H1, f1, l1, u1 = ps.H[0], ps.f[0], ps.lb[0], ps.ub[0]
    ws = BoxQPWorkspace(k)
    out = np.empty(k)
    fn = FK.boxqp_single
    work = ws._work  # the workspace's own array, for the raw kernel calls
    f_short = np.zeros(k + 1)  # the kernel returns ERR_SHAPE_F before any work: what dispatch alone costs
    pieces: list[tuple[str, Callable[[], Any]]] = [
        ("ws.solve(H, f, lb, ub, out=out)", lambda: ws.solve(H1, f1, l1, u1, out=out)),
        ("ws.solve(H, f, lb, ub) (a new output array per call)", lambda: ws.solve(H1, f1, l1, u1)),
        ("ws.solve(..., out=out, warm_start=ws.active) (from its own last active set)",
         lambda: ws.solve(H1, f1, l1, u1, out=out, warm_start=ws.active)),
        ("  FK.boxqp_single(6 arrays) called directly (dispatch + solve)", lambda: fn(H1, f1, l1, u1, out, work)),
        ("  FK.boxqp_single with a wrong-size f (dispatch + shape checks only)",
         lambda: fn(H1, f_short, l1, u1, out, work)),
        ("  np.empty(k)", lambda: np.empty(k)),
    ]  # fmt: skip
    print(
        f"\nBoxQPWorkspace (the single-problem entry point), {ps.name}, problem 0 of the set, best of 5 x 5000 calls, "
        "cold starts unless said:"
    )
    res = {}
    for name, f in pieces:
        res[name] = _per_call(f)
        print(f"    {name:72s} {res[name] * 1e6:8.2f} us")
    total, raw, disp = (res[pieces[i][0]] for i in (0, 3, 4))
    print(
        f"    -> Python wrapper ~{(total - raw) * 1e6:.2f} us, numba dispatch ~{disp * 1e6:.2f} us, solve "
        f"~{(raw - disp) * 1e6:.2f} us on this problem (inside a large batch the batch kernel, boxqp_range, averages "
        f"{per_qp_batch * 1e6:.3f} us per QP over the {kr.n:,} problems of the set)"
    )


def overhead_report(ps: ProblemSet, threads: int | None, large: int) -> None:
    """Time the pieces of the lean path of solve_box_qp for one problem (k, k) (replicated from boxqp.py)."""
    from dualmpc import _validate as v
    from dualmpc._runtime import resolve_backend, run_split
    from dualmpc.qp.box import _block_size

    k = ps.k
    H1, f1, l1, u1 = ps.H[0], ps.f[0], ps.lb[0], ps.ub[0]
    nthreads = default_threads() if threads is None else threads
    print(f"\nbatch-size-1 overhead, {ps.name} (one problem, H of shape ({k}, {k})), best of 5 x 5000 calls:")
    totals = {
        "solve_box_qp default": lambda: solve_box_qp(H1, f1, l1, u1, backend=BACKEND[0], threads=threads),
        "solve_box_qp lean": lambda: solve_box_qp(
            H1, f1, l1, u1, validate=False, compute_lambda_min=False, threads=threads, backend=BACKEND[0]
        ),
        "solve_box_qp validate=False, compute_lambda_min=True": lambda: solve_box_qp(
            H1, f1, l1, u1, validate=False, threads=threads, backend=BACKEND[0]
        ),
        "solve_box_qp validate=True, compute_lambda_min=False": lambda: solve_box_qp(
            H1, f1, l1, u1, compute_lambda_min=False, threads=threads, backend=BACKEND[0]
        ),
        "daqp.solve": lambda: daqp.solve(H1, f1, np.zeros((0, k)), u1, l1, np.zeros(k, dtype=np.int32), **DAQP_KW),
    }
    res = {name: _per_call(fn) for name, fn in totals.items()}
    for name, t in res.items():
        print(f"  {name:58s} {t * 1e6:9.2f} us")
    info = daqp.solve(H1, f1, np.zeros((0, k)), u1, l1, np.zeros(k, dtype=np.int32))[3]
    print(
        f"  {'  (DAQP internal setup + solve time, from its info)':58s} {(info['setup_time'] + info['solve_time']) * 1e6:9.2f} us"
    )

    # the kernel: call overhead = time at batch 1 - per-QP time inside a large batch
    Hb, fb, lbb, ubb = (np.ascontiguousarray(a[:1]) for a in (ps.H, ps.f, ps.lb, ps.ub))
    warm = np.zeros((1, k), dtype=np.int8)
    mi = max(10, 2 * k)
    u = np.empty((1, k))
    objective, kkt, lam = np.empty(1), np.empty(1), np.empty(1)
    status, path, code = (np.empty(1, dtype=np.int8) for _ in range(3))
    iters = np.empty(1, dtype=np.int32)
    state = np.empty((1, k), dtype=np.int8)
    outs1 = (u, objective, status, path, kkt, lam, iters, code, state)

    def kern1() -> Any:
        return FK.boxqp_range(
            Hb, fb, lbb, ubb, warm, False, 0, 1, PD_TOL, TOL, mi, MAX_ENUM, False, False, False, *outs1
        )

    kr = kernel_runner(ps, min(large, ps.n), min(large, ps.n))
    kr.run()
    best = np.inf
    for _ in range(3):
        kr.reset()
        t0 = time.perf_counter()
        kr.run()
        best = min(best, (time.perf_counter() - t0) / kr.n)
    t_k1 = _per_call(kern1)

    # pieces of the lean path (validate=False), in the order solve_box_qp runs them
    batch: tuple[int, ...] = ()
    Hf = np.broadcast_to(H1, (*batch, k, k)).reshape(-1, k, k)
    ff = np.broadcast_to(f1, (*batch, k)).reshape(-1, k)
    lbf = np.broadcast_to(l1, (*batch, k)).reshape(-1, k)
    ubf = np.broadcast_to(u1, (*batch, k)).reshape(-1, k)
    require = ("C", "W", "A")

    def imports() -> None:
        from dualmpc._numba import boxqp  # noqa: F401
        from dualmpc._runtime import default_threads, resolve_backend, run_split  # noqa: F401

    def solution() -> BoxQPSolution:
        return BoxQPSolution(
            u=u.reshape(*batch, k), objective=objective.reshape(batch), status=status.reshape(batch),
            path=path.reshape(batch), kkt=kkt.reshape(batch), lambda_min=lam.reshape(batch),
            iterations=iters.reshape(batch), active=state.reshape(*batch, k),
        )  # fmt: skip

    pieces: list[tuple[str, Callable[[], Any]]] = [
        ("argument checks (3 'not in' tests)", lambda: ("global" not in ("global", "raise"), "auto" not in ("auto",))),
        ("np.asarray(dtype=float) x 4", lambda: [np.asarray(a, dtype=float) for a in (H1, f1, l1, u1)]),
        (
            "np.broadcast_shapes + broadcast_to(...).reshape x 4",
            lambda: (
                np.broadcast_shapes(H1.shape[:-2], f1.shape[:-1], l1.shape[:-1], u1.shape[:-1]),
                np.broadcast_to(H1, (k, k)).reshape(-1, k, k),
                np.broadcast_to(f1, (k,)).reshape(-1, k),
                np.broadcast_to(l1, (k,)).reshape(-1, k),
                np.broadcast_to(u1, (k,)).reshape(-1, k),
            ),
        ),
        ("function-level imports (boxqp, _solve_numba)", imports),
        ("resolve_backend('auto')", lambda: resolve_backend("auto")),
        (
            "np.all(np.isfinite(lbf)) and np.all(np.isfinite(ubf))",
            lambda: np.all(np.isfinite(lbf)) and np.all(np.isfinite(ubf)),
        ),
        ("warm = np.zeros((1, k), int8) (not read on a cold start)", lambda: np.zeros((1, k), dtype=np.int8)),
        (
            "np.require(C, W, A) x 4 (copies: broadcast_to views are read-only)",
            lambda: [np.require(a, dtype=np.float64, requirements=require) for a in (Hf, ff, lbf, ubf)],
        ),
        ("9 x np.empty (outputs)", lambda: [np.empty(1) for _ in range(9)]),
        ("_block_size(nb, threads, k)", lambda: _block_size(1, nthreads, k)),
        ("default_threads() (os.environ + sched_getaffinity)", default_threads),
        (
            "run_split(no-op, 1, threads) (no thread pool at nb = 1)",
            lambda: run_split(lambda a, b: None, 1, nthreads),
        ),
        ("FK.boxqp_range call, 1 problem (kernel incl. numba dispatch of 24 arguments)", kern1),
        ("BoxQPSolution(...) with 8 reshapes", solution),
    ]
    print("  pieces of the lean path (validate=False, compute_lambda_min=False), replicated from boxqp.py:")
    total = 0.0
    for name, fn in pieces:
        t = _per_call(fn)
        total += t
        print(f"    {name:72s} {t * 1e6:8.2f} us")
    print(
        f"    {'sum of pieces':72s} {total * 1e6:8.2f} us   (measured lean total {res['solve_box_qp lean'] * 1e6:.2f} us)"
    )
    print(
        f"    kernel: {t_k1 * 1e6:.2f} us per call at batch 1 vs {best * 1e6:.3f} us per QP inside a batch of "
        f"{kr.n:,}: call overhead (dispatch of 24 arguments, scratch allocated) "
        f"~{(t_k1 - best) * 1e6:.2f} us"
    )
    print("  thread split of larger batches (run_split with a no-op fn, pure overhead):")
    for nb in (100, 10_000):
        t = _per_call(lambda nb=nb: run_split(lambda a, b: None, nb, nthreads), n=200)
        print(
            f"    {f'run_split(no-op, {nb:,}, threads={nthreads})':72s} {t * 1e6:8.2f} us = {t / nb * 1e6:.3f} us per QP"
        )
    # validation pieces (the default path also computes lambda_min, which costs little at k = 3)
    Ha = v.array("H", H1, (None, None))
    vpieces: list[tuple[str, Callable[[], Any]]] = [
        ("v.scalar x 2 + v.integer", lambda: (v.scalar("tol", TOL, low=0.0, low_open=True), v.scalar("pd_tol", PD_TOL, low=0.0), v.integer("m", 12, low=1, high=16))),
        ("v.array x 4", lambda: (v.array("H", H1, (None, None)), v.array("f", f1, (k,)), v.array("lb", l1, (k,), finite=False), v.array("ub", u1, (k,), finite=False))),
        ("v.symmetric(H)", lambda: v.symmetric("H", Ha)),
        (
            "NaN, lb > ub and empty-box checks (5 np.any)",
            lambda: (np.any(np.isnan(l1)), np.any(np.isnan(u1)), np.any(l1 > u1), np.any(l1 == np.inf), np.any(u1 == -np.inf)),
        ),
    ]  # fmt: skip
    print("  validation (validate=True only):")
    vt = 0.0
    for name, fn in vpieces:
        t = _per_call(fn)
        vt += t
        print(f"    {name:72s} {t * 1e6:8.2f} us")
    print(
        f"    {'sum':72s} {vt * 1e6:8.2f} us   (measured default - lean "
        f"{(res['solve_box_qp default'] - res['solve_box_qp lean']) * 1e6:.2f} us, includes lambda_min)"
    )
    # generic view that survives refactors of boxqp.py
    prof = cProfile.Profile()
    nprof = 3000
    prof.enable()
    for _ in range(nprof):
        solve_box_qp(H1, f1, l1, u1, backend=BACKEND[0], validate=False, compute_lambda_min=False, threads=threads)
    prof.disable()
    s = io.StringIO()
    st_ = pstats.Stats(prof, stream=s)
    st_.sort_stats("tottime")
    print(f"  cProfile of {nprof} lean calls (tottime per call in us; the profiler inflates everything):")
    entries = sorted(st_.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:14]
    for (fname, line, func), (_cc, nc, tt, ct, _callers) in entries:
        where = f"{os.path.basename(fname)}:{line}({func})" if line else func
        print(
            f"    {where:72s} {tt / nprof * 1e6:8.2f} us self, {ct / nprof * 1e6:8.2f} us cum, {nc / nprof:.0f} calls"
        )


# ----------------------------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--sizes", type=int, nargs="+", default=[3, 12, 50], help="numbers of variables (random sets)")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 100, 10_000, 100_000], help="batch sizes")
    p.add_argument("--no-paper", action="store_true", help="leave out the paper-like 3-variable set")
    p.add_argument("--quick", action="store_true", help="small subset for a smoke run (< 20 s)")
    p.add_argument("--threads", type=int, default=None, help="threads of solve_box_qp (default: usable cores)")
    p.add_argument("--budget", type=float, default=None, help="seconds per row (default 20, 2 with --quick)")
    p.add_argument(
        "--backend", choices=("numba", "numpy", "auto"), default="numba", help="backend of the default and lean rows"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--markdown", action="store_true", help="also print the table as Markdown")
    p.add_argument("--overhead", action="store_true", help="break down the batch-size-1 time of solve_box_qp")
    p.add_argument(
        "--repeat", type=int, default=1, help="runs of every row (the table keeps the best; ranges printed below)"
    )
    p.add_argument(
        "--daqp-primal-tol", type=float, default=DAQP_KW["primal_tol"], help="DAQP's primal_tol (its default: 1e-6)"
    )
    args = p.parse_args(argv)
    DAQP_KW["primal_tol"] = args.daqp_primal_tol
    BACKEND[0] = args.backend
    if args.quick:
        sizes = [k for k in args.sizes if k <= 12] or [3]
        batches = [b for b in args.batches if b <= 10_000] or [1, 100]
        pool, budget, ncal = 300, 2.0 if args.budget is None else args.budget, 300
    else:
        sizes, batches, pool, ncal = args.sizes, args.batches, 2000, 2000
        budget = 20.0 if args.budget is None else args.budget
    threads = args.threads
    eff_threads = default_threads() if threads is None else threads
    t_start = time.perf_counter()

    print("box-QP benchmark: dualmpc.solve_box_qp vs DAQP (one QP at a time), same problems, same process")
    for line in machine_lines(eff_threads):
        print("  " + line)
    print(
        f"  repeats: best of 5 (batch < {pool}: each repeat {pool} problems in calls of the batch size) or 3 "
        f"(one call per repeat), gc off while timing; row budget {budget:g} s; solutions checked against DAQP to "
        f"{AGREE_TOL:g}"
    )
    print(
        "  (a) default = solve_box_qp(H, f, lb, ub); (b) lean = validate=False, compute_lambda_min=False; "
        "(c) kernel = dualmpc._numba.boxqp.boxqp_range\n      (solve_box_qp's numba kernel), 1 thread, no lambda_min;\n"
        "      (e) single = BoxQPWorkspace(k).solve(H, f, lb, ub, out=...) in a Python loop (batch-1 rows); "
        f"(d) daqp.solve in a Python loop,\n      settings {DAQP_KW} (else its defaults). "
        "'vs DAQP' = our QPs/s / DAQP's (> 1: faster)."
    )
    print()

    sets: list[tuple[int | str, int]] = [] if args.no_paper else [("paper", 3)]
    sets += [(k, k) for k in sizes]
    rows: list[Row] = []
    ps_by_name: dict[str, ProblemSet] = {}
    for key, k in sets:

        def mk(n: int, key: int | str = key, k: int = k) -> ProblemSet:
            return paper_set(n, args.seed) if key == "paper" else random_set(k, n, args.seed)

        # a small set for calibration and the pilot, then the full set (only as large as the rows need)
        t0 = time.perf_counter()
        small = mk(max(pool, ncal))
        frac = calibrate(small, ncal if k <= 12 else min(ncal, 300))
        est = pilot(small, threads, 200 if k <= 12 else 50)
        need = pool
        for b in batches:
            n = max(b, pool)
            if any(estimate(est[m], n, b) <= budget for m in ("lean", "kernel", "default")):
                need = max(need, n)
        ps = small if need <= small.n else mk(need)
        ps.rescale(small.scale)
        ps_by_name[ps.name] = ps
        print(
            f"[{ps.name}] {ps.n:,} problems, {ps.k} variables; {ps.note}; f scale {ps.scale:.3g} -> "
            f"{100 * frac:.1f} % of the bounds active; setup + warm-up {time.perf_counter() - t0:.1f} s",
            flush=True,
        )
        for b in batches:
            row = merge_runs([bench_row(ps, b, pool, threads, est, budget) for _ in range(args.repeat)])
            rows.append(row)
            done = ", ".join(f"{m} {_us(row.best[m])} us" for m in METHODS if m in row.best)
            print(f"    batch {b:>7,}: {done}; max|du| {row.maxdiff:.1e}", flush=True)

    cells, notes = table_cells(rows)
    print()
    print_plain(cells)
    for note in notes:
        print("  " + note)
    print_targets(rows, ps_by_name)
    if args.repeat > 1 and rows:
        print_repeats(rows)
    worst = max((r.maxdiff for r in rows), default=0.0)
    verdict = "OK" if worst <= AGREE_TOL else "FAILED"
    print(
        f"\nagreement with DAQP: max |u - u_daqp| = {worst:.2e} over all rows and methods (tol {AGREE_TOL:g}): {verdict}"
    )
    compared = [r for r in rows if r.kernels_differ >= 0]
    if compared:
        differ = sum(r.kernels_differ for r in compared)
        print(
            f"workspace vs batch kernel: u bit for bit equal on {len(compared)} rows"
            if differ == 0
            else f"workspace vs batch kernel: u differs in some bit on {differ} problems (see the notes)"
        )
    if args.markdown:
        print()
        print_markdown(cells)
        if notes:
            print()
        for note in notes:
            print(f"- {note}")
    if args.overhead:
        key = "k=3" if "k=3" in ps_by_name else next(iter(ps_by_name))
        overhead_report(ps_by_name[key], threads, max(batches))
        for ps in ps_by_name.values():
            workspace_overhead(ps)
    print(f"\ntotal time {time.perf_counter() - t_start:.1f} s")
    return 0 if worst <= AGREE_TOL else 1


if __name__ == "__main__":
    sys.exit(main())
