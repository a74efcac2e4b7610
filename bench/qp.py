"""Benchmark: the general-inequality QP solver (``dualmpc.qp.dense``) against DAQP, proxsuite and Clarabel.

Convex part (``--part convex``): random feasible strictly convex problems ``min 1/2 U'HU + f'U, lb <= U <= ub,
G U <= h`` (the generator of ``tests/qp/test_dense.py``: ``H = M M'/k + c I`` with ``c`` in [0.1, 1], ``f``
normal times a scale in [0.5, 5], box half-widths in [0.2, 2] with a tenth of the bounds infinite, ``G`` standard
normal, ``h`` in [0.1, 1], so ``U = 0`` is feasible), seeded with ``numpy.random.SeedSequence(seed,
spawn_key=(k, m))``, at the sizes of ``--sizes`` (default k = 12 with 24 rows and k = 40 with 120). Timed, every
method on the same problems and in the same process, the methods interleaved within each repetition (median of
``--repeat``, the garbage collector off while timing):

* ``DAQP``: ``daqp.solve`` one problem at a time in a Python loop (``primal_tol = 1e-10``, as the tests use it);
* ``workspace``: ``dualmpc.qp.dense.QPWorkspace(k, m).solve`` one problem at a time (built before timing);
* ``batch``: ``solve_qp(H, f, lb, ub, G, h, backend="numba", threads=T)`` on the whole set, ``T`` = the usable
  cores (``--threads``);
* ``proxsuite``: ``proxsuite.proxqp.dense.QP`` (box constraints given as such), built, initialised and solved
  one problem at a time (``eps_abs = 1e-9``), when importable; problems it does not report solved (it calls
  a few of these feasible problems primal infeasible) are counted and left out of its deviation;
* ``Clarabel``: one problem at a time on the first ``--clarabel-n`` problems (an interior-point method; its
  setup dominates), when importable.

Printed per size and method: microseconds per problem, throughput relative to DAQP (> 1: faster than DAQP) and
the largest deviation ``max |U - U_workspace| / (1 + |U_workspace|)`` over the problems, so that the timings compare
equal answers. The project's targets at k = 12, m = 24: ``workspace`` no slower than DAQP (ratio >= 1) and
``batch`` >= 5 x DAQP.

Non-convex part (``--part nonconvex``): branch and bound against SCIP on the paper's dual QPs at k = 10, 20, 30
(see :func:`nonconvex_part`; needs pyscipopt, the tests' extra).

Rows part (``--part rows``): branch and bound with rows against SCIP on constrained dual QPs of the paper's
system (see :func:`rows_part`; needs pyscipopt).

Usage::

    python bench/qp.py                         # convex part, both sizes (about a minute)
    python bench/qp.py --quick                 # smoke run
    python bench/qp.py --sizes 12:24 --repeat 9 --markdown
"""

from __future__ import annotations

import argparse
import datetime
import gc
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

# isort: split
import _cache  # noqa: F401  (numba's cache folder keyed on the compiled sources, before numba is imported)

# isort: split
import numba
import numpy as np

from dualmpc.qp.dense import QPWorkspace, solve_qp

TARGET_SINGLE = 1.0  # workspace / DAQP throughput at k = 12, m = 24
TARGET_BATCH = 5.0  # batch / DAQP throughput at k = 12, m = 24
Problems = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


# ----------------------------------------------------------------------------------------------------------------------
# machine
def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _pkg(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return "not installed"


def machine_lines(threads: int) -> list[str]:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), cpu)
    except OSError:
        pass
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain"], capture_output=True, text=True)
        commit += " (uncommitted changes)" if dirty.stdout.strip() else ""
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    u = platform.uname()
    return [
        f"date    : {datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z}, commit {commit}",
        f"machine : {u.system} {u.release} {u.machine}, CPU {cpu!r}",
        f"cores   : os.cpu_count() = {os.cpu_count()}, usable = {_usable_cores()}, load average (1/5/15 min) = {load}",
        f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, daqp {_pkg('daqp')}, "
        f"proxsuite {_pkg('proxsuite')}, clarabel {_pkg('clarabel')}; batch threads = {threads}",
    ]


