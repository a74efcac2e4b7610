"""Tests of :mod:`dualmpc.qp.box`: the batched box-QP solver, its convex and exact non-convex paths and certificates.

References: the independent active-set solver DAQP (convex problems) and brute-force face enumeration written
here (non-convex problems).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import dualmpc as dm
from tests.helpers import daqp_box_qp as _daqp
from tests.helpers import indefinite_box_qps as _indefinite_batch  # one generator for both modules


def _natural_residual(H, f, lb, ub, u):
    """Independent KKT measure: ||u - clip(u - (Hu + f), lb, ub)||_inf / (1 + max|f| + max|Hu|).

    Zero exactly at KKT points of the box QP; it does not share code with dualmpc.kkt_residual.
    """
    Hu = np.einsum("...ij,...j->...i", H, u)
    g = Hu + f
    r = np.max(np.abs(u - np.clip(u - g, lb, ub)), axis=-1)
    return r / (1.0 + np.max(np.abs(f), axis=-1) + np.max(np.abs(Hu), axis=-1))


def _objective(H, f, u):
    return 0.5 * np.einsum("...i,...ij,...j->...", u, H, u) + np.einsum("...i,...i->...", f, u)


def _convex_batch(rng, nb, k, *, special_bounds=True):
    """nb random strictly convex box QPs of size k, with many active bounds.

    H = D (G G'/k + mu I) D with mu in [1e-2, 1] and, for a third of the problems, a diagonal scaling D in
    [0.1, 10] (cond(H) up to ~1e6); a few variables have lb = ub or a one-sided infinite bound.
    """
    G = rng.standard_normal((nb, k, k))
    H = G @ np.swapaxes(G, -1, -2) / k + 10 ** rng.uniform(-2, 0, (nb, 1, 1)) * np.eye(k)
    D = np.where(rng.random((nb, 1)) < 1 / 3, 10 ** rng.uniform(-1, 1, (nb, k)), 1.0)
    H = D[:, :, None] * H * D[:, None, :]
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    f = rng.standard_normal((nb, k)) * rng.uniform(0.1, 5.0, (nb, 1))
    lb = -rng.uniform(0.0, 1.0, (nb, k))
    ub = rng.uniform(0.0, 1.0, (nb, k))
    if special_bounds:
        eq = rng.random((nb, k)) < 0.02
        ub = np.where(eq, lb, ub)
        ub = np.where((rng.random((nb, k)) < 0.05) & ~eq, np.inf, ub)
        lb = np.where((rng.random((nb, k)) < 0.05) & ~eq, -np.inf, lb)
    return H, f, lb, ub


def _brute_force(H, f, lb, ub):
    """Global minimum of each box QP of a batch by solving every one of the 3^k faces with numpy.

    Every face (each variable at lb, at ub or free) contributes its stationary point when that point is
    feasible; the global minimiser of a QP over a box is a KKT point, i.e. the stationary point of the face
    whose relative interior holds it, so the smallest objective over these candidates is the global minimum.
    Returns (objective (nb,), minimiser (nb, k)).
    """
    nb, k = f.shape
    best = np.full(nb, np.inf)
    best_u = np.zeros((nb, k))
    for face in itertools.product((-1, 0, 1), repeat=k):
        face = np.array(face)
        free = np.flatnonzero(face == 0)
        fixed = np.flatnonzero(face != 0)
        u = np.where(face < 0, lb, np.where(face > 0, ub, 0.0))
        ok = np.ones(nb, dtype=bool)
        if free.size:
            HFF = H[:, free[:, None], free[None, :]]
            rhs = -(f[:, free] + np.einsum("bij,bj->bi", H[:, free[:, None], fixed[None, :]], u[:, fixed]))
            uF = np.linalg.solve(HFF, rhs[..., None])[..., 0]
            lo, hi = lb[:, free], ub[:, free]
            ok = np.all((uF >= lo - 1e-12) & (uF <= hi + 1e-12), axis=-1)
            u[:, free] = np.clip(uF, lo, hi)
        J = np.where(ok, _objective(H, f, u), np.inf)
        better = J < best
        best = np.where(better, J, best)
        best_u[better] = u[better]
    return best, best_u


@pytest.fixture(params=["numpy", "numba"])
def backend(request):
    """Both backends must have the solver's properties (tests/test_kernels.py checks that they agree).

    The compiled one takes finite bounds only: given an infinite bound, solve_box_qp runs the numpy path, so the
    tests with infinite bounds or an empty batch are not parametrized.
    """
    return request.param


# ----------------------------------------------------------------------------------------------------------------------
# convex path


def test_convex_random_problems_match_daqp_and_are_kkt_certified(backend):
    """10^4 seeded convex problems, sizes 1..50 (200 per size, one batched call per size)."""
    rng = np.random.default_rng(600)
    n_active = n_total = 0
    for k in range(1, 51):
        H, f, lb, ub = _convex_batch(rng, 200, k)
        if backend == "numba":
            # the compiled kernel takes finite bounds only (it would hand the batch to numpy): far-away ones instead
            lb, ub = np.maximum(lb, -1e3), np.minimum(ub, 1e3)
        sol = dm.solve_box_qp(H, f, lb, ub, backend=backend)
        assert sol.u.shape == (200, k)
        assert np.all(sol.status == dm.STATUS_OPTIMAL) and sol.certified
        assert np.all(sol.convex)
        # the batched primal-dual active-set path settles these on its own (the fallback is a safety net only)
        assert np.mean(sol.path == dm.PATH_ACTIVE_SET) >= 0.95, k
        # the certificate bound: both KKT measures <= 1e-10 (observed ~1e-15)
        assert np.all(sol.kkt <= 1e-10), k
        assert np.all(_natural_residual(H, f, lb, ub, sol.u) <= 1e-10), k
        assert np.all(sol.lambda_min > 0)
        np.testing.assert_allclose(sol.objective, _objective(H, f, sol.u), rtol=1e-12, atol=1e-12)  # same formula
        for i in range(200):
            ref = _daqp(H[i], f[i], lb[i], ub[i])
            # both are exact active-set solutions: they differ by cond(H) * eps (cond <= ~1e6 here), so the
            # issue's 1e-8 (relative to 1 + |u|) is a safe bound that a wrong active set would violate
            np.testing.assert_array_less(np.abs(sol.u[i] - ref), 1e-8 * (1.0 + np.abs(ref)))
        n_active += int(np.sum(sol.active != 0))
        n_total += sol.active.size
    # the generator is meant to exercise the bounds: most variables end on a bound
    assert n_active / n_total > 0.5


def test_fallback_path_still_certified_and_matches_daqp(backend):
    """max_iter = 1 stops the batched active-set iteration early, so the primal active-set fallback must finish."""
    rng = np.random.default_rng(601)
    H, f, lb, ub = _convex_batch(rng, 100, 12, special_bounds=False)
    sol = dm.solve_box_qp(H, f, lb, ub, max_iter=1, backend=backend)
    assert np.any(sol.path == dm.PATH_FALLBACK)
    assert np.all(sol.status == dm.STATUS_OPTIMAL)
    assert np.all(sol.kkt <= 1e-10)  # the certification threshold
    for i in range(100):
        ref = _daqp(H[i], f[i], lb[i], ub[i])
        np.testing.assert_array_less(np.abs(sol.u[i] - ref), 1e-8 * (1.0 + np.abs(ref)))  # as in the daqp test


def test_unbounded_convex_problem_is_the_newton_step():
    rng = np.random.default_rng(602)
    H, f, _, _ = _convex_batch(rng, 20, 6, special_bounds=False)
    sol = dm.solve_box_qp(H, f, np.full(6, -np.inf), np.full(6, np.inf))
    ref = np.linalg.solve(H, -f[..., None])[..., 0]
    # cond(H) <= ~1e6: the two solves agree to ~cond * eps relative
    np.testing.assert_allclose(sol.u, ref, rtol=1e-8, atol=1e-10)
    assert np.all(sol.active == 0)


def test_equal_bounds_fix_the_variable(backend):
    H = np.array([[2.0, 1.0], [1.0, 2.0]])
    sol = dm.solve_box_qp(H, [1.0, -5.0], [0.3, -1.0], [0.3, 1.0], backend=backend)
    assert sol.u[0] == 0.3  # lb = ub pins the value exactly
    # the other variable minimises 1/2 * 2 u^2 + (1 * 0.3 - 5) u on [-1, 1]: u = 4.7 / 2 -> clipped to 1
    assert sol.u[1] == 1.0
    assert sol.status == dm.STATUS_OPTIMAL


def test_shared_hessian_broadcasts_against_batched_data(backend):
    rng = np.random.default_rng(603)
    H, _, lb, ub = _convex_batch(rng, 1, 4, special_bounds=False)
    fb = rng.standard_normal((3, 5, 4))
    sol = dm.solve_box_qp(H[0], fb, lb[0], ub[0], backend=backend)
    assert sol.u.shape == (3, 5, 4) and sol.status.shape == (3, 5)
    for i, j in itertools.product(range(3), range(5)):
        one = dm.solve_box_qp(H[0], fb[i, j], lb[0], ub[0], backend=backend)
        np.testing.assert_allclose(sol.u[i, j], one.u, rtol=0, atol=1e-13)  # same face solves, another batch layout


# ----------------------------------------------------------------------------------------------------------------------
# non-convex path


def test_indefinite_problems_match_brute_force_enumeration(backend):
    rng = np.random.default_rng(610)
    n_nonconvex = 0
    for k in range(1, 7):
        H, f, lb, ub = _indefinite_batch(rng, 150, k)
        sol = dm.solve_box_qp(H, f, lb, ub, backend=backend)
        J_ref, _ = _brute_force(H, f, lb, ub)
        nonconvex = np.linalg.eigvalsh(H)[:, 0] <= 0
        n_nonconvex += int(np.sum(nonconvex))
        np.testing.assert_array_equal(sol.path == dm.PATH_ENUMERATION, nonconvex)
        np.testing.assert_array_equal(sol.status[nonconvex], dm.STATUS_GLOBAL)
        # feasibility is exact (bounds are copied, never computed)
        assert np.all((sol.u >= lb) & (sol.u <= ub))
        J = _objective(H, f, sol.u)
        # objectives are O(1); two exact face solves agree to rounding, while a wrong face differs by O(1e-3)
        # or more for random data, so 1e-10 (relative to 1 + |J|) separates the two
        np.testing.assert_array_less(np.abs(J - J_ref), 1e-10 * (1.0 + np.abs(J_ref)))
        np.testing.assert_allclose(sol.objective, J, rtol=1e-12, atol=1e-12)  # same formula
        # the global minimiser is a KKT point: certified by its residual
        assert np.all(sol.kkt <= 1e-10) and np.all(_natural_residual(H, f, lb, ub, sol.u) <= 1e-10)
    assert n_nonconvex > 500  # the generator is mostly indefinite


@pytest.mark.parametrize("k", [1, 2])
def test_small_indefinite_problems_match_dense_grid(k, backend):
    rng = np.random.default_rng(611 + k)
    H, f, lb, ub = _indefinite_batch(rng, 6, k)
    sol = dm.solve_box_qp(H, f, lb, ub, backend=backend)
    npts = 20001 if k == 1 else 501
    for i in range(6):
        axes = [np.linspace(lb[i, j], ub[i, j], npts) for j in range(k)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, k)
        J = _objective(H[i], f[i], grid)
        h = np.max((ub[i] - lb[i]) / (npts - 1))
        gmax = np.max(np.abs(grid @ H[i] + f[i]))
        # the solver's value is a true minimum, so never above the grid's (rounding 1e-12) ...
        assert sol.objective[i] <= J.min() + 1e-12
        # ... and the grid point nearest the minimiser is within h sqrt(k) / 2, changing J by <= |grad| * that
        assert J.min() - sol.objective[i] <= gmax * h * np.sqrt(k) + 1e-12


def test_batch_equals_each_problem_alone(backend):
    rng = np.random.default_rng(612)
    H1, f1, lb1, ub1 = _indefinite_batch(rng, 30, 4)
    H2, f2, lb2, ub2 = _convex_batch(rng, 30, 4, special_bounds=False)
    H, f, lb, ub = (np.concatenate(pair) for pair in ((H1, H2), (f1, f2), (lb1, lb2), (ub1, ub2)))
    perm = rng.permutation(60)
    H, f, lb, ub = H[perm], f[perm], lb[perm], ub[perm]
    sol = dm.solve_box_qp(
        H.reshape(6, 10, 4, 4), f.reshape(6, 10, 4), lb.reshape(6, 10, 4), ub.reshape(6, 10, 4), backend=backend
    )
    assert sol.u.shape == (6, 10, 4)
    u = sol.u.reshape(60, 4)
    for i in range(60):
        one = dm.solve_box_qp(H[i], f[i], lb[i], ub[i], backend=backend)
        # the same per-problem arithmetic; batched kernels may only reorder sums
        np.testing.assert_allclose(u[i], one.u, rtol=0, atol=1e-13)
        assert one.status == sol.status.reshape(60)[i] and one.path == sol.path.reshape(60)[i]


def test_warm_start_from_solution_active_set_converges_at_once(backend):
    rng = np.random.default_rng(613)
    H, f, lb, ub = _convex_batch(rng, 200, 10, special_bounds=False)
    cold = dm.solve_box_qp(H, f, lb, ub, backend=backend)
    warm = dm.solve_box_qp(H, f, lb, ub, warm_start=cold.active, backend=backend)
    # the same final face solve: identical up to rounding
    np.testing.assert_allclose(warm.u, cold.u, rtol=0, atol=1e-13)
    assert np.all(warm.iterations <= 2)  # the bound; one face solve plus the check that it is stable
    assert np.mean(cold.iterations) > np.mean(warm.iterations)


def test_enumerate_method_matches_convex_path(backend):
    rng = np.random.default_rng(614)
    for k in range(1, 9):
        H, f, lb, ub = _convex_batch(rng, 40, k, special_bounds=False)
        conv = dm.solve_box_qp(H, f, lb, ub, backend=backend)
        enum = dm.solve_box_qp(H, f, lb, ub, method="enumerate", backend=backend)
        assert np.all(enum.path == dm.PATH_ENUMERATION) and np.all(conv.path != dm.PATH_ENUMERATION)
        assert np.all(enum.status == dm.STATUS_OPTIMAL)  # convex problems solved by enumeration stay "optimal"
        # two exact solves of the same face (one with a refinement step): cond(H) * eps, cond <= ~1e6
        np.testing.assert_allclose(enum.u, conv.u, rtol=0, atol=1e-8)


def test_nonconvex_raise_raises(backend):
    rng = np.random.default_rng(615)
    H, f, lb, ub = _convex_batch(rng, 5, 3, special_bounds=False)
    H[3] = -H[3]
    with pytest.raises(dm.NonConvexError, match=r"H: expected a positive definite Hessian.*lambda_min"):
        dm.solve_box_qp(H, f, lb, ub, nonconvex="raise", backend=backend)
    # the convex ones alone solve fine with the same option
    sol = dm.solve_box_qp(H[:3], f[:3], lb[:3], ub[:3], nonconvex="raise", backend=backend)
    assert sol.certified
    assert issubclass(dm.NonConvexError, dm.DualMPCError) and issubclass(dm.NonConvexError, ValueError)


def test_too_large_nonconvex_problem_raises(backend):
    rng = np.random.default_rng(616)
    H, f, lb, ub = _indefinite_batch(rng, 1, 13)
    with pytest.raises(dm.ProblemTooLargeError, match=r"max_enum_size = 12.*k = 13"):
        dm.solve_box_qp(H, f, lb, ub, backend=backend)
    H4, f4, lb4, ub4 = _indefinite_batch(rng, 1, 4)
    with pytest.raises(dm.ProblemTooLargeError, match="max_enum_size = 3"):
        dm.solve_box_qp(H4, f4, lb4, ub4, max_enum_size=3, backend=backend)
    # a convex problem of any size does not need enumeration
    Hc, fc, lbc, ubc = _convex_batch(rng, 2, 20, special_bounds=False)
    assert dm.solve_box_qp(Hc, fc, lbc, ubc, backend=backend).certified


def test_nonconvex_with_infinite_bounds_raises():
    H = np.array([[-1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(dm.NonConvexError, match="lb, ub: expected finite bounds"):
        dm.solve_box_qp(H, [0.0, 0.0], [-1.0, -np.inf], [1.0, 1.0])


# ----------------------------------------------------------------------------------------------------------------------
# certification and on_failure


def test_on_failure_never_returns_an_uncertified_solution_silently(backend):
    rng = np.random.default_rng(620)
    H, f, _, _ = _convex_batch(rng, 10, 5, special_bounds=False)
    lb, ub = np.full(5, -100.0), np.full(5, 100.0)  # interior solutions: rounding leaves |g| ~ 1e-16 > tol
    Hn, fn, lbn, ubn = _indefinite_batch(rng, 10, 4)
    tiny = 1e-300  # an unreachable certificate threshold
    with pytest.raises(dm.UncertifiedSolutionError, match=r"expected a certified solution.*residual"):
        dm.solve_box_qp(H, f, lb, ub, tol=tiny, backend=backend)
    with pytest.raises(dm.UncertifiedSolutionError, match=r"expected a certified solution.*residual"):
        dm.solve_box_qp(Hn, fn, lbn, ubn, tol=tiny, backend=backend)
    for args in ((H, f, lb, ub), (Hn, fn, lbn, ubn)):
        sol = dm.solve_box_qp(*args, tol=tiny, on_failure="flag", backend=backend)
        assert not sol.certified
        assert np.any(sol.status == dm.STATUS_FAILED)
        # whatever is not flagged as failed really meets the requested threshold
        ok = sol.status != dm.STATUS_FAILED
        assert np.all(sol.kkt[ok] <= tiny)
    # with the default tolerance the same problems are all certified
    assert dm.solve_box_qp(H, f, lb, ub, backend=backend).certified
    assert dm.solve_box_qp(Hn, fn, lbn, ubn, backend=backend).certified
    assert issubclass(dm.UncertifiedSolutionError, dm.DualMPCError)


def test_status_is_consistent_with_kkt_for_every_tolerance(backend):
    """No solution is labelled optimal/global with a KKT residual above the tol it was asked for."""
    rng = np.random.default_rng(621)
    H1, f1, lb1, ub1 = _indefinite_batch(rng, 200, 3)
    H2, f2, lb2, ub2 = _convex_batch(rng, 200, 3, special_bounds=False)
    for tol in (1e-10, 1e-15, 1e-17):
        for args in ((H1, f1, lb1, ub1), (H2, f2, lb2, ub2)):
            sol = dm.solve_box_qp(*args, tol=tol, on_failure="flag", backend=backend)
            ok = sol.status != dm.STATUS_FAILED
            assert np.all(sol.kkt[ok] <= tol), tol


def test_kkt_residual_by_hand():
    H = np.array([[2.0]])
    # minimiser of u^2 - 2u on [-1, 0.5] is the upper bound with gradient 2 * 0.5 - 2 = -1 < 0: KKT holds
    assert dm.kkt_residual(H, np.array([-2.0]), np.array([-1.0]), np.array([0.5]), np.array([0.5])) == 0.0
    # an interior point with gradient 2 * 0 - 2 = -2: residual |g| / (1 + max|f| + max|Hu|) = 2 / 3
    r = dm.kkt_residual(H, np.array([-2.0]), np.array([-1.0]), np.array([0.5]), np.array([0.0]))
    assert r == pytest.approx(2.0 / 3.0, rel=1e-15)  # two exact operations
    # the wrong bound: at u = lb = -1 the gradient -4 pushes up, so the residual is 4 / (1 + 2 + 2)
    r = dm.kkt_residual(H, np.array([-2.0]), np.array([-1.0]), np.array([0.5]), np.array([-1.0]))
    assert r == pytest.approx(4.0 / 5.0, rel=1e-15)  # as above
    # a bound violation counts: u = 1 > ub = 0.5 by 0.5, gradient there 0; residual 0.5 / (1 + 2 + 2)
    r = dm.kkt_residual(H, np.array([-2.0]), np.array([-1.0]), np.array([0.5]), np.array([1.0]))
    assert r == pytest.approx(0.5 / 5.0, rel=1e-15)  # as above


def test_empty_batch():
    sol = dm.solve_box_qp(np.zeros((0, 3, 3)), np.zeros((0, 3)), -np.ones(3), np.ones(3))
    assert sol.u.shape == (0, 3) and sol.certified
