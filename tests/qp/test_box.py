"""Tests of :mod:`dualmpc.qp.box`: the box-QP solver on every backend and entry point.

Most tests run on three solvers (the ``solver`` fixture): the batched :func:`dualmpc.solve_box_qp` on the numpy
reference path and on the compiled path, and the single-problem :class:`dualmpc.BoxQPWorkspace` (compiled, one
problem per call). Each must have the solver's properties on its own; references are the independent active-set
solver DAQP (:func:`tests.helpers.daqp_box_qp`, convex problems) and brute-force face enumeration written here
(non-convex problems). The two compiled entry points run the same kernel code, so they are also compared with
each other bit for bit; the compiled and numpy paths agree to rounding (``tests/_numba/test_kernels.py``).
"""

from __future__ import annotations

import doctest
import itertools
from types import SimpleNamespace

import numpy as np
import pytest

import dualmpc as dm
from dualmpc import _codes as C
from dualmpc.qp import box as boxqp
from tests.helpers import daqp_box_qp as _daqp
from tests.helpers import indefinite_box_qps as _indefinite

FIELDS = ("u", "objective", "status", "path", "kkt", "lambda_min", "iterations", "active")
SOLVERS = ("numpy", "numba", "workspace")


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(20_250_4, spawn_key=key))


# ----------------------------------------------------------------------------------------------------------------------
# generators and independent references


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


def _convex(rng, nb, k, *, cond_scaling=True):
    """nb strictly convex box QPs: H = D (G G'/k + mu I) D, mu in [1e-2, 1], D in [0.3, 3] for a third of them
    (cond(H) up to ~1e4); mixed box widths (1e-2 .. 10), about three quarters of the bounds active at the solution
    (|u| <= 10), 2 % of the variables fixed (lb = ub); finite bounds."""
    G = rng.standard_normal((nb, k, k))
    H = G @ np.swapaxes(G, -1, -2) / k + 10 ** rng.uniform(-2, 0, (nb, 1, 1)) * np.eye(k)
    if cond_scaling:
        D = np.where(rng.random((nb, 1)) < 1 / 3, 10 ** rng.uniform(-0.5, 0.5, (nb, k)), 1.0)
        H = D[:, :, None] * H * D[:, None, :]
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    f = rng.standard_normal((nb, k)) * rng.uniform(0.1, 3.0, (nb, 1))
    width = 10 ** rng.uniform(-2, 1, (nb, k))
    lb = -rng.uniform(0.0, 1.0, (nb, k)) * width
    ub = rng.uniform(0.0, 1.0, (nb, k)) * width
    ub = np.where(rng.random((nb, k)) < 0.02, lb, ub)
    return H, f, lb, ub


