"""Independent global references for non-convex box QPs (a test helper module, not a test file).

* :func:`scip_global`: ``min 1/2 u'Hu + f'u``, ``lb <= u <= ub`` (and optionally ``G u <= h``) solved to
  global optimality by SCIP's spatial branch-and-bound through PySCIPOpt, a solver that shares no code
  with :mod:`dualmpc.qp.box` and its exact face enumeration;
* :func:`enumerate_box`: the brute-force reference, :func:`dualmpc.qp.box.solve_box_qp` with
  ``method="enumerate"`` (``3^k`` faces: valid up to ``k = 12``, 16 with patience).

SCIP solves an equivalent, better scaled problem: each bounded variable is mapped to ``[-1, 1]``
(``u = c + r y``), the objective is divided by the largest coefficient of the mapped problem, and
minimised through an epigraph variable ``t >= 1/2 y'H_y y + g'y`` (a nonlinear constraint; SCIP has no
quadratic objective). The objective returned is recomputed in float64 from ``u``; the dual bound is
SCIP's, mapped back.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pyscipopt
from numpy.typing import ArrayLike, NDArray

from dualmpc.qp.box import solve_box_qp

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ScipResult:
    """What :func:`scip_global` found.

    ``status`` is SCIP's (``"optimal"``, ``"timelimit"``, ``"gaplimit"``, ``"infeasible"``, ...);
    ``objective`` is ``1/2 u'Hu + f'u`` at ``u`` (NaN and ``u = None`` without a solution);
    ``dual_bound`` SCIP's proven lower bound on the optimum; ``seconds`` the wall time of the solve;
    ``proved_optimal`` is true only when SCIP's status is ``"optimal"``.
    """

    status: str
    objective: float
    dual_bound: float
    u: F64 | None
    seconds: float
    proved_optimal: bool

    @property
    def gap(self) -> float:
        """Relative gap ``(objective - dual_bound) / max(1, |objective|)`` (inf without a solution)."""
        if self.u is None or not np.isfinite(self.dual_bound):
            return float("inf")
        return float((self.objective - self.dual_bound) / max(1.0, abs(self.objective)))


def box_objective(H: ArrayLike, f: ArrayLike, u: ArrayLike) -> float:
    """``1/2 u'Hu + f'u`` in float64."""
    Ha, fa, ua = (np.asarray(a, dtype=np.float64) for a in (H, f, u))
    return float(0.5 * ua @ Ha @ ua + fa @ ua)


def scip_global(
    H: ArrayLike,
    f: ArrayLike,
    lb: ArrayLike,
    ub: ArrayLike,
    G: ArrayLike | None = None,
    h: ArrayLike | None = None,
    *,
    time_limit: float = 60.0,
    gap: float = 1e-9,
    feastol: float = 1e-8,
    seed: int = 0,
) -> ScipResult:
    """Global minimum of ``1/2 u'Hu + f'u`` over ``lb <= u <= ub`` (and ``G u <= h``) by SCIP, one problem.

    SCIP setup: ``limits/time = time_limit``, ``limits/gap = limits/absgap = gap`` (relative and
    absolute, the latter in the scaled objective), ``numerics/feastol = feastol`` (the epigraph
    constraint's violation, in the scaled objective), ``randomization/randomseedshift = seed`` with the
    permutation and LP seeds 0, one thread (``parallel/maxnthreads = lp/threads = 1``), no output.
    ``H`` need not be definite; infinite bounds are passed to SCIP as they are (a non-convex problem
    may then be unbounded).
    """
    Ha = np.asarray(H, dtype=np.float64)
    fa = np.asarray(f, dtype=np.float64)
    k = fa.shape[-1]
    lba = np.broadcast_to(np.asarray(lb, dtype=np.float64), (k,))
    uba = np.broadcast_to(np.asarray(ub, dtype=np.float64), (k,))
    Ha = 0.5 * (Ha + Ha.T)
    bounded = np.isfinite(lba) & np.isfinite(uba) & (uba > lba)
    center = np.where(bounded, 0.5 * (lba + uba), 0.0)
    radius = np.where(bounded, 0.5 * (uba - lba), 1.0)
    ylb = np.where(bounded, -1.0, lba)
    yub = np.where(bounded, 1.0, uba)
    Hy = radius[:, None] * Ha * radius[None, :]
    gy = radius * (Ha @ center + fa)
    const = 0.5 * center @ Ha @ center + fa @ center
    scale = max(float(np.max(np.abs(Hy), initial=0.0)), float(np.max(np.abs(gy), initial=0.0)))
    scale = scale if scale > 0.0 else 1.0
    Hs, gs = Hy / scale, gy / scale

    model = pyscipopt.Model("box_qp")
    model.hideOutput()
    model.setParam("limits/time", float(time_limit))
    model.setParam("limits/gap", float(gap))
    model.setParam("limits/absgap", float(gap))
    model.setParam("numerics/feastol", float(feastol))
    model.setParam("randomization/randomseedshift", int(seed))
    model.setParam("randomization/permutationseed", 0)
    model.setParam("randomization/lpseed", 0)
    model.setParam("parallel/maxnthreads", 1)
    model.setParam("lp/threads", 1)
    inf = model.infinity()
    y = [
        model.addVar(
            name=f"y{i}",
            lb=None if not np.isfinite(ylb[i]) else float(ylb[i]),
            ub=None if not np.isfinite(yub[i]) else float(yub[i]),
        )
        for i in range(k)
    ]
    t = model.addVar(name="t", lb=None, ub=None)
    terms = [0.5 * float(Hs[i, i]) * y[i] * y[i] for i in range(k) if Hs[i, i] != 0.0]
    terms += [float(Hs[i, j]) * y[i] * y[j] for i in range(k) for j in range(i + 1, k) if Hs[i, j] != 0.0]
    terms += [float(gs[i]) * y[i] for i in range(k) if gs[i] != 0.0]
    model.addCons(pyscipopt.quicksum(terms) - t <= 0.0, name="epigraph")
    if G is not None:
        Ga = np.atleast_2d(np.asarray(G, dtype=np.float64))
        ha = np.atleast_1d(np.asarray(h, dtype=np.float64))
        Gy = Ga * radius[None, :]
        hy = ha - Ga @ center
        for r in range(Ga.shape[0]):
            model.addCons(
                pyscipopt.quicksum(float(Gy[r, i]) * y[i] for i in range(k) if Gy[r, i] != 0.0) <= float(hy[r]),
                name=f"g{r}",
            )
    model.setObjective(t, "minimize")
    start = time.perf_counter()
    model.optimize()
    seconds = time.perf_counter() - start
    status = str(model.getStatus())
    db = float(model.getDualbound())
    dual_bound = scale * db + const if abs(db) < inf else (-np.inf if db < 0 else np.inf)
    u: F64 | None = None
    objective = float("nan")
    if model.getNSols() > 0:
        sol = model.getBestSol()
        yv = np.array([model.getSolVal(sol, var) for var in y])
        u = np.clip(center + radius * yv, lba, uba)
        objective = box_objective(Ha, fa, u)
    return ScipResult(
        status=status,
        objective=objective,
        dual_bound=float(dual_bound),
        u=u,
        seconds=seconds,
        proved_optimal=status == "optimal",
    )


def enumerate_box(H: ArrayLike, f: ArrayLike, lb: ArrayLike, ub: ArrayLike) -> tuple[F64, float]:
    """``(u, objective)``: the exact global minimiser by face enumeration (k <= 16; slow above 12)."""
    fa = np.asarray(f, dtype=np.float64)
    k = fa.shape[-1]
    sol = solve_box_qp(H, f, lb, ub, method="enumerate", max_enum_size=max(12, k), backend="numpy", on_failure="raise")
    return np.asarray(sol.u, dtype=np.float64), float(sol.objective)
