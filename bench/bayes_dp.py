"""Benchmark: the Bayes-optimal DP of the scalar unknown-gain problem (``dualmpc.model.bayes``) on the preset.

Solves the preset of ``docs/bayes.md`` (integrator ``a = 1``, gain prior ``N(0.5, 0.5)``, ``sigma_w2 = 0.25``,
``q = r = q_T = 1``, ``u`` in ``[-2, 2]``, ``T = 20``, ``x0 = 1``) on the refinement sequence of grids, and prints
each grid's sweep time, ``V_0`` and the first input at the prior, the change of ``V_0`` from the previous grid,
and the time against the coarsest grid's, measured in the same process, beside the ratio of the work (grid
nodes x quadrature nodes) the two do.

    python bench/bayes_dp.py                 # the four grids (the last is the recommended one)
    python bench/bayes_dp.py --threads 1
"""

from __future__ import annotations

import argparse
import os
import platform

import _cache  # noqa: F401  (numba's cache folder keyed on the compiled sources, before numba is imported)

GRIDS = [(9, 11, 4, 6), (13, 21, 6, 8), (17, 41, 9, 12), (21, 61, 11, 14)]
"""(n_x, n_mu, n_s2, n_quad), coarse to fine; the last is the recommended grid."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--coarse-only", action="store_true", help="the first two grids only (seconds)")
    args = ap.parse_args()

    import dualmpc
    from dualmpc.model.bayes import DPGrid, ScalarGainProblem, cautious_input, ce_input, refinement_study

    problem = ScalarGainProblem(a=1.0, sigma_w2=0.25, q=1.0, r=1.0, q_T=1.0, u_min=-2.0, u_max=2.0, T=20)
    x0, mu0, s2_0 = 1.0, 0.5, 0.5

    def grid(n_x: int, n_mu: int, n_s2: int, n_quad: int) -> DPGrid:
        return DPGrid(x_max=5.0, n_x=n_x, mu_min=-2.0, mu_max=3.0, n_mu=n_mu, s2_min=1e-3, s2_max=0.5,
                      n_s2=n_s2, n_u=41, n_quad=n_quad, u_tol=1e-6)  # fmt: skip

    print(f"machine: {os.cpu_count()} cores, {platform.machine()}, python {platform.python_version()}, "
          f"dualmpc {dualmpc.__version__}, threads {args.threads or 'default'}")  # fmt: skip
    refinement_study(problem, [grid(5, 5, 2, 2)], x0, mu0, s2_0, threads=args.threads)  # compile / load kernels
    sizes = GRIDS[:2] if args.coarse_only else GRIDS
    study = refinement_study(problem, [grid(*s) for s in sizes], x0, mu0, s2_0, threads=args.threads)
    print(f"u_CE(x0) = {float(ce_input(problem, 0, x0, mu0)):.4f}, "
          f"u_cautious(x0) = {float(cautious_input(problem, 0, x0, mu0, s2_0)):.4f}")  # fmt: skip
    work0 = sizes[0][0] * sizes[0][1] * sizes[0][2] * sizes[0][3]
    print("n_x n_mu n_s2 n_quad |  sweep s |        V_0 |     u_0 | |dV_0|  | time / coarse | work / coarse")
    for i, s in enumerate(sizes):
        d = "" if i == 0 else f"{study.differences[i - 1]:.4f}"
        work = s[0] * s[1] * s[2] * s[3]
        print(f"{s[0]:3d} {s[1]:4d} {s[2]:4d} {s[3]:6d} | {study.seconds[i]:8.2f} | {study.V0[i]:10.5f} | "
              f"{study.u0[i]:7.4f} | {d:7s} | {study.seconds[i] / study.seconds[0]:13.1f} | {work / work0:13.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
