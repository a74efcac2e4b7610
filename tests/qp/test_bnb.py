"""Branch and bound for non-convex box QPs (decision D-GLOBAL-BNB), against brute force and SCIP.

* up to k = 10: face enumeration (every face's stationary point: the exact global minimum) gives the same minimum
  to 1e-9, and the proved lower bound is never above it;
* up to k = 30, on QPs of the paper's dual MPC (``policies.instances.paper_dual_qps``: alpha in [1e-4, 1], Sigma
  in [0.01 I, I], mixed curvatures): never worse than SCIP where SCIP proves optimality, and the lower bound is
  at most SCIP's optimum; where SCIP stops at its time limit, never worse than SCIP's best point;
* the node limit: status gap, both bounds valid (checked against enumeration);
* both searches (variables: ``bnb_box``; concave directions: ``bnb_dir``) are exercised, the choice is checked.
"""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc import _codes as C
from dualmpc.policies.instances import paper_dual_qps
from dualmpc.qp.dense import solve_qp
from tests.helpers import indefinite_box_qps

pytest.importorskip("numba")


def _rel(a, b):
    return (np.asarray(a) - np.asarray(b)) / np.maximum(1.0, np.abs(np.asarray(b)))


def _few_directions(rng, nb, k, max_neg=3):
    """QPs with 1..max_neg negative eigenvalues and a positive diagonal (the concave-direction search), or not."""
    H = np.empty((nb, k, k))
    for i in range(nb):
        while True:
            Q, _ = np.linalg.qr(rng.standard_normal((k, k)))
            lam = rng.uniform(0.5, 3.0, k)
            neg = int(rng.integers(1, min(max_neg, k) + 1))
            lam[:neg] = -rng.uniform(0.1, 3.0, neg)
            Hi = (Q * lam) @ Q.T
            Hi = 0.5 * (Hi + Hi.T)
            if k == 1 or np.all(np.diag(Hi) > 0) or i % 2:
                break
        H[i] = Hi
    f = 2.0 * rng.standard_normal((nb, k))
    return H, f, -rng.uniform(0.5, 2.0, (nb, k)), rng.uniform(0.5, 2.0, (nb, k))


def _problem_sets(seed, count_per_k, ks):
    rng = np.random.default_rng(seed)
    for k in ks:
        yield f"indefinite k={k}", indefinite_box_qps(rng, count_per_k, k)
        yield f"few directions k={k}", _few_directions(rng, count_per_k, k)
        if k >= 2:
            qps = paper_dual_qps(k, count_per_k, seed=seed + k)
            yield f"paper k={k}", (qps.H, qps.f, qps.lb, qps.ub)


def _check_against_enumeration(H, f, lb, ub, backend, ref_backend="numpy"):
    lam = np.linalg.eigvalsh(H)[:, 0]
    keep = lam < 0.0
    H, f, lb, ub = H[keep], f[keep], lb[keep], ub[keep]
    if not len(f):
        return 0
    sol = dm.solve_box_qp(H, f, lb, ub, method="bnb", backend=backend)
    ref = dm.solve_box_qp(H, f, lb, ub, method="enumerate", backend=ref_backend)
    assert np.all(sol.path == C.PATH_BNB)
    assert np.all(sol.status == C.STATUS_GLOBAL), sol.status
    assert np.all(sol.kkt <= 1e-10)
    np.testing.assert_array_less(np.abs(_rel(sol.objective, ref.objective)), 1e-9)
    # the certificate: lower <= the true minimum <= objective, and a gap of at most 1e-9
    assert np.all(sol.lower_bound <= ref.objective + 1e-12 * np.maximum(1, np.abs(ref.objective)))
    assert np.all(sol.lower_bound <= sol.objective) and np.all(sol.gap <= 1e-9)
    return len(f)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_branch_and_bound_equals_enumeration_quick(backend):
    n = sum(_check_against_enumeration(*qp, backend) for _, qp in _problem_sets(11, 12, (1, 2, 4, 6, 8)))
    assert n >= 100


