"""Benchmark: the paper's whole study (learning + post-learning, every metric), dualmpc vs cvxpy+OSQP.

Runs the plain cvxpy+OSQP implementation (``bench/baseline_cvxpy.py``: one cvxpy problem per
MPC solve, tight tolerances) and ``dualmpc.study.run.run_study`` on the same configuration and
seed in the same process, and prints both wall times, their ratio, and the largest
``|u difference|`` along the trajectories on the steps where both solved convex QPs (on the
non-convex steps the baseline calls our exact solver, so agreement there is not a check).

    python bench/paper.py                      # the paper's study: E = 20, T = 100 (about 5 min)
    python bench/paper.py --episodes 2 --steps 20
    python bench/paper.py --no-baseline        # dualmpc's side only (seconds; cvxpy need not be installed)
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import time
from pathlib import Path

import numpy as np

import _cache  # noqa: F401  (numba's cache folder keyed on the compiled sources, before numba is imported)


def _load_baseline():
    path = Path(__file__).with_name("baseline_cvxpy.py")
    spec = importlib.util.spec_from_file_location("baseline_cvxpy", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=5, help="repeats of the dualmpc run (best is reported)")
    ap.add_argument("--no-baseline", action="store_true", help="time dualmpc only (skip the cvxpy+OSQP baseline)")
    args = ap.parse_args()

    import dualmpc
    from dualmpc.study.config import paper_config
    from dualmpc.study.run import run_study

    print(f"machine: {os.cpu_count()} cores, {platform.machine()}, python {platform.python_version()}, "
          f"dualmpc {dualmpc.__version__}")  # fmt: skip
    cfg = paper_config().replace(episodes=args.episodes, steps=args.steps, seed=args.seed)
    results = {}
    for backend in ("numba", "numpy", "auto"):
        run_study(cfg.replace(episodes=1, steps=2), backend=backend)  # compile / load the kernels before timing
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            ds = run_study(cfg, backend=backend)
            times.append(time.perf_counter() - t0)
        results[backend] = (min(times), ds)
        print(f"dualmpc run_study(backend={backend!r}) [ran on {ds.attrs['backend']}]: {min(times):.4f} s "
              f"(best of {args.repeats}; all: {', '.join(f'{t:.4f}' for t in times)})")  # fmt: skip
    ratio = results["numpy"][0] / results["numba"][0]
    print(f"ratio numpy path / compiled kernels, same process: {ratio:.1f}x")
    if args.no_baseline:
        return
    ds = results["numba"][1]  # compared with the baseline below
    base = _load_baseline()
    t0 = time.perf_counter()
    ref = base.run_baseline(episodes=args.episodes, steps=args.steps, seed=args.seed)
    t_base = time.perf_counter() - t0
    print(
        f"cvxpy+OSQP baseline: {t_base:.2f} s ({ref['n_nonconvex_steps']} non-convex dual steps sent to our exact solver)"
    )
    for backend, (t, _) in results.items():
        print(f"ratio baseline / dualmpc (backend={backend!r}): {t_base / t:.0f}x")

    T = args.steps
    convex = ~ref["exact_dual"]  # (M, E, T): steps whose dual QPs the baseline solved with cvxpy
    for name in ("u", "u_ce", "u_dual", "u_dual_eps", "u_oracle"):
        ours = ds[name].values[:, :, :T]
        d = np.abs(ours - ref[name])[..., 0]
        print(f"max |{name} difference|: convex steps {d[convex].max():.2e}, all steps {d.max():.2e}")
    for name in ("J_reg", "E_par", "tr_Sigma"):
        a = ds[name].values[:, :, : ref[name].shape[-1]]
        print(f"max |{name} difference| (relative): {np.nanmax(np.abs(a - ref[name]) / (1 + np.abs(ref[name]))):.2e}")


if __name__ == "__main__":
    main()
