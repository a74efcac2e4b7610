"""Branch and bound for non-convex QPs with rows (decision D-GLOBAL-BNB): the variable search ``bnb_rows`` and the
rule that picks it, against brute force over active sets and against SCIP.

* brute force (k <= 4, m <= 6): the global minimum of a QP over a polytope is a KKT point, so it is the best
  feasible stationary point over all active sets of bounds and rows (each an equality-constrained QP); the search
  matches it to 1e-9 and its lower bound is never above it;
* constrained dual QPs of the paper's system (double integrator, state bounds on the predicted states, hard rows
  or soft ones with L1 + L2 slacks) at N = 3, 5 (quick) and 10 (slow): proved, never worse than SCIP where SCIP
  proves optimality, the lower bound at most SCIP's optimum, and ``u_0`` (the applied input) equal to 1e-6 where
  both are proved.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

import dualmpc as dm
from dualmpc import _codes as C
from dualmpc.model.belief import mat
from dualmpc.policies.constraints import MPCConstraints, augmented_qp, constraint_rows
from dualmpc.policies.mpc import _dual_problem
from dualmpc.qp.dense import solve_qp

pytest.importorskip("numba")


def _rows_qps(rng, count, k, m):
    """Indefinite QPs (every eigenvalue negative for half of them) with m random rows that 0 satisfies."""
    out = []
    for i in range(count):
        Q, _ = np.linalg.qr(rng.standard_normal((k, k)))
        lam = rng.uniform(-3.0, 2.0, k)
        if i % 2 == 0:
            lam = -rng.uniform(0.2, 3.0, k)
        H = (Q * lam) @ Q.T
        H = 0.5 * (H + H.T)
        f = rng.standard_normal(k)
        G = rng.standard_normal((m, k))
        h = rng.uniform(0.2, 1.5, m)
        lb, ub = -rng.uniform(0.5, 2.0, k), rng.uniform(0.5, 2.0, k)
        out.append((H, f, lb, ub, G, h))
    return out


def _active_set_minimum(H, f, lb, ub, G, h):
    """The best feasible stationary point over every active set of bounds (at lb, at ub or free) and rows."""
    k, m = f.size, h.size
    best = np.inf
    for bnd in itertools.product((0, 1, 2), repeat=k):
        for rows in itertools.product((False, True), repeat=m):
            A = [np.eye(k)[j] for j in range(k) if bnd[j]]
            b = [lb[j] if bnd[j] == 1 else ub[j] for j in range(k) if bnd[j]]
            A += [G[r] for r in range(m) if rows[r]]
            b += [h[r] for r in range(m) if rows[r]]
            na = len(A)
            if na > k:
                continue
            K = np.zeros((k + na, k + na))
            K[:k, :k] = H
            if na:
                Am = np.array(A)
                K[:k, k:] = Am.T
                K[k:, :k] = Am
            rhs = np.concatenate([-f, np.array(b, dtype=float)])
            if np.linalg.cond(K) > 1e12:
                continue
            u = np.linalg.solve(K, rhs)[:k]
            if np.all(u >= lb - 1e-11) and np.all(u <= ub + 1e-11) and np.all(G @ u <= h + 1e-11):
                best = min(best, float(0.5 * u @ H @ u + f @ u))
    return best


def _bnb_rows(H, f, lb, ub, G, h, node_limit=200_000):
    from dualmpc._numba import bnb as BK
    from dualmpc._numba import bnb_rows as BR

    k = f.size
    u, info, box = np.empty(k), np.empty(BK.N_INFO), np.empty((2, k))
    st = BR.bnb_rows(H, f, lb, ub, np.ascontiguousarray(G), h, 1e-9, node_limit, 1e-12, 1e-10, u, info, box)
    return st, u, info


def test_bnb_rows_equals_the_best_kkt_point_over_active_sets():
    rng = np.random.default_rng(5)
    n = 0
    for k, m in ((2, 3), (3, 4), (3, 6), (4, 5)):
        for H, f, lb, ub, G, h in _rows_qps(rng, 6, k, m):
            ref = _active_set_minimum(H, f, lb, ub, G, h)
            st, u, info = _bnb_rows(H, f, lb, ub, G, h)
            assert st == C.STATUS_GLOBAL
            q = float(0.5 * u @ H @ u + f @ u)
            assert abs(q - ref) <= 1e-9 * max(1.0, abs(ref)), (k, m, q, ref)
            assert info[1] <= ref + 1e-12 * max(1.0, abs(ref))
            assert np.all(G @ u <= h + 1e-9) and np.all(u >= lb) and np.all(u <= ub)
            n += 1
    assert n == 24


def test_solve_qp_with_rows_picks_the_search_by_the_rule():
    """Fully concave k = 4 (four negative eigenvalues, more than BNB_DIRECTIONS_MAX): the variable search, through
    solve_qp, equals brute force; the same bits as calling the rule's function directly."""
    from dualmpc._numba import bnb as BK
    from dualmpc._numba import bnb_rows as BR

    rng = np.random.default_rng(6)
    qps = [qp for qp in _rows_qps(rng, 8, 4, 6) if np.sum(np.linalg.eigvalsh(qp[0]) < 0) > C.BNB_DIRECTIONS_MAX]
    assert len(qps) >= 4
    for H, f, lb, ub, G, h in qps:
        sol = solve_qp(H, f, lb, ub, G, h, nonconvex="global")
        ref = _active_set_minimum(H, f, lb, ub, G, h)
        assert sol.status == C.STATUS_GLOBAL and sol.path == C.PATH_BNB
        assert abs(sol.objective - ref) <= 1e-9 * max(1.0, abs(ref))
        u, info, box = np.empty(4), np.empty(BK.N_INFO), np.empty((2, 4))
        BR.bnb_rows(H, f, lb, ub, G, h, C.BNB_GAP_TOL, C.BNB_NODE_LIMIT, 1e-12, 1e-10, u, info, box)
        u2, info2 = np.empty(4), np.empty(BK.N_INFO)
        BR.bnb_rows_solve(H, f, lb, ub, G, h, C.BNB_GAP_TOL, C.BNB_NODE_LIMIT, 1e-12, 1e-10, u2, info2)
        np.testing.assert_array_equal(u, u2)
        np.testing.assert_array_equal(info, info2)