@pytest.mark.slow
def test_branch_and_bound_equals_enumeration_up_to_k10():
    # fewer problems where the enumeration's 3^k faces cost most
    n = 0
    for k, count in ((1, 60), (2, 60), (3, 60), (4, 60), (5, 60), (6, 60), (7, 30), (8, 30), (9, 15), (10, 15)):
        # the compiled enumeration (held to the numpy one by tests/_numba/test_kernels.py): ten times faster
        n += sum(_check_against_enumeration(*qp, "numba", "numba") for _, qp in _problem_sets(12 + k, count, (k,)))
    assert n >= 1000


def test_both_searches_are_used_and_chosen_by_the_rule():
    from dualmpc._numba import bnb as BK

    rng = np.random.default_rng(3)
    H, f, lb, ub = _few_directions(rng, 6, 6)
    info = np.empty(BK.N_INFO)
    for i in range(6):
        u = np.empty(6)
        neg = int(np.sum(np.linalg.eigvalsh(H[i]) < 0))
        direct = neg <= C.BNB_DIRECTIONS_MAX and np.all(np.diag(H[i]) >= 0)
        st = BK.bnb_solve(H[i], f[i], lb[i], ub[i], 1e-9, 10**5, 1e-12, 1e-10, u, info)
        u2 = np.empty(6)
        info2 = np.empty(BK.N_INFO)
        if direct:
            BK.bnb_dir(H[i], f[i], lb[i], ub[i], np.zeros((0, 6)), np.zeros(0), 1e-9, 10**5, 1e-12, 1e-10, u2, info2)
        else:
            BK.bnb_box(H[i], f[i], lb[i], ub[i], 1e-9, 10**5, 1e-12, 1e-10, u2, info2)
        assert st == C.STATUS_GLOBAL
        np.testing.assert_array_equal(u, u2)
        np.testing.assert_array_equal(info, info2)
    # the set holds both kinds
    kinds = {bool(np.sum(np.linalg.eigvalsh(Hi) < 0) <= C.BNB_DIRECTIONS_MAX and np.all(np.diag(Hi) >= 0)) for Hi in H}
    assert kinds == {True, False}


def test_a_study_problem_that_needs_the_direction_search():
    """One negative eigenvalue, no negative diagonal entry (a dual QP of an N = 20 study): branching on the
    variables alone took 200,000 nodes and left a 4% gap; the direction search proves it in a few nodes."""
    rng = np.random.default_rng(20)
    k = 20
    Q, _ = np.linalg.qr(rng.standard_normal((k, k)))
    lam = np.concatenate([[-0.32], rng.uniform(1.2, 4.7, k - 1)])
    H = (Q * lam) @ Q.T
    H = 0.5 * (H + H.T)
    assert np.all(np.diag(H) > 0)
    f = rng.standard_normal(k)
    sol = dm.solve_box_qp(H, f, -10 * np.ones(k), 10 * np.ones(k))
    assert sol.status == C.STATUS_GLOBAL and sol.path == C.PATH_BNB and sol.nodes < 200
    from tests.qp.reference import scip_global

    ref = scip_global(H, f, -10 * np.ones(k), 10 * np.ones(k), time_limit=5.0)
    assert _rel(sol.objective, ref.objective) <= 1e-9  # never worse than SCIP's best point
    if ref.proved_optimal:
        assert sol.lower_bound <= ref.objective + 1e-9 * max(1.0, abs(ref.objective))


