"""Benchmark: wall time and peak memory of the paper's study from 10^2 to 10^5 episodes (summary form).

Each size runs in a fresh subprocess (so that peak resident memory is that run's own) with
the paper's system, 100 steps, the 3 applied methods, every shadow solve and the
post-learning evaluation, in the summary form (per-time statistics over episodes, computed
chunk by chunk). The kernels, generic and size-specialised (the default from 10^7 item-steps,
3.3e4 episodes here), are compiled (or loaded from numba's cache) before timing.
Printed per size: wall time of ``run_study``, time per episode, peak RSS of the process.
Linear growth shows as a constant time per episode and a flat peak memory.

    python bench/scale.py                    # 1e2, 1e3, 1e4, 1e5 episodes
    python bench/scale.py --sizes 100 1000   # quick
    python bench/scale.py --system paper_constrained --sizes 100 1000
                                             # a study preset against the paper's study, same sizes: the ratio

With ``--system NAME`` (a study preset of ``dualmpc paper --system``, e.g. the constrained
``paper_constrained``) each size runs the paper's study and the preset's, each in its own subprocess, and
prints the preset's wall time and memory over the paper's (the baseline of the same invocation).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import _cache  # noqa: F401  (numba's cache folder keyed on the compiled sources, inherited by the children)

CHILD = r"""
import json, resource, sys, time
from dualmpc.study.config import paper_config, preset_config
from dualmpc.study.run import run_study
E, T, chunk, system = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
cfg = (paper_config() if system == "paper" else preset_config(system)).replace(episodes=E, steps=T)
for spz in (False, True):  # compile / load the generic and the size-specialised kernels (a study this small
    run_study(paper_config().replace(episodes=2, steps=3), summary=True, specialize=spz, backend="numba")  # is numpy's)
if system != "paper":  # the preset's own paths (a constrained study: numpy with the compiled QP solvers)
    run_study(cfg.replace(episodes=2, steps=3), summary=True)
t0 = time.perf_counter()
ds = run_study(cfg, summary=True, chunk_episodes=chunk)
wall = time.perf_counter() - t0
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"episodes": E, "wall_s": wall, "peak_rss_bytes": rss,
                  "J_dual_mean": float(ds["ep_J_final"].sel({"method": "dual"}).mean())}))
"""


def _run(E: int, steps: int, chunk: int, system: str) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(E), str(steps), str(chunk), system],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10_000, 100_000])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--chunk", type=int, default=4096, help="episodes per chunk")
    ap.add_argument("--system", default=None, help="a study preset to time against the paper's study")
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores; threads: {os.environ.get('DUALMPC_THREADS', 'all cores')}")
    if args.system is None:
        print(f"{'episodes':>9} {'wall [s]':>9} {'us/episode':>11} {'peak RSS [MiB]':>15}")
    else:
        print(
            f"{'episodes':>9} {'paper [s]':>10} {args.system + ' [s]':>24} {'ratio':>8} {'RSS [MiB]':>10} {'ratio':>6}"
        )
    for E in args.sizes:
        r = _run(E, args.steps, args.chunk, "paper")
        if args.system is None:
            print(
                f"{E:>9} {r['wall_s']:>9.2f} {1e6 * r['wall_s'] / E:>11.1f} {r['peak_rss_bytes'] / 2**20:>15.0f}",
                flush=True,
            )
            continue
        q = _run(E, args.steps, args.chunk, args.system)
        print(
            f"{E:>9} {r['wall_s']:>10.2f} {q['wall_s']:>24.2f} {q['wall_s'] / r['wall_s']:>8.1f} "
            f"{q['peak_rss_bytes'] / 2**20:>10.0f} {q['peak_rss_bytes'] / r['peak_rss_bytes']:>6.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