def _mixed(rng, k, n=120):
    """Convex, indefinite and positive semidefinite singular problems, shuffled."""
    G = rng.standard_normal((n // 4, k, max(k - 1, 0)))
    Hs = G @ np.swapaxes(G, -1, -2)
    parts = [
        _convex(rng, n, k),
        _indefinite(rng, n // 2, k),
        (0.5 * (Hs + np.swapaxes(Hs, -1, -2)), rng.standard_normal((n // 4, k)), -np.ones((n // 4, k)),
         np.ones((n // 4, k))),
    ]  # fmt: skip
    H, f, lb, ub = (np.concatenate([p[i] for p in parts]) for i in range(4))
    perm = rng.permutation(f.shape[0])
    return H[perm], f[perm], lb[perm], ub[perm]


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


# ----------------------------------------------------------------------------------------------------------------------
# the three solvers behind one call


def _workspace_solve(H, f, lb, ub, *, warm_start=None, compute_lambda_min=True, **kw):
    """Every problem of a (flat or shaped) batch through one BoxQPWorkspace; a result with BoxQPSolution's fields.

    The options are solve_box_qp's (``compute_lambda_min`` defaults to True as there); the first exception a
    problem raises is raised.
    """
    k = H.shape[-1]
    batch = np.broadcast_shapes(H.shape[:-2], f.shape[:-1], lb.shape[:-1], ub.shape[:-1])
    Hf, ff, lbf, ubf = (
        np.ascontiguousarray(np.broadcast_to(a, (*batch, *a.shape[-n:])).reshape(-1, *a.shape[-n:]))
        for a, n in ((H, 2), (f, 1), (lb, 1), (ub, 1))
    )
    nb = ff.shape[0]
    ws = None if warm_start is None else np.broadcast_to(np.asarray(warm_start), (*batch, k)).reshape(nb, k)
    work = dm.BoxQPWorkspace(k, compute_lambda_min=compute_lambda_min, **kw)
    out = {name: np.empty((nb, k) if name in ("u", "active") else nb) for name in (*FIELDS, "lower_bound", "nodes")}
    for i in range(nb):
        u = out["u"][i]
        got = work.solve(Hf[i], ff[i], lbf[i], ubf[i], out=u, warm_start=None if ws is None else ws[i])
        assert got is u or np.shares_memory(got, u)
        for name in ("objective", "status", "path", "kkt", "lambda_min", "iterations", "lower_bound", "nodes"):
            out[name][i] = getattr(work, name)
        out["active"][i] = work.active
    dtypes = {"status": np.int8, "path": np.int8, "iterations": np.int32, "active": np.int8, "nodes": np.int64}
    res = {n: a.astype(dtypes.get(n, np.float64)).reshape((*batch, *a.shape[1:])) for n, a in out.items()}
    return SimpleNamespace(**res, certified=bool(np.all(res["status"] != dm.STATUS_FAILED)),
                           convex=res["path"] != dm.PATH_ENUMERATION)  # fmt: skip


def _solve(solver, H, f, lb, ub, **kw):
    """``solve_box_qp(..., backend=solver)``, or the workspace for ``solver == "workspace"``.

    Given an infinite bound, ``solve_box_qp(backend="numba")`` runs its numpy path (the compiled batch kernel
    takes finite bounds only); the workspace solves such convex problems itself.
    """
    H, f, lb, ub = (np.asarray(a, dtype=float) for a in (H, f, lb, ub))
    if solver == "workspace":
        return _workspace_solve(H, f, lb, ub, **kw)
    return dm.solve_box_qp(H, f, lb, ub, backend=solver, **kw)


@pytest.fixture(params=SOLVERS)
def solver(request):
    """The batched solve_box_qp on numpy and compiled, and the single-problem workspace (compiled)."""
    if request.param != "numpy":
        pytest.importorskip("numba")
    return request.param


def _assert_bitwise(a, b, fields=FIELDS):
    for name in fields:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)  # NaN == NaN here


# ----------------------------------------------------------------------------------------------------------------------
# convex problems


@pytest.mark.slow
def test_convex_random_problems_match_daqp_and_are_kkt_certified(solver):
    """10^4 seeded convex problems, sizes 1..50 (200 per size, one batched call per size)."""
    rng = np.random.default_rng(600)
    n_active = n_total = 0
    for k in range(1, 51):
        H, f, lb, ub = _convex_batch(rng, 200, k)
        if solver == "numba":
            # the compiled kernel takes finite bounds only (it would hand the batch to numpy): far-away ones instead
            lb, ub = np.maximum(lb, -1e3), np.minimum(ub, 1e3)
        sol = _solve(solver, H, f, lb, ub)
        assert sol.u.shape == (200, k)
        assert np.all(sol.status == dm.STATUS_OPTIMAL) and sol.certified
        assert np.all(sol.convex)
        # the primal-dual active-set path settles these on its own (the fallback is a safety net only)
        assert np.mean(sol.path == dm.PATH_ACTIVE_SET) >= 0.95, k
        # the certificate bound: both KKT measures <= 1e-10 (observed ~1e-15)
        assert np.all(sol.kkt <= 1e-10), k
        assert np.all(_natural_residual(H, f, lb, ub, sol.u) <= 1e-10), k
        assert np.all(sol.lambda_min > 0)
        np.testing.assert_allclose(sol.objective, _objective(H, f, sol.u), rtol=1e-12, atol=1e-12)  # rounding of terms
        for i in range(200):
            ref = _daqp(H[i], f[i], lb[i], ub[i])
            # both are exact active-set solutions: they differ by cond(H) * eps (cond <= ~1e6 here), so 1e-8
            # (relative to 1 + |u|) is a safe bound that a wrong active set would violate
            np.testing.assert_array_less(np.abs(sol.u[i] - ref), 1e-8 * (1.0 + np.abs(ref)))
        n_active += int(np.sum(sol.active != 0))
        n_total += sol.active.size
    # the generator is meant to exercise the bounds: most variables end on a bound
    assert n_active / n_total > 0.5


@pytest.mark.parametrize(("k", "n"), [(1, 2000), (2, 2000), (3, 3000), (5, 2000), (12, 1200), (50, 20)])
def test_compiled_convex_problems_match_daqp_numpy_and_each_other(k, n):
    """10,220 seeded convex problems with mixed box widths: the compiled batch path against DAQP and the numpy
    path, the workspace against the batch path bit for bit (the same kernel code)."""
    pytest.importorskip("numba")
    H, f, lb, ub = _convex(_rng(1, k), n, k)
    sol = dm.solve_box_qp(H, f, lb, ub, backend="numba", compute_lambda_min=False)
    assert np.all(sol.status == dm.STATUS_OPTIMAL) and np.all(sol.kkt <= 1e-10)  # the certificate
    assert np.all(sol.path != dm.PATH_ENUMERATION)
    _assert_bitwise(_workspace_solve(H, f, lb, ub, compute_lambda_min=False), sol)
    np.testing.assert_allclose(sol.objective, boxqp._objective(H, f, sol.u), rtol=1e-12, atol=1e-12)  # loop vs einsum
    np.testing.assert_array_equal(sol.active, boxqp._state_from_u(sol.u, lb, ub))
    # the kernel's residual is kkt_residual's (the same formula; sums in another order)
    np.testing.assert_allclose(sol.kkt, dm.kkt_residual(H, f, lb, ub, sol.u), rtol=0, atol=1e-15)
    # the numpy path (LU where the kernel uses Cholesky, both with one refinement step): cond(H) <= ~1e4, |u| <= 10,
    # so the two face solves agree to ~cond * eps * |u| ~ 1e-11; a different face moves u by far more than 1e-8
    ref = dm.solve_box_qp(H, f, lb, ub, backend="numpy")
    np.testing.assert_allclose(sol.u, ref.u, rtol=0, atol=1e-8)
    np.testing.assert_array_equal(sol.status, ref.status)
    np.testing.assert_array_equal(sol.path, ref.path)
    np.testing.assert_array_equal(sol.iterations, ref.iterations)  # the same iteration visits the same faces
    # DAQP, an independent active-set method: both exact on the same face, so 1e-8 (relative to 1 + |u|)
    for i in range(n):
        x = _daqp(H[i], f[i], lb[i], ub[i])
        np.testing.assert_array_less(np.abs(sol.u[i] - x), 1e-8 * (1.0 + np.abs(x)))
    if k > 1:
        assert 0.2 < np.mean(sol.active != 0) < 0.8  # the generator exercises the bounds and the interior


def test_fallback_path_still_certified_and_matches_daqp(solver):
    """max_iter = 1 stops the primal-dual iteration early, so the primal active-set fallback must finish."""
    rng = np.random.default_rng(601)
    H, f, lb, ub = _convex_batch(rng, 100, 12, special_bounds=False)
    sol = _solve(solver, H, f, lb, ub, max_iter=1)
    assert np.sum(sol.path == dm.PATH_FALLBACK) > 30
    assert np.all(sol.status == dm.STATUS_OPTIMAL)
    assert np.all(sol.kkt <= 1e-10)  # the certification threshold
    for i in range(100):
        ref = _daqp(H[i], f[i], lb[i], ub[i])
        np.testing.assert_array_less(np.abs(sol.u[i] - ref), 1e-8 * (1.0 + np.abs(ref)))  # as in the daqp test


@pytest.mark.parametrize("solver", ["numpy", "workspace"])
def test_unbounded_convex_problem_is_the_newton_step(solver):
    """Infinite bounds on convex problems (the compiled batch path hands them to numpy; the workspace solves them)."""
    if solver == "workspace":
        pytest.importorskip("numba")
    rng = np.random.default_rng(602)
    H, f, _, _ = _convex_batch(rng, 20, 6, special_bounds=False)
    sol = _solve(solver, H, f, np.full(6, -np.inf), np.full(6, np.inf))
    ref = np.linalg.solve(H, -f[..., None])[..., 0]
    # cond(H) <= ~1e6: the two solves agree to ~cond * eps relative
    np.testing.assert_allclose(sol.u, ref, rtol=1e-8, atol=1e-10)
    assert np.all(sol.active == 0) and np.all(sol.status == dm.STATUS_OPTIMAL)
    # one-sided and mixed infinite bounds: the numpy path's minimiser to rounding
    H, f, lb, ub = _convex(_rng(3), 50, 4)
    lb[:, 0] = -np.inf
    ub[:, 1] = np.inf
    lb[::2, 2], ub[::2, 2] = -np.inf, np.inf
    sol = _solve(solver, H, f, lb, ub)
    np.testing.assert_allclose(sol.u, dm.solve_box_qp(H, f, lb, ub, backend="numpy").u, rtol=0, atol=1e-10)
    assert np.all(sol.status == dm.STATUS_OPTIMAL)


def test_equal_bounds_fix_the_variable(solver):
    H = np.array([[2.0, 1.0], [1.0, 2.0]])
    sol = _solve(solver, H, np.array([1.0, -5.0]), np.array([0.3, -1.0]), np.array([0.3, 1.0]))
    assert sol.u[0] == 0.3  # lb = ub pins the value exactly
    # the other variable minimises 1/2 * 2 u^2 + (1 * 0.3 - 5) u on [-1, 1]: u = 4.7 / 2 -> clipped to 1
    assert sol.u[1] == 1.0
    assert sol.status == dm.STATUS_OPTIMAL


@pytest.mark.parametrize("backend", ["numpy", "numba"])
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
# non-convex and degenerate problems


def test_indefinite_problems_match_brute_force_enumeration(solver):
    rng = np.random.default_rng(610)
    n_nonconvex = 0
    for k in range(1, 7):
        H, f, lb, ub = _indefinite(rng, 150, k)
        sol = _solve(solver, H, f, lb, ub)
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
        np.testing.assert_allclose(sol.objective, J, rtol=1e-12, atol=1e-12)  # rounding of the terms
        # the global minimiser is a KKT point: certified by its residual
        assert np.all(sol.kkt <= 1e-10) and np.all(_natural_residual(H, f, lb, ub, sol.u) <= 1e-10)
    assert n_nonconvex > 500  # the generator is mostly indefinite


@pytest.mark.parametrize("k", [1, 2])
def test_small_indefinite_problems_match_dense_grid(k, solver):
    rng = np.random.default_rng(611 + k)
    H, f, lb, ub = _indefinite(rng, 6, k)
    sol = _solve(solver, H, f, lb, ub)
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


def test_nonconvex_at_the_enumeration_limit(solver):
    """k = 12 (3^12 faces each), the default max_enum_size: two problems."""
    H, f, lb, ub = _indefinite(_rng(6), 2, 12)
    sol = _solve(solver, H, f, lb, ub)
    assert np.all(sol.path == dm.PATH_ENUMERATION) and np.all(sol.status == dm.STATUS_GLOBAL)
    assert np.all(sol.lambda_min < 0) and np.all(sol.kkt <= 1e-10)
    if solver != "numpy":  # the compiled solvers against the numpy path's enumeration: the same face
        ref = dm.solve_box_qp(H, f, lb, ub, backend="numpy")
        np.testing.assert_allclose(sol.u, ref.u, rtol=0, atol=1e-10)
        np.testing.assert_array_equal(sol.active, ref.active)


def test_degenerate_problems(solver):
    """Zero-curvature directions with bounds, active bounds with zero multipliers, lb == ub."""
    rng = _rng(7)
    # 1. H positive semidefinite of rank 1 and H = 0 (a linear program): minimum at a vertex or on an edge
    g = rng.standard_normal((50, 3))
    H = np.concatenate([g[:, :, None] * g[:, None, :], np.zeros((50, 3, 3))])
    f = rng.standard_normal((100, 3))
    lb, ub = -rng.uniform(0.5, 1.0, (100, 3)), rng.uniform(0.5, 1.0, (100, 3))
    sol = _solve(solver, H, f, lb, ub)
    assert np.all(sol.path == dm.PATH_ENUMERATION) and np.all(sol.status == dm.STATUS_GLOBAL)
    ref = dm.solve_box_qp(H, f, lb, ub, method="enumerate", backend="numpy")
    np.testing.assert_allclose(sol.objective, ref.objective, rtol=0, atol=1e-12)  # O(1) objectives, exact vertices
    np.testing.assert_array_equal(sol.u[50:], np.where(f[50:] > 0, lb[50:], ub[50:]))  # H = 0: the signs of f
    # 2. active bounds with zero multipliers: the unconstrained minimiser lies exactly on the box (H = I, f = -c)
    c = np.array([[1.0, -0.5, 0.25], [-1.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    Hi = np.broadcast_to(np.eye(3), (3, 3, 3))
    lbi, ubi = np.array([-1.0, -0.5, -2.0]), np.array([1.0, 1.0, 2.0])
    for warm in (None, np.array([1, -1, 0]), np.array([-1, 1, 1])):
        sol = _solve(solver, Hi, -c, lbi, ubi, warm_start=warm)
        assert np.all(sol.status == dm.STATUS_OPTIMAL) and np.all(sol.kkt == 0.0)
        np.testing.assert_array_equal(sol.u, c)  # exact: 1 * u = c in binary
    # 3. lb == ub on some variables, on all, and on a non-convex problem
    H, f, lb, ub = _convex(_rng(8), 200, 4)
    ub[:, 1] = lb[:, 1]
    sol = _solve(solver, H, f, lb, ub)
    np.testing.assert_array_equal(sol.u[:, 1], lb[:, 1])  # copied, never computed
    assert np.all(sol.status == dm.STATUS_OPTIMAL)
    for i in range(0, 200, 10):
        np.testing.assert_array_less(np.abs(sol.u[i] - _daqp(H[i], f[i], lb[i], ub[i])), 1e-8)  # as above
    sol = _solve(solver, H, f, lb, lb)
    np.testing.assert_array_equal(sol.u, lb)
    assert np.all(sol.kkt == 0.0) and sol.certified
    Hn, fn, lbn, ubn = _indefinite(_rng(9), 50, 3)
    ubn[:, 2] = lbn[:, 2]
    sol = _solve(solver, Hn, fn, lbn, ubn)
    ref = dm.solve_box_qp(Hn, fn, lbn, ubn, method="enumerate", backend="numpy")
    np.testing.assert_allclose(sol.objective, ref.objective, rtol=0, atol=1e-10)  # as in the non-convex test


# ----------------------------------------------------------------------------------------------------------------------
# warm starts, batches


def test_warm_start_from_solution_active_set_converges_at_once(solver):
    rng = np.random.default_rng(613)
    H, f, lb, ub = _convex_batch(rng, 200, 10, special_bounds=False)
    cold = _solve(solver, H, f, lb, ub)
    warm = _solve(solver, H, f, lb, ub, warm_start=cold.active)
    # the same final face solve: identical up to rounding
    np.testing.assert_allclose(warm.u, cold.u, rtol=0, atol=1e-13)
    assert np.all(warm.iterations <= 2)  # one face solve plus the check that it is stable
    assert np.mean(cold.iterations) > np.mean(warm.iterations)


@pytest.mark.parametrize("k", [3, 8])
def test_warm_starts_from_any_active_set(k, solver):
    H, f, lb, ub = _convex(_rng(4, k), 400, k)
    cold = _solve(solver, H, f, lb, ub)
    # from random active sets: the same (unique) minimiser
    ws = _rng(5, k).integers(-1, 2, (400, k))
    sol = _solve(solver, H, f, lb, ub, warm_start=ws, compute_lambda_min=False)
    np.testing.assert_allclose(sol.u, cold.u, rtol=0, atol=1e-8)
    assert np.all(sol.status == dm.STATUS_OPTIMAL)
    # one active set broadcast over the batch
    one = _solve(solver, H, f, lb, ub, warm_start=np.array([1] + [0] * (k - 1)))
    np.testing.assert_allclose(one.u, cold.u, rtol=0, atol=1e-8)
    if solver != "workspace":
        with pytest.raises(dm.ShapeError, match=rf"warm_start: expected shape \(\.\.\., {k}\)"):
            dm.solve_box_qp(H, f, lb, ub, warm_start=np.zeros(k + 1), backend=solver)
    # an entry that is no active-set state is refused, by every solver
    bad = np.zeros(k)
    bad[-1] = 2
    with pytest.raises(dm.OutOfRangeError, match=r"warm_start: expected entries -1 .* found 2 at index"):
        _solve(solver, H, f, lb, ub, warm_start=np.broadcast_to(bad, (400, k)))


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_batch_equals_each_problem_alone(backend):
    rng = np.random.default_rng(612)
    H1, f1, lb1, ub1 = _indefinite(rng, 30, 4)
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
        # the same per-problem arithmetic; batched numpy may only reorder sums
        np.testing.assert_allclose(u[i], one.u, rtol=0, atol=1e-13)
        assert one.status == sol.status.reshape(60)[i] and one.path == sol.path.reshape(60)[i]


@pytest.mark.parametrize("backend", ["numpy", "numba"])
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


@pytest.mark.parametrize("k", [1, 2, 3, 4, 6])
def test_compiled_enumerate_method_on_nonconvex_problems_matches_numpy(k):
    pytest.importorskip("numba")
    H, f, lb, ub = _indefinite(_rng(6, k), 200, k)
    lam = np.linalg.eigvalsh(H)
    nonconvex = lam[:, 0] <= 1e-12 * np.maximum(1.0, np.max(np.abs(lam), axis=-1))  # solve_box_qp's test
    assert np.sum(nonconvex) > 60  # about half for k = 1, most for larger k
    ref = dm.solve_box_qp(H, f, lb, ub, method="enumerate", backend="numpy")
    enum = dm.solve_box_qp(H, f, lb, ub, method="enumerate", backend="numba")
    np.testing.assert_array_equal(enum.path, dm.PATH_ENUMERATION)
    np.testing.assert_array_equal(enum.status, np.where(nonconvex, dm.STATUS_GLOBAL, dm.STATUS_OPTIMAL))
    # global minima agree to rounding (objectives are O(1)); a wrong face would differ by far more
    np.testing.assert_allclose(enum.objective, ref.objective, rtol=0, atol=1e-10)
    np.testing.assert_allclose(enum.u, ref.u, rtol=0, atol=1e-8)  # generic data: a unique global minimiser
    np.testing.assert_allclose(enum.lambda_min, lam[:, 0], rtol=0, atol=1e-10 * np.max(np.abs(lam)))


# ----------------------------------------------------------------------------------------------------------------------
# errors, certification, on_failure


def test_nonconvex_raise_raises(solver):
    rng = np.random.default_rng(615)
    H, f, lb, ub = _convex_batch(rng, 5, 3, special_bounds=False)
    H[3] = -H[3]
    for lam in (True, False):  # the message gives lambda_min either way (from numpy when the kernel used Cholesky)
        with pytest.raises(dm.NonConvexError, match=r"H: expected a positive definite Hessian.*lambda_min = -[0-9]"):
            _solve(solver, H, f, lb, ub, nonconvex="raise", compute_lambda_min=lam)
    # the convex ones alone solve fine with the same option
    sol = _solve(solver, H[:3], f[:3], lb[:3], ub[:3], nonconvex="raise")
    assert sol.certified
    assert issubclass(dm.NonConvexError, dm.DualMPCError) and issubclass(dm.NonConvexError, ValueError)


def test_nonconvex_problem_above_the_enumeration_size_goes_to_branch_and_bound(solver):
    rng = np.random.default_rng(616)
    # k = 4 with max_enum_size = 3: branch and bound, against the enumeration of the same problems
    H4, f4, lb4, ub4 = _indefinite(rng, 6, 4)
    ref = dm.solve_box_qp(H4, f4, lb4, ub4, method="enumerate", backend="numpy")
    for i in range(6):
        sol = _solve(solver, H4[i : i + 1] if solver != "workspace" else H4[i], f4[i], lb4[i], ub4[i], max_enum_size=3)
        assert np.all(sol.path == C.PATH_BNB) and np.all(sol.status == C.STATUS_GLOBAL)
        np.testing.assert_allclose(sol.objective, ref.objective[i], rtol=1e-9, atol=1e-9)
        assert np.all(sol.lower_bound <= sol.objective) and np.all(sol.lower_bound >= ref.objective[i] - 1e-9)
        assert np.all(sol.kkt <= 1e-10) and np.all(sol.nodes >= 1)
    # face enumeration itself stays limited, and says what to use instead
    if solver != "workspace":
        with pytest.raises(dm.ProblemTooLargeError, match=r"max_enum_size = 3.*k = 4.*'bnb'"):
            dm.solve_box_qp(H4, f4, lb4, ub4, max_enum_size=3, method="enumerate", backend=solver)
    # a convex problem of any size does not need either
    Hc, fc, lbc, ubc = _convex_batch(rng, 2, 20, special_bounds=False)
    sol = _solve(solver, Hc, fc, lbc, ubc)
    assert sol.certified and np.all(sol.nodes == 0) and np.all(sol.lower_bound == sol.objective)


@pytest.mark.parametrize("solver", ["numpy", "workspace"])
def test_nonconvex_with_infinite_bounds_raises(solver):
    if solver == "workspace":
        pytest.importorskip("numba")
    H = np.array([[-1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(dm.NonConvexError, match="lb, ub: expected finite bounds"):
        _solve(solver, H, np.array([0.0, 0.0]), np.array([-1.0, -np.inf]), np.array([1.0, 1.0]))


def test_on_failure_never_returns_an_uncertified_solution_silently(solver):
    rng = np.random.default_rng(620)
    H, f, _, _ = _convex_batch(rng, 10, 5, special_bounds=False)
    lb, ub = np.full(5, -100.0), np.full(5, 100.0)  # interior solutions: rounding leaves |g| ~ 1e-16 > tol
    Hn, fn, lbn, ubn = _indefinite(rng, 10, 4)
    tiny = 1e-300  # an unreachable certificate threshold
    for args in ((H, f, lb, ub), (Hn, fn, lbn, ubn)):
        with pytest.raises(dm.UncertifiedSolutionError, match=r"expected a certified solution.*residual"):
            _solve(solver, *args, tol=tiny)
        sol = _solve(solver, *args, tol=tiny, on_failure="flag")
        assert not sol.certified
        assert np.any(sol.status == dm.STATUS_FAILED)
        # whatever is not flagged as failed really meets the requested threshold
        ok = sol.status != dm.STATUS_FAILED
        assert np.all(sol.kkt[ok] <= tiny)
        np.testing.assert_array_equal(sol.status == dm.STATUS_FAILED, sol.kkt > tiny)
        # with the default tolerance the same problems are all certified
        assert _solve(solver, *args).certified
    assert issubclass(dm.UncertifiedSolutionError, dm.DualMPCError)


def test_status_is_consistent_with_kkt_for_every_tolerance(solver):
    """No solution is labelled optimal/global with a KKT residual above the tol it was asked for."""
    rng = np.random.default_rng(621)
    H1, f1, lb1, ub1 = _indefinite(rng, 200, 3)
    H2, f2, lb2, ub2 = _convex_batch(rng, 200, 3, special_bounds=False)
    for tol in (1e-10, 1e-15, 1e-17):
        for args in ((H1, f1, lb1, ub1), (H2, f2, lb2, ub2)):
            sol = _solve(solver, *args, tol=tol, on_failure="flag")
            ok = sol.status != dm.STATUS_FAILED
            assert np.all(sol.kkt[ok] <= tol), tol


def test_nan_and_inf_data_are_never_certified_by_the_compiled_batch_path():
    """With validate=False nothing checks the data: the kernel's residual is NaN for NaN data and for infinite data
    (whose residual scale 1 + max|f| + max|Hu| is infinite), so such problems fail."""
    pytest.importorskip("numba")
    H, f, lb, ub = _convex(_rng(14), 8, 3)
    bad = [("H", 0, (0, 1)), ("H", 1, (2, 2)), ("f", 2, (1,)), ("f", 3, (0,))]
    for value in (np.nan, np.inf):
        Hb, fb = H.copy(), f.copy()
        for name, i, idx in bad:
            (Hb if name == "H" else fb)[(i, *idx)] = value
            if name == "H" and idx[0] != idx[1]:
                Hb[(i, idx[1], idx[0])] = value
        sol = dm.solve_box_qp(Hb, fb, lb, ub, validate=False, on_failure="flag", backend="numba")
        np.testing.assert_array_equal(sol.status[:4], dm.STATUS_FAILED)
        assert np.all(np.isnan(sol.kkt[:4]))
        np.testing.assert_array_equal(sol.status[4:], dm.STATUS_OPTIMAL)  # the others are untouched
        with pytest.raises(dm.UncertifiedSolutionError):
            dm.solve_box_qp(Hb, fb, lb, ub, validate=False, backend="numba")
    # no face qualifies (every objective NaN): u NaN, failed
    Hn, fn, lbn, ubn = np.full((1, 1, 1), np.nan), np.zeros((1, 1)), -np.ones((1, 1)), np.ones((1, 1))
    sol = dm.solve_box_qp(Hn, fn, lbn, ubn, validate=False, on_failure="flag", backend="numba")
    assert sol.status[0] == dm.STATUS_FAILED and np.isnan(sol.kkt[0]) and np.isnan(sol.u[0, 0])
    # NaN bounds (solve_box_qp sends non-finite bounds to numpy; the kernel itself must still not certify them)
    out = _kernel_direct(H[:2], f[:2], np.where([[True, False, False]], np.nan, lb[:2]), ub[:2])
    np.testing.assert_array_equal(out["status"], dm.STATUS_FAILED)
    assert out["flags"] & C.FLAG_FAILED


def _kernel_direct(H, f, lb, ub):
    from dualmpc._numba import boxqp as FK

    nb, k = f.shape
    out = {
        "u": np.empty((nb, k)), "objective": np.empty(nb), "status": np.empty(nb, np.int8),
        "path": np.empty(nb, np.int8), "kkt": np.empty(nb), "lambda_min": np.empty(nb),
        "iterations": np.empty(nb, np.int32), "code": np.empty(nb, np.int8), "active": np.empty((nb, k), np.int8),
    }  # fmt: skip
    out["flags"] = FK.boxqp_range(
        H, f, lb, ub, np.zeros((1, k), np.int8), False, 0, nb, 1e-12, 1e-10, max(10, 2 * k), 12, False, False, False,
        *(out[name] for name in ("u", "objective", "status", "path", "kkt", "lambda_min", "iterations", "code",
                                 "active")),
    )  # fmt: skip
    return out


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


# ----------------------------------------------------------------------------------------------------------------------
# the compiled entry points: one kernel code, the same bits

SCENARIOS = {
    "convex, Cholesky test": lambda: (_convex(_rng(20), 300, 5), {"compute_lambda_min": False}),
    "convex, eigenvalues": lambda: (_convex(_rng(21), 300, 5), {}),
    "fallback": lambda: (_convex(_rng(22), 200, 12), {"max_iter": 1, "compute_lambda_min": False}),
    "mixed k = 3": lambda: (_mixed(_rng(23), 3), {}),
    "mixed k = 7, Cholesky": lambda: (_mixed(_rng(24), 7), {"compute_lambda_min": False}),
    "nonconvex k = 1..7": None,  # below
    "warm starts": lambda: (_convex(_rng(25), 300, 8), {"warm_start": _rng(26).integers(-1, 2, (300, 8))}),
    "unreachable tol": lambda: (_mixed(_rng(27), 4), {"tol": 1e-300, "on_failure": "flag"}),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_workspace_equals_the_compiled_batch_bit_for_bit(name):
    pytest.importorskip("numba")
    cases = (
        [(_indefinite(_rng(28, k), 150, k), {}) for k in range(1, 8)]
        if SCENARIOS[name] is None
        else [SCENARIOS[name]()]
    )
    for args, kw in cases:
        kw = {"on_failure": "flag", **kw}
        batch = dm.solve_box_qp(*args, backend="numba", **kw)
        _assert_bitwise(_workspace_solve(*args, **kw), batch)


@pytest.mark.parametrize("k", [3, 7])
def test_threads_and_block_size_do_not_change_a_bit(k, monkeypatch):
    pytest.importorskip("numba")
    H, f, lb, ub = _mixed(_rng(15, k), k, n=400)  # 700 problems
    ws = _rng(16, k).integers(-1, 2, f.shape)
    kw = {"backend": "numba", "warm_start": ws, "on_failure": "flag"}
    one = dm.solve_box_qp(H, f, lb, ub, threads=1, **kw)
    for threads, block in ((2, None), (2, 7), (3, 64), (1, 1)):
        if block is not None:
            monkeypatch.setattr(boxqp, "_block_size", lambda nb, t, kk, block=block: block)
        other = dm.solve_box_qp(H, f, lb, ub, threads=threads, **kw)
        _assert_bitwise(other, one)
        monkeypatch.undo()
    # shaped batches are the same problems
    kw["warm_start"] = ws.reshape(7, 100, k)
    shaped = dm.solve_box_qp(
        H.reshape(7, 100, k, k), f.reshape(7, 100, k), lb.reshape(7, 100, k), ub.reshape(7, 100, k), threads=2, **kw
    )
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(shaped, name).reshape(getattr(one, name).shape), getattr(one, name))


def test_block_size():
    # about four blocks per thread, at least ~2 ms of solves (100,000 / k^2 problems), at most 65,536 problems
    assert boxqp._block_size(100_000, 2, 3) == 12_500
    assert boxqp._block_size(10_000, 2, 3) == 11_111  # one block: no thread pool
    assert boxqp._block_size(10_000, 2, 12) == 1_250
    assert boxqp._block_size(10**8, 2, 3) == 65_536
    assert boxqp._block_size(10, 4, 50) == 40


def test_auto_and_numba_backends_use_the_compiled_kernel(monkeypatch):
    pytest.importorskip("numba")
    from dualmpc._numba import boxqp as FK

    calls = []
    kernel = FK.boxqp_range

    def counting(*args):
        calls.append(args[7] - args[6])  # a1 - a0
        return kernel(*args)

    monkeypatch.setattr(FK, "boxqp_range", counting)
    H, f, lb, ub = _convex(_rng(17), 20_000, 3, cond_scaling=False)
    auto = dm.solve_box_qp(H, f, lb, ub, threads=2)  # auto: the compiled path from 20,000 problems
    assert sum(calls) == 20_000
    numba = dm.solve_box_qp(H, f, lb, ub, backend="numba", threads=1)
    assert sum(calls) == 40_000
    _assert_bitwise(auto, numba)
    dm.solve_box_qp(H[:100], f[:100], lb[:100], ub[:100])  # auto, small: numpy
    assert sum(calls) == 40_000


# ----------------------------------------------------------------------------------------------------------------------
# BoxQPWorkspace: its own interface


@pytest.fixture
def numba_required():
    pytest.importorskip("numba")


def test_work_array_layout(numba_required):
    from dualmpc._numba import boxqp as FK

    for k in (1, 3, 12, 50):  # the int64 and int8 views of the work array lie after the float64 scratch, inside it
        size, o_int, o_byte = FK.single_layout(k)
        # float64 scratch: L, W (k x k), six vectors; int64: fidx, pidx, the problem list, iterations; int8: 2 k + 3
        assert o_int >= C.W_SCRATCH + 2 * k * k + 6 * k and o_byte >= 8 * (o_int + 2 * k + 2)
        assert 8 * size >= o_byte + 2 * k + 3
    assert "BoxQPWorkspace" in dm.__all__ and dm.BoxQPWorkspace is boxqp.BoxQPWorkspace


def test_workspace_warm_start_from_its_own_active_set(numba_required):
    H, f, lb, ub = _convex(_rng(9), 100, 10)
    ws = dm.BoxQPWorkspace(10)
    cold = _workspace_solve(H, f, lb, ub, compute_lambda_min=False)
    # as solve_box_qp(warm_start=cold.active), bit for bit
    sol = dm.solve_box_qp(H, f, lb, ub, warm_start=cold.active, backend="numba", compute_lambda_min=False)
    u = np.empty(10)
    for i in range(100):
        ws.solve(H[i], f[i], lb[i], ub[i])  # leaves problem i's active set in ws.active
        ws.solve(H[i], f[i], lb[i], ub[i], out=u, warm_start=ws.active)
        np.testing.assert_array_equal(u, sol.u[i])
        assert ws.iterations == sol.iterations[i] <= 2  # one face solve and the check that it is stable
        # the same minimiser as the cold start; one face solve instead of several: equal to rounding
        np.testing.assert_allclose(u, cold.u[i], rtol=0, atol=1e-13)
    assert np.mean(cold.iterations) > 2
    # another array (integer or float entries -1, 0, +1) is copied in, and the same start gives the same result
    for start in (cold.active[7].copy(), cold.active[7].astype(float), list(cold.active[7])):
        ws.solve(H[3], f[3], lb[3], ub[3])  # another active set in ws.active before each
        ws.solve(H[7], f[7], lb[7], ub[7], out=u, warm_start=start)
        np.testing.assert_array_equal(u, sol.u[7])
        assert ws.iterations == sol.iterations[7]
    with pytest.raises(dm.OutOfRangeError, match=r"warm_start: expected entries -1"):
        ws.solve(H[7], f[7], lb[7], ub[7], out=u, warm_start=cold.active[7].astype(float) * 3.0)
    # a warm start does not carry over: the next call without one is cold again
    ws.solve(H[3], f[3], lb[3], ub[3], out=u)
    assert ws.iterations == cold.iterations[3]


def test_workspace_warm_start_errors_and_no_leak_after_an_error(numba_required):
    H, f, lb, ub = _convex(_rng(10), 2, 4)
    ws = dm.BoxQPWorkspace(4)
    ws.solve(H[0], f[0], lb[0], ub[0])
    cold_iters = ws.iterations
    with pytest.raises(dm.ShapeError, match=r"warm_start: expected shape \(4,\), found \(5,\)"):
        ws.solve(H[0], f[0], lb[0], ub[0], warm_start=np.zeros(5))
    with pytest.raises(dm.InvalidTypeError, match="warm_start"):
        ws.solve(H[0], f[0], lb[0], ub[0], warm_start="all free")
    # a warm start given with a bad argument elsewhere is dropped with the failed call
    for bad in (np.zeros(5), np.zeros(4, dtype=np.float32), [0.0] * 4):
        with pytest.raises((dm.ShapeError, dm.InvalidTypeError)):
            ws.solve(H[0], bad, lb[0], ub[0], warm_start=ws.active)
        ws.solve(H[0], f[0], lb[0], ub[0])
        assert ws.iterations == cold_iters
    ws_checked = dm.BoxQPWorkspace(4, check=True)
    with pytest.raises(dm.NonFiniteError):
        ws_checked.solve(H[0], np.full(4, np.nan), lb[0], ub[0], warm_start=np.ones(4))
    ws_checked.solve(H[0], f[0], lb[0], ub[0])
    assert ws_checked.iterations == cold_iters


def test_workspace_reuse_across_different_problems_gives_fresh_results(numba_required):
    """One workspace for an interleaved sequence of convex and non-convex problems = one fresh workspace each."""
    H, f, lb, ub = _mixed(_rng(11), 5, n=40)
    shared = _workspace_solve(H, f, lb, ub, compute_lambda_min=False)
    for i in range(f.shape[0]):
        fresh = dm.BoxQPWorkspace(5)
        np.testing.assert_array_equal(fresh.solve(H[i], f[i], lb[i], ub[i]), shared.u[i])
        assert [getattr(fresh, n) for n in ("status", "path", "iterations")] == [
            getattr(shared, n)[i] for n in ("status", "path", "iterations")
        ]
        np.testing.assert_array_equal(fresh.active, shared.active[i])
    assert {dm.PATH_ENUMERATION, dm.PATH_ACTIVE_SET} <= set(shared.path.tolist())


def test_workspace_outputs(numba_required):
    H, f, lb, ub = _convex(_rng(12), 1, 3)
    H, f, lb, ub = H[0], f[0], lb[0], ub[0]
    ws = dm.BoxQPWorkspace(3)
    # before the first solve there is no solution
    assert ws.status == dm.STATUS_FAILED and not ws.certified and np.isnan(ws.kkt) and np.isnan(ws.objective)
    out = np.full(3, np.nan)
    assert ws.solve(H, f, lb, ub, out=out) is out
    a = ws.solve(H, f, lb, ub)
    b = ws.solve(H, f, lb, ub)
    assert a is not b and not np.shares_memory(a, b) and not np.shares_memory(a, out)  # new arrays without out
    np.testing.assert_array_equal(a, out)
    assert ws.certified and ws.convex and ws.k == 3
    assert ws.objective == pytest.approx(0.5 * a @ H @ a + f @ a, rel=1e-12, abs=1e-12)  # rounding of the terms
    assert ws.active is ws.active  # one array, overwritten by each solve
    assert repr(ws).startswith("BoxQPWorkspace(k=3")
    assert np.isnan(ws.lambda_min)  # compute_lambda_min=False by default


def test_workspace_docstring_example(numba_required):
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    globs = {"np": np, "BoxQPWorkspace": dm.BoxQPWorkspace, "STATUS_OPTIMAL": dm.STATUS_OPTIMAL}
    for test in finder.find(dm.BoxQPWorkspace, "BoxQPWorkspace", globs=globs):
        runner.run(test)
    assert runner.summarize(verbose=False).failed == 0


def _one(k=3):
    H, f, lb, ub = _convex(_rng(14, k), 1, k)
    return H[0], f[0], lb[0], ub[0]


@pytest.mark.parametrize(
    ("arg", "bad", "exc", "msg"),
    [
        ("H", np.eye(4), dm.ShapeError, r"H: expected shape \(3, 3\), found \(4, 4\)"),
        ("H", np.eye(3)[:2], dm.ShapeError, r"H: expected shape \(3, 3\), found \(2, 3\)"),
        ("H", np.ones(3), dm.ShapeError, r"H: expected shape \(3, 3\), found \(3,\)"),
        ("H", np.ones((1, 3, 3)), dm.ShapeError, r"H: expected shape \(3, 3\), found \(1, 3, 3\)"),
        ("f", np.zeros(4), dm.ShapeError, r"f: expected shape \(3,\), found \(4,\)"),
        ("f", np.zeros((3, 1)), dm.ShapeError, r"f: expected shape \(3,\), found \(3, 1\)"),
        ("lb", -np.ones(2), dm.ShapeError, r"lb: expected shape \(3,\), found \(2,\)"),
        ("ub", np.ones(5), dm.ShapeError, r"ub: expected shape \(3,\), found \(5,\)"),
        ("out", np.empty(4), dm.ShapeError, r"out: expected shape \(3,\), found \(4,\)"),
        ("out", np.empty((3, 1)), dm.ShapeError, r"out: expected shape \(3,\), found \(3, 1\)"),
        ("f", np.zeros(3, dtype=np.int64), dm.InvalidTypeError, "f: expected dtype float64, found int64"),
        ("H", np.eye(3, dtype=np.float32), dm.InvalidTypeError, "H: expected dtype float64, found float32"),
        ("ub", np.ones(3, dtype=complex), dm.InvalidTypeError, "ub: expected dtype float64, found complex128"),
        ("out", np.empty(3, dtype=np.float32), dm.InvalidTypeError, "out: expected dtype float64, found float32"),
        ("lb", [-1.0, -1.0, -1.0], dm.InvalidTypeError, "lb: expected a numpy.ndarray of float64.*found list"),
        ("H", 1.0, dm.InvalidTypeError, "H: expected a numpy.ndarray of float64.*found float"),
    ],
)
def test_workspace_wrong_shape_or_dtype_raises_naming_the_argument(arg, bad, exc, msg, numba_required):
    H, f, lb, ub = _one()
    args = {"H": H, "f": f, "lb": lb, "ub": ub, "out": np.empty(3)}
    args[arg] = bad
    ws = dm.BoxQPWorkspace(3)
    with pytest.raises(exc, match=msg):
        ws.solve(args["H"], args["f"], args["lb"], args["ub"], out=args["out"])


def _with(a, i, value):
    a = a.copy()
    a[i] = value
    return a


@pytest.mark.parametrize("nonconvex", [False, True])
def test_workspace_rejects_bad_data_without_check(nonconvex, numba_required):
    """The kernel's own checks: NaN data would otherwise pass the certificate."""
    H, f, lb, ub = _one()
    if nonconvex:
        H = H - 10.0 * np.eye(3)
    cases = [
        ((_with(H, (0, 1), np.nan), f, lb, ub), dm.NonFiniteError, r"H: expected finite values, found .*nan.* at index \(0, 1\)"),
        ((_with(H, (2, 2), np.inf), f, lb, ub), dm.NonFiniteError, r"H: expected finite values, found .*inf"),
        ((H, _with(f, 1, np.nan), lb, ub), dm.NonFiniteError, r"f: expected finite values, found .*nan.* at index \(1,\)"),
        ((H, _with(f, 0, -np.inf), lb, ub), dm.NonFiniteError, "f: expected finite values, found .*-inf"),
        ((H, f, _with(lb, 2, np.nan), ub), dm.OutOfRangeError, r"lb: expected numbers or \+-inf, found NaN"),
        ((H, f, lb, _with(ub, 0, np.nan)), dm.OutOfRangeError, r"ub: expected numbers or \+-inf, found NaN"),
        ((H, f, _with(lb, 1, 2.0), ub), dm.OutOfRangeError, "lb, ub: expected lb <= ub, found lb = 2 > ub = .* at index 1"),
        ((H, f, _with(lb, 0, np.inf), _with(ub, 0, np.inf)), dm.OutOfRangeError, "found an empty box"),
        ((H, f, _with(lb, 0, -np.inf), _with(ub, 0, -np.inf)), dm.OutOfRangeError, "found an empty box"),
    ]  # fmt: skip
    ws = dm.BoxQPWorkspace(3)
    out = np.zeros(3)
    for args, exc, msg in cases:
        with pytest.raises(exc, match=msg):
            ws.solve(*args, out=out)
        np.testing.assert_array_equal(out, 0.0)  # rejected before any solving
    assert ws.solve(H, f, lb, ub, out=out) is out and ws.certified  # and the workspace is still fine


def test_workspace_copies_other_memory_layouts(numba_required):
    H, f, lb, ub = _one(4)
    ref = dm.BoxQPWorkspace(4).solve(H, f, lb, ub)
    ws = dm.BoxQPWorkspace(4)
    ro = [np.array(a) for a in (H, f, lb, ub)]
    for a in ro:
        a.flags.writeable = False
    big = np.zeros((4, 8))
    big[:, ::2] = H
    layouts = [
        ro,  # read-only
        [np.asfortranarray(H), f, lb, ub],  # Fortran order (H is symmetric)
        [big[:, ::2], f, lb, ub],  # a strided view
        [H, np.broadcast_to(f, (4,)), lb, ub],  # a read-only broadcast view
    ]
    for args in layouts:
        np.testing.assert_array_equal(ws.solve(*args), ref)
    out = np.zeros(8)
    ws.solve(H, f, lb, ub, out=out[::2])  # a strided output is written through
    np.testing.assert_array_equal(out[::2], ref)


def test_workspace_check_true_validates_and_converts(numba_required):
    H, f, lb, ub = _one()
    ref = dm.BoxQPWorkspace(3).solve(H, f, lb, ub)
    ws = dm.BoxQPWorkspace(3, check=True)
    np.testing.assert_array_equal(ws.solve(H.tolist(), list(f), list(lb), tuple(ub)), ref)  # array_likes converted
    Ha = H.copy()
    Ha[0, 1] += 1e-3
    fn = f.copy()
    fn[1] = np.nan
    lbn = lb.copy()
    lbn[2] = np.nan
    cases = [
        ((Ha, f, lb, ub), dm.NotSymmetricError, "H: expected a symmetric matrix"),
        ((np.eye(4), f, lb, ub), dm.ShapeError, r"H: expected shape \(3, 3\), found \(4, 4\)"),
        ((np.ones((2, 3, 3)), f, lb, ub), dm.ShapeError, r"H: expected shape \(3, 3\), found \(2, 3, 3\)"),
        ((H, fn, lb, ub), dm.NonFiniteError, "f: expected finite values"),
        ((H, f[:2], lb, ub), dm.ShapeError, r"f: expected shape \(3,\), found \(2,\)"),
        ((H, f, lbn, ub), dm.OutOfRangeError, "lb: expected numbers or \\+-inf, found NaN"),
        ((H, f, lb, np.full(3, np.nan)), dm.OutOfRangeError, "ub: expected numbers or \\+-inf, found NaN"),
        ((H, f, ub, lb - 1.0), dm.OutOfRangeError, "lb, ub: expected lb <= ub, found lb = .* at index 0"),
        ((H, f, np.full(3, np.inf), np.full(3, np.inf)), dm.OutOfRangeError, "found an empty box"),
        ((H, f, lb, ["a", "b", "c"]), dm.InvalidTypeError, "ub: expected a real array"),
    ]
    for args, exc, msg in cases:
        with pytest.raises(exc, match=msg):
            ws.solve(*args)


@pytest.mark.parametrize(
    ("kw", "exc", "msg"),
    [
        ({"k": 0}, dm.OutOfRangeError, "k: expected an integer >= 1, found 0"),
        ({"k": 2.5}, dm.InvalidTypeError, "k: expected an integer"),
        ({"nonconvex": "convexify"}, dm.OutOfRangeError, "nonconvex: expected 'global' or 'raise'"),
        ({"on_failure": "warn"}, dm.OutOfRangeError, "on_failure: expected 'raise' or 'flag'"),
        ({"tol": 0.0}, dm.OutOfRangeError, "tol: expected a value > 0"),
        ({"pd_tol": -1.0}, dm.OutOfRangeError, "pd_tol: expected a value >= 0"),
        ({"max_iter": 0}, dm.OutOfRangeError, "max_iter: expected an integer >= 1"),
        ({"max_enum_size": 17}, dm.OutOfRangeError, "max_enum_size: expected an integer <= 16"),
        ({"compute_lambda_min": 1}, dm.InvalidTypeError, "compute_lambda_min: expected a bool, found int"),
        ({"check": "yes"}, dm.InvalidTypeError, "check: expected a bool, found str"),
    ],
)
def test_workspace_constructor_arguments_are_validated(kw, exc, msg, numba_required):
    kw = {"k": 3, **kw}
    with pytest.raises(exc, match=msg):
        dm.BoxQPWorkspace(**kw)