def test_node_limit_returns_the_best_point_with_valid_bounds():
    rng = np.random.default_rng(8)
    H, f, lb, ub = indefinite_box_qps(rng, 40, 10)
    ref = dm.solve_box_qp(H, f, lb, ub, method="enumerate", backend="numpy")
    sol = dm.solve_box_qp(H, f, lb, ub, method="bnb", node_limit=2)
    gap = sol.status == C.STATUS_GAP
    assert gap.sum() >= 5  # some problems need more than two nodes
    assert np.all(np.isin(sol.status, (C.STATUS_GLOBAL, C.STATUS_GAP)))
    assert np.all(sol.nodes <= 2)
    tol = 1e-12 * np.maximum(1, np.abs(ref.objective))
    assert np.all(sol.lower_bound <= ref.objective + tol) and np.all(ref.objective <= sol.objective + tol)
    assert np.all(sol.gap[gap] > 1e-9) and np.all(sol.kkt <= 1e-10)
    with pytest.raises(dm.OutOfRangeError, match="node_limit"):
        dm.solve_box_qp(H, f, lb, ub, node_limit=0)
    for method in ("bnb", "enumerate"):  # asking for a non-convex solve and for a raise on one: refused
        with pytest.raises(dm.OutOfRangeError, match=f"nonconvex, method: .*method='{method}'"):
            dm.solve_box_qp(H, f, lb, ub, method=method, nonconvex="raise")


def test_node_limit_on_a_problem_of_many_concave_directions_is_a_certified_gap():
    """A paper QP at k = 30 with 28 negative eigenvalues, not proved within 200,000 nodes: at a node limit its
    incumbent is a KKT point (the face polish steps along negative curvature to the box) and the status is gap
    with a finite lower bound, not failed."""
    qps = paper_dual_qps(30, 16, seed=2056)
    i = 14
    H, f, lb, ub = qps.H[i], qps.f[i], qps.lb[i], qps.ub[i]
    assert np.sum(np.linalg.eigvalsh(H) < 0) > 3  # the variable search (no direction search) decides
    for backend in ("numpy", "numba"):
        sol = dm.solve_box_qp(H, f, lb, ub, node_limit=300, backend=backend)
        assert sol.status == C.STATUS_GAP and sol.path == C.PATH_BNB
        assert sol.kkt <= 1e-10
        assert np.isfinite(sol.lower_bound) and sol.lower_bound < sol.objective
        assert np.all((lb <= sol.u) & (sol.u <= ub))
        assert sol.objective == pytest.approx(0.5 * sol.u @ H @ sol.u + f @ sol.u, rel=1e-13)


def test_workspace_runs_the_same_search():
    rng = np.random.default_rng(9)
    H, f, lb, ub = indefinite_box_qps(rng, 8, 14)
    batch = dm.solve_box_qp(H, f, lb, ub, backend="numba")
    ws = dm.BoxQPWorkspace(14)
    u = np.empty(14)
    for i in range(8):
        ws.solve(H[i], f[i], lb[i], ub[i], out=u)
        np.testing.assert_array_equal(u, batch.u[i])
        assert ws.path == C.PATH_BNB and ws.status == batch.status[i] and ws.nodes == batch.nodes[i]
        assert ws.lower_bound == batch.lower_bound[i]
    with pytest.raises(dm.NonConvexError, match="finite bounds"):
        ws.solve(H[0], f[0], np.full(14, -np.inf), ub[0], out=u)


def _scip_cases(k, count, seed):
    from tests.qp.reference import scip_global

    qps = paper_dual_qps(k, count, seed=seed)
    nonconvex = np.flatnonzero(qps.curvature != "convex")
    # 20,000 nodes: at k = 30 one indefinite problem of this set (28 small negative eigenvalues) is not proved
    # within 200,000 nodes either, nor by SCIP within its limit; its point must still be no worse than SCIP's
    sol = dm.solve_box_qp(
        qps.H[nonconvex], qps.f[nonconvex], qps.lb[nonconvex], qps.ub[nonconvex], method="bnb", node_limit=20_000
    )
    proved = 0
    for j, i in enumerate(nonconvex):
        ref = scip_global(qps.H[i], qps.f[i], qps.lb[i], qps.ub[i], time_limit=5.0)
        tol = 1e-9 * max(1.0, abs(ref.objective))
        # never worse than SCIP's best point, proved or not
        assert sol.objective[j] <= ref.objective + tol, (k, i, sol.objective[j], ref.objective)
        if ref.proved_optimal:
            proved += 1
            assert sol.lower_bound[j] <= ref.objective + tol
            if sol.status[j] == C.STATUS_GLOBAL:
                # SCIP's point sits within its feasibility tolerance of the bounds, so its value can be a few 1e-9
                # above the optimum: ours between SCIP's proved bound and its value
                assert ref.dual_bound - tol <= sol.objective[j] <= ref.objective + tol
    return len(nonconvex), proved