def paper_constrained_qps(N, soft, draws, seed=1):
    """Constrained dual QPs of the paper's system: the double integrator (dt = 0.1, sigma_w^2 = 5e-4), models drawn
    around the true one with Sigma = s I (s log-uniform in [0.01, 1]; a draw whose A has a spectral radius above
    1.2 is skipped), x_0 inside the state bounds |x1| <= 1, |x2| <= 1.5 (on the predicted states; hard rows, or
    soft ones with slacks), alpha log-uniform in [0.01, 1], |u| <= 10. Returns the (H, f, lb, ub, G, h) of each of
    the ``draws`` draws not skipped (some may be infeasible with hard rows)."""
    sysm = dm.double_integrator(0.1, sigma_w2=5e-4)
    cost = dm.MPCCost(Q=np.diag([10.0, 1.0]), R=[[1.0]], P=np.diag([10.0, 1.0]), N=N, u_min=[-10.0], u_max=[10.0])
    cons = MPCConstraints(x_min=[-1.0, -1.5], x_max=[1.0, 1.5], soft=("x",) if soft else ())
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(draws):
        s = 10 ** rng.uniform(-2, 0)
        Sigma = s * np.eye(6)
        theta = sysm.theta + np.linalg.cholesky(Sigma) @ rng.standard_normal(6)
        Th = mat(theta, 2)
        A, B = Th[:, :2], Th[:, 2:]
        if max(abs(np.linalg.eigvals(A))) > 1.2:
            continue
        x = rng.uniform([-1, -1.5], [1, 1.5])
        alpha = 10 ** rng.uniform(-2, 0)
        prob = _dual_problem(cost, x, A, B, Sigma, alpha=alpha, sigma_w2=sysm.sigma_w2)
        rows = constraint_rows(cons, A, B, x, N)
        out.append(augmented_qp(prob.qp, cost.lb, cost.ub, rows, rows.soft, cons.slack_l1, cons.slack_l2))
    return out


def _check_against_scip(N, soft, draws, seed):
    from tests.qp.reference import scip_global

    proved = 0
    for qp in paper_constrained_qps(N, soft, draws, seed):
        sol = solve_qp(*qp, nonconvex="global", on_failure="flag")
        if sol.status == C.STATUS_INFEASIBLE:
            continue
        assert sol.status in (C.STATUS_OPTIMAL, C.STATUS_GLOBAL), sol.status
        assert sol.gap <= 1e-9
        ref = scip_global(*qp, time_limit=10.0, gap=1e-12)
        scale = max(1.0, abs(ref.objective))
        # never worse than SCIP's best point. SCIP meets the rows to its feasibility tolerance (1e-6), so its value
        # can lie below the true minimum by about y' (G u - h)_+ (first order, y our rows' multipliers)
        G, h = qp[4], qp[5]
        viol = np.maximum(G @ ref.u - h, 0.0)
        allowed = 1e-9 * scale + float(np.abs(sol.y) @ viol)
        assert sol.objective <= ref.objective + allowed
        if ref.proved_optimal:
            assert sol.lower_bound <= ref.objective + allowed
            # the applied input: SCIP's point is feasible to its own tolerance (1e-6 on the rows), so equal to that
            np.testing.assert_allclose(sol.u[0], ref.u[0], atol=1e-5 * max(1.0, abs(ref.u[0])))
        proved += 1
    return proved