# ----------------------------------------------------------------------------------------------------------------------
# problems
def random_problems(seed: int, n: int, k: int, m: int) -> Problems:
    """Feasible (``U = 0``) random strictly convex problems, as ``tests/qp/test_dense.py::_random``."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k, m)))
    M = rng.standard_normal((n, k, k))
    H = M @ np.swapaxes(M, -1, -2) / k + 10 ** rng.uniform(-1, 0, (n, 1, 1)) * np.eye(k)
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    f = rng.standard_normal((n, k)) * rng.uniform(0.5, 5.0, (n, 1))
    lb = -rng.uniform(0.2, 2.0, (n, k))
    ub = rng.uniform(0.2, 2.0, (n, k))
    lb = np.where(rng.random((n, k)) < 0.1, -np.inf, lb)
    ub = np.where(rng.random((n, k)) < 0.1, np.inf, ub)
    G = rng.standard_normal((n, m, k))
    h = rng.uniform(0.1, 1.0, (n, m))
    return tuple(np.ascontiguousarray(a) for a in (H, f, lb, ub, G, h))  # type: ignore[return-value]


# ----------------------------------------------------------------------------------------------------------------------
# methods: each maps the problem set to the minimisers of its first `count` problems
Method = Callable[[Problems], np.ndarray]


def daqp_method(P: Problems) -> np.ndarray:
    import daqp

    H, f, lb, ub, G, h = P
    n, k = f.shape
    m = h.shape[1]
    bu = np.minimum(np.concatenate([ub, h], axis=1), 1e30)
    bl = np.maximum(np.concatenate([lb, np.full((n, m), -np.inf)], axis=1), -1e30)
    sense = np.zeros(k + m, np.int32)
    U = np.empty((n, k))
    for b in range(n):
        x, _fval, exitflag, _info = daqp.solve(H[b], f[b], G[b], bu[b], bl[b], sense, primal_tol=1e-10)
        if exitflag != 1:
            raise RuntimeError(f"DAQP: exit flag {exitflag} on problem {b}")
        U[b] = x
    return U


def workspace_method(k: int, m: int) -> Method:
    ws = QPWorkspace(k, m)

    def run(P: Problems) -> np.ndarray:
        H, f, lb, ub, G, h = P
        U = np.empty(f.shape)
        solve = ws.solve
        for b in range(f.shape[0]):
            U[b] = solve(H[b], f[b], lb[b], ub[b], G[b], h[b])
        return U

    return run


def batch_method(threads: int) -> Method:
    def run(P: Problems) -> np.ndarray:
        return solve_qp(*P, backend="numba", threads=threads).u

    return run


def proxsuite_method(P: Problems) -> np.ndarray:
    from proxsuite import proxqp

    H, f, lb, ub, G, h = P
    n, k = f.shape
    m = h.shape[1]
    lbb = np.maximum(lb, -1e20)
    ubb = np.minimum(ub, 1e20)
    lin = np.full(m, -1e20)
    U = np.empty((n, k))
    for b in range(n):
        qp = proxqp.dense.QP(k, 0, m, True)
        qp.settings.eps_abs = 1e-9
        qp.settings.eps_rel = 0.0
        qp.settings.verbose = False
        qp.init(H[b], f[b], None, None, G[b], lin, h[b], lbb[b], ubb[b])
        qp.solve()
        solved = qp.results.info.status == proxqp.QPSolverOutput.PROXQP_SOLVED
        U[b] = qp.results.x if solved else np.nan  # not solved: counted, left out of the deviation
    return U


def clarabel_method(count: int) -> Method:
    def run(P: Problems) -> np.ndarray:
        import clarabel
        import scipy.sparse as sp

        H, f, lb, ub, G, h = P
        k = f.shape[1]
        eye = np.eye(k)
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-12
        U = np.empty((count, k))
        for b in range(count):
            fl, fu = np.isfinite(lb[b]), np.isfinite(ub[b])
            A = np.concatenate([G[b], -eye[fl], eye[fu]])
            rhs = np.concatenate([h[b], -lb[b][fl], ub[b][fu]])
            solver = clarabel.DefaultSolver(
                sp.csc_matrix(np.triu(H[b])), f[b], sp.csc_matrix(A), rhs, [clarabel.NonnegativeConeT(A.shape[0])], st
            )
            U[b] = solver.solve().x
        return U

    return run


def _importable(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


# ----------------------------------------------------------------------------------------------------------------------
# the convex part
def convex_part(args: argparse.Namespace) -> list[str]:
    """Time every method on every size; returns the table's Markdown lines (also printed as text)."""
    threads = args.threads or _usable_cores()
    md = [
        "| k | m | method | us / problem | throughput / DAQP | max deviation in U |",
        "|---:|---:|---|---:|---:|---:|",
    ]
    print(f"{'k':>3} {'m':>4} {'method':<24} {'us/problem':>11} {'x DAQP':>8} {'max dev U':>10}")
    verdicts = []
    notes: list[str] = []
    for k, m in args.sizes:
        n = args.n if k <= 20 else max(1, args.n // 4)
        P = random_problems(args.seed, n, k, m)
        methods: dict[str, tuple[Method, int]] = {
            "DAQP (one at a time)": (daqp_method, n),
            "workspace (one at a time)": (workspace_method(k, m), n),
            f"batch ({threads} threads)": (batch_method(threads), n),
        }
        if _importable("proxsuite"):
            methods["proxsuite (one at a time)"] = (proxsuite_method, n)
        if _importable("clarabel") and args.clarabel_n > 0:
            cn = min(n, args.clarabel_n)
            methods[f"Clarabel (first {cn})"] = (clarabel_method(cn), cn)
        U = {name: fn(P) for name, (fn, _c) in methods.items()}  # warm-up (compilation), answers
        ref = U["workspace (one at a time)"]
        dev = {}
        for name, u in U.items():
            r = ref[: u.shape[0]]
            bad = np.any(np.isnan(u), axis=1)
            dev[name] = float(np.max(np.abs(u[~bad] - r[~bad]) / (1.0 + np.abs(r[~bad])), initial=0.0))
            if np.any(bad):
                notes.append(f"k = {k}, m = {m}: {name} did not solve {int(bad.sum())} of {u.shape[0]} problems")
        times: dict[str, list[float]] = {name: [] for name in methods}
        gc.disable()
        try:
            for _ in range(args.repeat):
                for name, (fn, count) in methods.items():
                    t0 = time.perf_counter()
                    fn(P)
                    times[name].append((time.perf_counter() - t0) / count * 1e6)
        finally:
            gc.enable()
        med = {name: float(np.median(t)) for name, t in times.items()}
        base = med["DAQP (one at a time)"]
        for name in methods:
            ratio = base / med[name]
            print(f"{k:>3} {m:>4} {name:<24} {med[name]:>11.2f} {ratio:>8.2f} {dev[name]:>10.1e}", flush=True)
            md.append(f"| {k} | {m} | {name} | {med[name]:.2f} | {ratio:.2f} | {dev[name]:.1e} |")
        if (k, m) == (12, 24):
            rs = base / med["workspace (one at a time)"]
            rb = base / med[f"batch ({threads} threads)"]
            verdicts.append(
                f"targets at k = 12, m = 24: workspace {rs:.2f} x DAQP (target >= {TARGET_SINGLE:g}: "
                f"{'met' if rs >= TARGET_SINGLE else 'NOT met'}), batch {rb:.2f} x DAQP (target >= "
                f"{TARGET_BATCH:g}: {'met' if rb >= TARGET_BATCH else 'NOT met'})"
            )
    print(f"(median of {args.repeat} interleaved repetitions; {args.n} problems per size, a quarter for k > 20)")
    for line in notes + verdicts:
        print(line)
    return md


# ----------------------------------------------------------------------------------------------------------------------
# the non-convex part
def nonconvex_part(args: argparse.Namespace) -> list[str]:
    """Branch and bound (``solve_box_qp(method="bnb")``) against SCIP on the paper's non-convex dual QPs.

    The problems are ``dualmpc.policies.instances.paper_dual_qps(k, --nc-n, seed=--seed)`` at each ``--nc-sizes``
    (alpha log-uniform in [1e-4, 1], Sigma in [0.01 I, I], mixed curvatures), the non-convex ones kept. Each is
    solved once by each solver, one at a time (the branch and bound compiled beforehand on another problem; SCIP
    through ``tests/qp/reference.scip_global``, one thread, gap 1e-9, time limit ``--scip-time``). Printed per
    size: the median time, the share proved globally optimal within 1 s, the ratio of SCIP's time to ours where
    both prove optimality (median and smallest), whether our point is ever worse than SCIP's best point and
    whether our lower bound is ever above an optimum SCIP proved (both must be 0).
    """
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root: SCIP's wrapper in tests/
    from tests.qp.reference import scip_global

    from dualmpc.policies.instances import paper_dual_qps
    from dualmpc.qp.box import STATUS_GLOBAL, solve_box_qp

    qps0 = paper_dual_qps(12, 1, seed=args.seed)
    solve_box_qp(qps0.H, qps0.f, qps0.lb, qps0.ub, method="bnb")  # compile (or load) the search
    print(f"\nnon-convex part: branch and bound vs SCIP {_pkg('pyscipopt')} (time limit {args.scip_time:g} s)")
    head = (
        "|  k | problems | ours median s | ours proved <= 1 s | SCIP median s | SCIP proved <= 1 s | SCIP proved | "
        "SCIP / ours (median, min) | ours worse | bound above opt |"
    )
    rows = [head, "|" + "---|" * 10]
    for k in args.nc_sizes:
        qps = paper_dual_qps(k, args.nc_n, seed=args.seed)
        keep = np.flatnonzero(qps.curvature != "convex")
        ours_t, ours_ok, scip_t, scip_ok, ratios = [], [], [], [], []
        worse = above = 0
        for i in keep:
            H, f, lb, ub = qps[i]
            t0 = time.perf_counter()
            sol = solve_box_qp(H, f, lb, ub, method="bnb")
            t_ours = time.perf_counter() - t0
            ref = scip_global(H, f, lb, ub, time_limit=args.scip_time)
            proved = bool(sol.status == STATUS_GLOBAL)
            ours_t.append(t_ours)
            ours_ok.append(proved and t_ours <= 1.0)
            scip_t.append(ref.seconds)
            scip_ok.append(ref.proved_optimal)
            tol = 1e-9 * max(1.0, abs(ref.objective))
            worse += int(float(sol.objective) > ref.objective + tol)
            if ref.proved_optimal:
                above += int(float(sol.lower_bound) > ref.objective + tol)
                if proved:
                    ratios.append(ref.seconds / t_ours)
        n = len(keep)
        sc = np.asarray(scip_ok)
        ratio = f"{np.median(ratios):.0f}x, {np.min(ratios):.1f}x" if ratios else "-"
        rows.append(
            f"| {k:2d} | {n} | {np.median(ours_t):.4f} | {np.mean(ours_ok):.0%} | {np.median(scip_t):.3f} | "
            f"{np.mean(sc & (np.asarray(scip_t) <= 1.0)):.0%} | {np.mean(sc):.0%} | {ratio} | {worse} | {above} |"
        )
        print(rows[-1], flush=True)
    return ["", "Non-convex (paper-derived dual QPs):", "", *rows]


def rows_part(args: argparse.Namespace) -> list[str]:
    """Branch and bound with rows (``solve_qp(..., nonconvex="global")``) against SCIP on constrained dual QPs.

    The problems are ``tests/qp/test_bnb_rows.paper_constrained_qps(N, soft, --rows-n, seed=--rows-seed)`` (``--rows-n`` draws) at each
    ``--rows-N``, hard and soft (the double integrator's dual QP with state bounds on the predicted states; see
    that function), solved once by each solver, one at a time (ours compiled beforehand; SCIP gap 1e-9, time
    limit ``--scip-time``). Printed per set: the feasible problems, how many we prove (status global, gap <= 1e-9)
    and SCIP proves, how many of our points are worse than SCIP's best point by more than 1e-9 relative (plus
    SCIP's row violation times our multipliers), the
    largest ``|u_0 - u_0^SCIP|`` where both prove, and the total times.
    """
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.qp.reference import scip_global
    from tests.qp.test_bnb_rows import paper_constrained_qps

    from dualmpc._codes import STATUS_GLOBAL, STATUS_INFEASIBLE

    solve_qp(*paper_constrained_qps(5, False, 8, seed=args.rows_seed)[0], nonconvex="global")  # compile (or load)
    print(f"\nrows part: branch and bound with rows vs SCIP {_pkg('pyscipopt')} (time limit {args.scip_time:g} s)")
    head = "| N | rows | problems | ours proved | SCIP proved | ours worse | max du0 | ours s | SCIP s |"
    rows = [head, "|" + "---|" * 9]
    for N in args.rows_N:
        for soft in (False, True):
            n = proved = sproved = worse = 0
            du = t_ours = t_scip = 0.0
            for qp in paper_constrained_qps(N, soft, args.rows_n, seed=args.rows_seed):
                t0 = time.perf_counter()
                sol = solve_qp(*qp, nonconvex="global", on_failure="flag")
                t_ours += time.perf_counter() - t0
                if sol.status == STATUS_INFEASIBLE:
                    continue
                ref = scip_global(*qp, time_limit=args.scip_time)
                t_scip += ref.seconds
                n += 1
                ok = bool(sol.status == STATUS_GLOBAL and sol.gap <= 1e-9)
                proved += ok
                sproved += ref.proved_optimal
                # SCIP meets the rows to its feasibility tolerance, so its value can lie below the minimum by about
                # y' (G u - h)_+ (first order, y our rows' multipliers): allowed as well
                viol = np.maximum(qp[4] @ ref.u - qp[5], 0.0)
                allowed = 1e-9 * max(1.0, abs(ref.objective)) + float(np.abs(sol.y) @ viol)
                worse += int(float(sol.objective) > ref.objective + allowed)
                if ok and ref.proved_optimal:
                    du = max(du, abs(float(sol.u[0]) - float(ref.u[0])))
            kind = "soft" if soft else "hard"
            rows.append(
                f"| {N} | {kind} | {n} | {proved} | {sproved} | {worse} | {du:.1e} | {t_ours:.1f} | {t_scip:.1f} |"
            )
            print(rows[-1], flush=True)
    return ["", "Non-convex with rows (constrained paper dual QPs):", "", *rows]


def _size(text: str) -> tuple[int, int]:
    k, _, m = text.partition(":")
    return int(k), int(m)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", choices=("convex", "nonconvex", "rows", "all"), default="convex")
    ap.add_argument("--sizes", type=_size, nargs="+", default=[(12, 24), (40, 120)], help="k:m pairs")
    ap.add_argument("--n", type=int, default=2000, help="problems per size (a quarter for k > 20)")
    ap.add_argument("--repeat", type=int, default=7, help="interleaved repetitions (the median counts)")
    ap.add_argument("--threads", type=int, default=0, help="threads of the batch (0: the usable cores)")
    ap.add_argument("--clarabel-n", type=int, default=200, help="problems Clarabel solves (0: skip it)")
    ap.add_argument("--seed", type=int, default=2025)
    ap.add_argument("--nc-sizes", type=int, nargs="+", default=[10, 20, 30], help="non-convex part: k values")
    ap.add_argument("--nc-n", type=int, default=20, help="non-convex part: paper instances drawn per k")
    ap.add_argument("--scip-time", type=float, default=10.0, help="non-convex part: SCIP's time limit (s)")
    ap.add_argument("--rows-N", type=int, nargs="+", default=[5, 10], help="rows part: horizons")
    ap.add_argument("--rows-n", type=int, default=40, help="rows part: draws per horizon and kind")
    ap.add_argument("--rows-seed", type=int, default=1, help="rows part: the draws' seed")
    ap.add_argument("--quick", action="store_true", help="300 problems, 3 repetitions")
    ap.add_argument("--markdown", action="store_true", help="also print the tables as Markdown")
    args = ap.parse_args()
    if args.quick:
        args.n, args.repeat, args.clarabel_n = 300, 3, min(args.clarabel_n, 50)
    for line in machine_lines(args.threads or _usable_cores()):
        print(line)
    md: list[str] = []
    if args.part in ("convex", "all"):
        md += convex_part(args)
    if args.part in ("nonconvex", "all"):
        md += nonconvex_part(args)
    if args.part in ("rows", "all"):
        md += rows_part(args)
    if args.markdown:
        print()
        print("\n".join(md))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