def test_never_worse_than_scip_quick():
    n, proved = _scip_cases(14, 6, seed=101)
    assert n >= 3 and proved >= 1


@pytest.mark.slow
@pytest.mark.parametrize("k", [10, 20, 30])
def test_never_worse_than_scip_on_the_paper_set(k):
    n, proved = _scip_cases(k, 16, seed=2026 + k)
    assert n >= 6 and proved >= 3


# ----------------------------------------------------------------------------------------------------------------------
# solve_qp: non-convex problems with general inequalities


def _nonconvex_with_rows(rng, n):
    out = []
    while len(out) < n:
        k = int(rng.integers(2, 9))
        m = int(rng.integers(1, 2 * k))
        M = rng.standard_normal((k, k))
        H = 0.5 * (M + M.T) + rng.uniform(-1.0, 1.0) * np.eye(k)
        if np.linalg.eigvalsh(H)[0] >= 0:
            continue
        G = rng.standard_normal((m, k))
        Gn = G / np.linalg.norm(G, axis=1, keepdims=True)
        if m > 1 and np.max(np.abs(Gn @ Gn.T - np.eye(m))) > 0.999:
            continue  # nearly parallel rows: a slab too thin for the relaxations' solver (see D-GLOBAL-BNB)
        out.append(
            (
                H,
                rng.standard_normal(k),
                -rng.uniform(0.5, 2.0, k),
                rng.uniform(0.5, 2.0, k),
                G,
                rng.uniform(0.1, 1.0, m),
            )
        )
    return out


@pytest.mark.parametrize("count", [12, pytest.param(60, marks=pytest.mark.slow)])
def test_solve_qp_nonconvex_with_rows_matches_scip(count):
    from tests.qp.reference import scip_global

    for H, f, lb, ub, G, h in _nonconvex_with_rows(np.random.default_rng(31 + count), count):
        sol = solve_qp(H, f, lb, ub, G, h)
        assert sol.status == C.STATUS_GLOBAL and sol.path == C.PATH_BNB and sol.kkt <= 1e-10
        u = sol.u
        assert np.all(G @ u <= h + 1e-12) and np.all(lb <= u) and np.all(u <= ub)  # our point is feasible
        assert sol.lower_bound <= sol.objective and sol.gap <= 1e-9
        ref = scip_global(H, f, lb, ub, G, h, time_limit=20.0)
        assert ref.proved_optimal
        # SCIP's point may violate a row by its feasibility tolerance (1e-8), which lowers its objective by a few
        # 1e-8: agreement to 1e-7, and our proved bound at most that far above SCIP's value
        scale = max(1.0, abs(ref.objective))
        assert abs(sol.objective - ref.objective) <= 1e-7 * scale
        assert sol.lower_bound <= ref.objective + 1e-7 * scale


def test_solve_qp_nonconvex_box_only_is_the_box_solvers_search():
    rng = np.random.default_rng(41)
    H, f, lb, ub = indefinite_box_qps(rng, 10, 14)
    box = dm.solve_box_qp(H, f, lb, ub)
    gen = solve_qp(H, f, lb, ub)
    np.testing.assert_array_equal(gen.u, box.u)
    np.testing.assert_allclose(gen.lower_bound, box.lower_bound, rtol=1e-14)
    np.testing.assert_array_equal(gen.nodes, box.nodes)
    assert np.all(gen.path == C.PATH_BNB) and np.all(gen.kkt <= 1e-10)