@pytest.mark.parametrize(("N", "soft"), [(3, False), (3, True), (5, False), (5, True)])
def test_paper_constrained_dual_qps_quick(N, soft):
    assert _check_against_scip(N, soft, 6, seed=10 + N + soft) >= 1


@pytest.mark.slow
@pytest.mark.parametrize("soft", [False, True])
def test_paper_constrained_dual_qps_n10(soft):
    assert _check_against_scip(10, soft, 3, seed=30 + soft) >= 1


def _best_kkt_point_small_faces(H, f, lb, ub, G, h):
    """As :func:`_active_set_minimum`, enumerating only the active sets of at most k constraints (many rows)."""
    k, m = f.size, h.size
    best = np.inf
    for bnd in itertools.product((0, 1, 2), repeat=k):
        nb = sum(1 for b in bnd if b)
        for size in range(k - nb + 1):
            for rows in itertools.combinations(range(m), size):
                A = [np.eye(k)[j] for j in range(k) if bnd[j]] + [G[r] for r in rows]
                b = [lb[j] if bnd[j] == 1 else ub[j] for j in range(k) if bnd[j]] + [h[r] for r in rows]
                na = len(A)
                K = np.zeros((k + na, k + na))
                K[:k, :k] = H
                if na:
                    K[:k, k:] = np.array(A).T
                    K[k:, :k] = np.array(A)
                if np.linalg.cond(K) > 1e12:
                    continue
                u = np.linalg.solve(K, np.concatenate([-f, np.array(b, dtype=float)]))[:k]
                if np.all(u >= lb - 1e-11) and np.all(u <= ub + 1e-11) and np.all(G @ u <= h + 1e-11):
                    best = min(best, float(0.5 * u @ H @ u + f @ u))
    return best


def test_direction_search_never_takes_a_failed_node_as_incumbent():
    """A constrained dual QP of a study (3 concave directions, 21 rows) on which a node relaxation fails.

    Found on OpenBLAS's Haswell/Zen kernels, whose rounding makes one child's relaxation fail: the direction
    search then stored that child's placeholder point (0, infeasible for the rows) and, popping it with its
    parent's finite bound, took it as the incumbent: status global at objective 0, an infeasible point (only
    the final KKT check caught it). A failed node now keeps its code; the search proves the true minimum.
    """
    from dualmpc._numba import bnb as BK

    d = np.load(Path(__file__).resolve().parents[1] / "data" / "bnb_dir_failed_relaxation.npz")
    H, f, lb, ub, G, h = (d[key] for key in ("H", "f", "lb", "ub", "G", "h"))
    ref = _best_kkt_point_small_faces(H, f, lb, ub, G, h)
    assert np.isfinite(ref) and ref > 600.0  # the origin (objective 0) violates a row by 0.43
    u, info = np.empty(3), np.empty(BK.N_INFO)
    st = BK.bnb_dir(H, f, lb, ub, G, h, 1e-9, 20_000, 1e-12, 1e-10, u, info)
    assert st == C.STATUS_GLOBAL
    assert np.max(G @ u - h) <= 1e-9 and np.all(u >= lb) and np.all(u <= ub)
    q = float(0.5 * u @ H @ u + f @ u)
    assert abs(q - ref) <= 1e-9 * abs(ref), (q, ref)
    assert info[BK.B_LOWER] <= ref + 1e-12 * abs(ref)
    sol = solve_qp(H, f, lb, ub, G, h)
    assert sol.status == C.STATUS_GLOBAL and abs(float(sol.objective) - ref) <= 1e-9 * abs(ref)


def test_the_searches_of_a_batch_give_the_same_bits_on_any_thread_count_and_backend():
    """The non-convex problems of a batch are searched on threads, one problem per task, after one batched
    feasibility solve: neither the thread count nor the convex path's backend changes a bit."""
    qps = paper_constrained_qps(3, False, 16, seed=4)
    H, f, lb, ub, G, h = (np.stack([q[i] for q in qps]) for i in range(6))
    h[0, :2] -= 100.0  # x1 <= 1 - 100 and -x1 <= 1 - 100 at the first step: no feasible point
    runs = [solve_qp(H, f, lb, ub, G, h, on_failure="flag", threads=t, backend=b)
            for t, b in ((1, "numpy"), (2, "numba"), (2, "auto"))]  # fmt: skip
    assert np.sum(runs[0].status == C.STATUS_GLOBAL) >= 6 and runs[0].status[0] == C.STATUS_INFEASIBLE
    for other in runs[1:]:
        for name in ("u", "objective", "status", "lower_bound", "nodes", "kkt", "y", "z_lb", "z_ub", "path"):
            np.testing.assert_array_equal(getattr(other, name), getattr(runs[0], name), err_msg=name)