def test_solve_qp_nonconvex_infeasible_has_a_checked_certificate_and_the_options_are_enforced():
    H = -np.eye(3)
    f = np.zeros(3)
    lb, ub = -np.ones(3), np.ones(3)
    G = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    h = np.array([0.1, -0.5])  # u_0 <= 0.1 and u_0 >= 0.5
    sol = solve_qp(H, f, lb, ub, G, h)
    assert sol.status == C.STATUS_INFEASIBLE and np.all(np.isnan(sol.u))
    y, zl, zu = sol.farkas_y, sol.farkas_zl, sol.farkas_zu
    assert np.all(y >= 0) and np.all(zl >= 0) and np.all(zu >= 0)
    np.testing.assert_allclose(G.T @ y - zl + zu, 0.0, atol=1e-12)
    assert h @ y - lb @ zl + ub @ zu < -1e-6
    with pytest.raises(dm.NonConvexError, match="lambda_min"):
        solve_qp(H, f, lb, ub, G, np.array([0.5, 0.5]), nonconvex="raise")
    with pytest.raises(dm.NonConvexError, match=r"lb, ub: expected finite bounds"):
        solve_qp(H, f, np.full(3, -np.inf), ub, G, np.array([0.5, 0.5]))


def test_an_ill_conditioned_convex_problem_is_solved_without_nodes():
    """A CE QP of the paper's study at N = 20 with nonconvex = 'clip' (tests/data; an unstable model estimate):
    positive semidefinite, max|H| = 2.2e12 and lambda_min = 2.0, so it fails the convexity threshold
    pd_tol * max|H|. The search solves it on the convex path without the threshold (a minimiser global by
    convexity, no nodes) instead of branching on its nearly flat directions (200,000 nodes and 157 s before)."""
    from pathlib import Path

    d = np.load(Path(__file__).resolve().parents[1] / "data" / "ill_conditioned_ce_qp_n20.npz")
    H, f, lb, ub = d["H"], d["f"], d["lb"], d["ub"]
    lam = np.linalg.eigvalsh(H)
    assert 0 < lam[0] < 1e-12 * np.max(np.abs(lam))  # convex, and fails the threshold
    for backend in ("numpy", "numba"):
        sol = dm.solve_box_qp(H, f, lb, ub, backend=backend)
        assert sol.path == C.PATH_BNB and sol.status == C.STATUS_GLOBAL and sol.nodes == 0 and sol.kkt <= 1e-10
        ref = dm.solve_box_qp(H, f, lb, ub, pd_tol=0.0, backend="numpy")  # the convex path, no threshold
        # at a condition number of 1e12 the minimiser is determined to about 1e-4 only; the minimum to rounding
        assert ref.kkt <= 1e-10 and abs(_rel(sol.objective, ref.objective)) <= 1e-12


def test_solve_qp_mixed_batch_routes_only_the_nonconvex_problems_on_both_backends():
    """The convex kernel's own convexity test picks the problems for branch and bound (no second test in Python)."""
    rng = np.random.default_rng(3)
    nb, k, m = 40, 5, 4
    M = rng.standard_normal((nb, k, k))
    shift = np.where(np.arange(nb) % 3 == 0, -0.5, 4.0)[:, None, None]
    H = 0.5 * (M + np.swapaxes(M, 1, 2)) + shift * np.eye(k)
    f, G = rng.standard_normal((nb, k)), rng.standard_normal((nb, m, k))
    lb, ub, h = -np.ones((nb, k)), np.ones((nb, k)), rng.uniform(0.1, 1.0, (nb, m))
    nonconvex = np.linalg.eigvalsh(H)[:, 0] <= 0
    assert 0 < nonconvex.sum() < nb
    a = solve_qp(H, f, lb, ub, G, h, backend="numba")
    b = solve_qp(H, f, lb, ub, G, h, backend="numpy")
    for sol in (a, b):
        np.testing.assert_array_equal(sol.path == C.PATH_BNB, nonconvex)
        assert np.all(sol.status[nonconvex] == C.STATUS_GLOBAL) and np.all(sol.status[~nonconvex] == C.STATUS_OPTIMAL)
    np.testing.assert_allclose(a.u, b.u, atol=1e-12)
    np.testing.assert_allclose(a.lower_bound, b.lower_bound, atol=1e-12)
