"""Tests of :mod:`dualmpc.qp.dense`: the dual active-set QP solver with general inequalities.

References: DAQP (a primal-dual active-set solver) and Clarabel (an interior-point solver), both independent of
this code; infeasibility certificates and KKT points are checked here with the tests' own arithmetic. Every
comparison runs on both backends (the numpy reference and the compiled kernel) and the single-problem workspace.
"""

from __future__ import annotations

import numpy as np
import pytest

from dualmpc import _codes as C
from dualmpc.exceptions import (
    NonConvexError,
    NonFiniteError,
    NotSymmetricError,
    OutOfRangeError,
    ShapeError,
    UncertifiedSolutionError,
)
from dualmpc.qp.box import solve_box_qp
from dualmpc.qp.dense import QPWorkspace, farkas_residual, qp_kkt_residual, solve_qp

BACKENDS = ("numpy", "numba")


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(20_250_7, spawn_key=key))


# ----------------------------------------------------------------------------------------------------------------------
# generators


def _hessians(rng, nb, k):
    """H = M M'/k + c I, c in [0.1, 1]: condition numbers up to a few hundred."""
    M = rng.standard_normal((nb, k, k))
    H = M @ np.swapaxes(M, -1, -2) / k + 10 ** rng.uniform(-1, 0, (nb, 1, 1)) * np.eye(k)
    return 0.5 * (H + np.swapaxes(H, -1, -2))


def _random(rng, nb, k, m):
    """Feasible (0 is feasible) random problems, with some infinite bounds."""
    H = _hessians(rng, nb, k)
    f = rng.standard_normal((nb, k)) * rng.uniform(0.5, 5.0, (nb, 1))
    lb = -rng.uniform(0.2, 2.0, (nb, k))
    ub = rng.uniform(0.2, 2.0, (nb, k))
    lb = np.where(rng.random((nb, k)) < 0.1, -np.inf, lb)
    ub = np.where(rng.random((nb, k)) < 0.1, np.inf, ub)
    G = rng.standard_normal((nb, m, k))
    h = rng.uniform(0.1, 1.0, (nb, m))
    return H, f, lb, ub, G, h


def _degenerate(rng, nb, k, m):
    """Problems with a known minimiser x* at which many constraints are active, several linearly dependent.

    Rows of G: independent active rows A0 (at most k // 2 + 1, some with zero multipliers), then, cycling, a
    nonnegative combination of A0 rows (active, dependent), a positive multiple of one (a duplicate), the
    equality-like partner ``-g'U <= -c`` of one, a zero row with ``h >= 0``, a redundant row (inactive). A fifth
    of the bounds is active at x*, some inactive ones infinite. ``f`` is set from the KKT conditions, so x* is the
    unique minimiser (H is positive definite).
    """
    H = _hessians(rng, nb, k)
    xs = rng.uniform(-1.0, 1.0, (nb, k))
    lb = xs - rng.uniform(0.2, 1.5, (nb, k))
    ub = xs + rng.uniform(0.2, 1.5, (nb, k))
    at_lb = rng.random((nb, k)) < 0.1
    at_ub = (rng.random((nb, k)) < 0.1) & ~at_lb
    lb = np.where(at_lb, xs, lb)
    ub = np.where(at_ub, xs, ub)
    lb = np.where(~at_lb & (rng.random((nb, k)) < 0.15), -np.inf, lb)
    ub = np.where(~at_ub & (rng.random((nb, k)) < 0.15), np.inf, ub)
    na = min(m, k // 2 + 1)
    G = np.zeros((nb, m, k))
    y = np.zeros((nb, m))
    A0 = rng.standard_normal((nb, na, k))
    G[:, :na] = A0
    y[:, :na] = np.where(rng.random((nb, na)) < 0.25, 0.0, rng.uniform(0.1, 2.0, (nb, na)))
    for j in range(na, m):
        kind = (j - na) % 5
        if kind == 0:
            w = rng.uniform(0.0, 1.0, (nb, na))
            G[:, j] = np.einsum("bi,bik->bk", w, A0)
        elif kind == 1:
            i = rng.integers(0, na, nb)
            G[:, j] = A0[np.arange(nb), i] * rng.uniform(0.5, 2.0, (nb, 1))
        elif kind == 2:
            i = rng.integers(0, na, nb)
            G[:, j] = -A0[np.arange(nb), i]
        elif kind == 3:
            G[:, j] = 0.0
        else:
            G[:, j] = rng.standard_normal((nb, k))
    h = np.einsum("bjk,bk->bj", G, xs)
    for j in range(na, m):
        kind = (j - na) % 5
        if kind == 3:
            h[:, j] = rng.uniform(0.0, 1.0, nb)
        elif kind == 4:
            h[:, j] += rng.uniform(0.1, 1.0, nb)
    zl = np.where(at_lb, rng.uniform(0.0, 2.0, (nb, k)), 0.0)
    zu = np.where(at_ub, rng.uniform(0.0, 2.0, (nb, k)), 0.0)
    f = -np.einsum("bij,bj->bi", H, xs) - np.einsum("bjk,bj->bk", G, y) + zl - zu
    return H, f, lb, ub, G, h, xs


def _interior(rng, nb, k, m):
    """The unconstrained minimiser is feasible (and strictly so): no constraint active."""
    H = _hessians(rng, nb, k)
    f = rng.standard_normal((nb, k)) * 0.1
    x0 = -np.linalg.solve(H, f[..., None])[..., 0]
    lb = x0 - rng.uniform(0.5, 2.0, (nb, k))
    ub = x0 + rng.uniform(0.5, 2.0, (nb, k))
    G = rng.standard_normal((nb, m, k))
    h = np.einsum("bjk,bk->bj", G, x0) + rng.uniform(0.1, 1.0, (nb, m))
    return H, f, lb, ub, G, h


def _batches(seed, n_groups, nb):
    """(kind, H, f, lb, ub, G, h, x*) batches of random sizes (k in 1..40, m up to 3k); x* None unless known."""
    rng = _rng(seed)
    for g in range(n_groups):
        k = int(rng.integers(1, 41))
        m = int(rng.integers(0, 3 * k + 1))
        kind = ("random", "degenerate", "interior")[g % 3]
        if kind == "random":
            yield kind, *_random(rng, nb, k, m), None
        elif kind == "degenerate":
            yield kind, *_degenerate(rng, nb, k, m)
        else:
            yield kind, *_interior(rng, nb, k, m), None


# ----------------------------------------------------------------------------------------------------------------------
# independent references


def _daqp(H, f, lb, ub, G, h):
    import daqp

    k = f.shape[0]
    m = h.shape[0]
    bu = np.minimum(np.concatenate([ub, h]), 1e30)
    bl = np.maximum(np.concatenate([lb, np.full(m, -np.inf)]), -1e30)
    x, _fval, exitflag, _info = daqp.solve(
        np.ascontiguousarray(H), np.ascontiguousarray(f), np.ascontiguousarray(G.reshape(m, k)), bu, bl,
        np.zeros(k + m, np.int32), primal_tol=1e-10,
    )  # fmt: skip
    assert exitflag == 1, exitflag
    return np.asarray(x)


def _clarabel(H, f, lb, ub, G, h):
    import clarabel
    import scipy.sparse as sp

    k = f.shape[0]
    fl, fu = np.isfinite(lb), np.isfinite(ub)
    A = np.concatenate([G.reshape(-1, k), -np.eye(k)[fl], np.eye(k)[fu]])
    b = np.concatenate([h, -lb[fl], ub[fu]])
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-13
    st.tol_ktratio = 1e-10
    st.max_iter = 500
    solver = clarabel.DefaultSolver(
        sp.csc_matrix(np.triu(H)), f, sp.csc_matrix(A), b, [clarabel.NonnegativeConeT(A.shape[0])], st
    )
    r = solver.solve()
    return np.asarray(r.x), str(r.status)


def _objective(H, f, u):
    return 0.5 * u @ H @ u + f @ u


def _compare(groups, backend, *, clarabel=True):
    """Solve every batch with ``backend``; compare each problem with DAQP and Clarabel. Returns the counts.

    ``clarabel=False`` leaves Clarabel out (DAQP and the constructed minimisers only).

    Degenerate problems (active constraints with zero multipliers, linearly dependent active rows) are where an
    interior-point method converges slowly in ``u`` (like the square root of its complementarity gap): Clarabel
    reaches 1e-7 .. 1e-3 there at its tightest tolerances (or stops at its iteration limit), so on them the second
    reference at 1e-8 in ``u`` is the constructed minimiser x* (exact by construction), and Clarabel, where it
    reports success, is held to 1e-8 in the objective only (which an interior-point method gets to the accuracy of
    its gap).
    """
    worst = {"daqp": 0.0, "clarabel": 0.0, "x*": 0.0, "clarabel_degenerate": 0.0}
    n = 0
    skipped = 0  # degenerate problems Clarabel did not solve to its tolerances (AlmostSolved, MaxIterations)
    for kind, H, f, lb, ub, G, h, xs in groups:
        s = solve_qp(H, f, lb, ub, G, h, backend=backend)
        assert np.all(s.status == C.STATUS_OPTIMAL)
        assert np.all(s.kkt <= 1e-10)
        for b in range(f.shape[0]):
            u = s.u[b]
            ju = _objective(H[b], f[b], u)
            x = _daqp(H[b], f[b], lb[b], ub[b], G[b], h[b])
            dev = np.max(np.abs(u - x) / (1.0 + np.abs(x)))
            jx = _objective(H[b], f[b], x)
            assert dev <= 1e-8 and abs(ju - jx) <= 1e-8 * (1.0 + abs(jx)), ("daqp", b, dev, ju, jx)
            worst["daqp"] = max(worst["daqp"], dev)
            if not clarabel:
                n += 1
                continue
            x, status = _clarabel(H[b], f[b], lb[b], ub[b], G[b], h[b])
            jx = _objective(H[b], f[b], x)
            dev = np.max(np.abs(u - x) / (1.0 + np.abs(x)))
            if kind == "degenerate":
                if status == "Solved":
                    assert abs(ju - jx) <= 1e-8 * (1.0 + abs(jx)), ("clarabel", b, ju, jx)
                    worst["clarabel_degenerate"] = max(worst["clarabel_degenerate"], dev)
                else:
                    skipped += 1
            else:
                assert status == "Solved", status
                assert dev <= 1e-8 and abs(ju - jx) <= 1e-8 * (1.0 + abs(jx)), ("clarabel", b, dev, ju, jx)
                worst["clarabel"] = max(worst["clarabel"], dev)
            if xs is not None:
                dev = np.max(np.abs(u - xs[b]) / (1.0 + np.abs(xs[b])))
                assert dev <= 1e-8, ("x*", b, dev)
                worst["x*"] = max(worst["x*"], dev)
            n += 1
    worst["clarabel_skipped"] = skipped
    return n, worst


# ----------------------------------------------------------------------------------------------------------------------
# agreement with the references


@pytest.mark.parametrize("backend", BACKENDS)
def test_agrees_with_daqp_and_clarabel(backend):
    n, _worst = _compare(_batches(1, 12, 20), backend)
    assert n == 240


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
def test_agrees_with_daqp_and_clarabel_10k(backend):
    # Clarabel (an interior-point method, ~5 ms a problem at k = 40) on the compiled backend's answers; the numpy
    # reference is held to DAQP and the constructed minimisers on the same 10^4 (and to the compiled answers to
    # rounding by the quick tests)
    n, worst = _compare(_batches(2, 250, 40), backend, clarabel=backend == "numba")
    assert n == 10_000
    print(f"{backend}: {n} problems, largest relative deviations in u: {worst}")


def test_degenerate_has_dependent_active_rows():
    """The degenerate generator does what it says: more active constraints at x* than linearly independent ones."""
    H, f, lb, ub, G, h, xs = _degenerate(_rng(3), 5, 6, 18)
    act = np.abs(np.einsum("bjk,bk->bj", G, xs) - h) <= 1e-12
    for b in range(5):
        rows = G[b][act[b] & np.any(G[b] != 0, axis=1)]
        assert rows.shape[0] > np.linalg.matrix_rank(rows)
    s = solve_qp(H, f, lb, ub, G, h)
    np.testing.assert_allclose(s.u, xs, rtol=0, atol=1e-9)


def test_backends_agree_to_rounding():
    for _kind, H, f, lb, ub, G, h, _xs in _batches(4, 6, 15):
        a = solve_qp(H, f, lb, ub, G, h, backend="numpy")
        b = solve_qp(H, f, lb, ub, G, h, backend="numba")
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-12 * (1 + np.max(np.abs(a.u))))
        np.testing.assert_allclose(a.objective, b.objective, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(a.kkt, b.kkt, rtol=0, atol=1e-13)


def test_multipliers_satisfy_kkt_independently():
    """The returned multipliers make the KKT conditions hold, checked with the tests' own arithmetic."""
    _kind, H, f, lb, ub, G, h, _xs = next(iter(_batches(5, 2, 30)))
    for backend in BACKENDS:
        s = solve_qp(H, f, lb, ub, G, h, backend=backend)
        stat = np.einsum("bij,bj->bi", H, s.u) + f - s.z_lb + s.z_ub + np.einsum("bji,bj->bi", G, s.y)
        assert np.max(np.abs(stat)) <= 1e-9
        assert np.all(s.z_lb >= 0) and np.all(s.z_ub >= 0) and np.all(s.y >= 0)
        slack = h - np.einsum("bij,bj->bi", G, s.u)
        assert np.min(slack) >= -1e-10
        assert np.max(np.abs(s.y * slack)) <= 1e-9
        # a perturbed answer is not certified
        assert np.all(qp_kkt_residual(H, f, lb, ub, G, h, s.u + 1e-6, s.z_lb, s.z_ub, s.y) > 1e-10)


# ----------------------------------------------------------------------------------------------------------------------
# infeasible problems


def _infeasible(rng, nb, k):
    """Infeasible problems of four kinds: a contradicting pair, a row against the box, a Farkas combination of
    three rows, a zero row with h < 0; each hidden among feasible random rows."""
    H = _hessians(rng, nb, k)
    f = rng.standard_normal((nb, k))
    lb = -rng.uniform(0.5, 1.0, (nb, k))
    ub = rng.uniform(0.5, 1.0, (nb, k))
    m = 6
    G = rng.standard_normal((nb, m, k))
    h = rng.uniform(0.5, 1.0, (nb, m))
    for b in range(nb):
        kind = b % 4
        if kind == 0:
            G[b, 4] = -G[b, 3]
            h[b, 4] = -h[b, 3] - 1.0
        elif kind == 1:
            g = G[b, 4]
            h[b, 4] = np.sum(np.where(g > 0, g * lb[b], g * ub[b])) - 0.5
        elif kind == 2:
            lam = rng.uniform(0.5, 1.0, 3)
            G[b, 5] = -lam @ G[b, 2:5]
            h[b, 5] = -lam @ h[b, 2:5] - 0.3
        else:
            G[b, 5] = 0.0
            h[b, 5] = -0.2
    return H, f, lb, ub, G, h


def _check_certificate(lb, ub, G, h, y, zl, zu):
    """The tests' own check that (y, zl, zu) proves infeasibility."""
    assert np.all(y >= 0) and np.all(zl >= 0) and np.all(zu >= 0)
    assert np.all(zl[~np.isfinite(lb)] == 0) and np.all(zu[~np.isfinite(ub)] == 0)
    r = G.T @ y - zl + zu
    size = np.sum(y * np.maximum(1.0, np.max(np.abs(G), axis=1))) + np.sum(zl) + np.sum(zu)
    assert size > 0
    assert np.max(np.abs(r)) <= 1e-10 * size
    fl, fu = zl > 0, zu > 0
    value = h @ y - lb[fl] @ zl[fl] + ub[fu] @ zu[fu]
    # no box point can satisfy y'G u <= y'h - ...: the residual times the box size is far below |value|
    assert value < -1e-6 * size


@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_problems_are_certified(backend):
    H, f, lb, ub, G, h = _infeasible(_rng(6), 40, 5)
    s = solve_qp(H, f, lb, ub, G, h, backend=backend)
    assert np.all(s.status == C.STATUS_INFEASIBLE)
    assert s.certified and not np.any(s.optimal)
    assert np.all(np.isnan(s.u))
    for b in range(40):
        _check_certificate(lb[b], ub[b], G[b], h[b], s.farkas_y[b], s.farkas_zl[b], s.farkas_zu[b])
    res, gap = farkas_residual(lb, ub, G, h, s.farkas_y, s.farkas_zl, s.farkas_zu)
    assert np.all(res <= 1e-10) and np.all(gap < 0)


def test_feasible_problem_never_infeasible_and_bad_certificate_refused():
    # a feasible equality-like pair: the dependent partner must not be read as a contradiction
    H, f = np.eye(2), np.array([-3.0, 0.0])
    G = np.array([[1.0, 1.0], [-1.0, -1.0]])
    h = np.array([1.0, -1.0])
    s = solve_qp(H, f, np.full(2, -np.inf), np.full(2, np.inf), G, h)
    assert s.status == C.STATUS_OPTIMAL
    np.testing.assert_allclose(s.u, [2.0, -1.0], atol=1e-12)
    # farkas_residual rejects a non-certificate
    res, gap = farkas_residual(
        np.full(2, -np.inf), np.full(2, np.inf), G, h, np.array([1.0, 1.0]), np.zeros(2), np.zeros(2)
    )
    assert not gap < -C.QP_FARKAS_GAP_TOL
    res, gap = farkas_residual(
        np.full(2, -np.inf), np.full(2, np.inf), G, h, np.array([1.0, 0.0]), np.zeros(2), np.zeros(2)
    )
    assert res > 1e-3


def test_workspace_reports_infeasible():
    H, f, lb, ub, G, h = _infeasible(_rng(7), 8, 4)
    ws = QPWorkspace(4, 6)
    for b in range(8):
        u = ws.solve(H[b], f[b], lb[b], ub[b], G[b], h[b])
        assert ws.status == C.STATUS_INFEASIBLE and np.all(np.isnan(u))
        _check_certificate(lb[b], ub[b], G[b], h[b], ws.y, ws.z_lb, ws.z_ub)


# ----------------------------------------------------------------------------------------------------------------------
# warm start, box case, workspace


@pytest.mark.parametrize("backend", BACKENDS)
def test_warm_start_reproduces_in_fewer_iterations(backend):
    H, f, lb, ub, G, h, _xs = _degenerate(_rng(8), 30, 12, 24)
    cold = solve_qp(H, f, lb, ub, G, h, backend=backend)
    warm = solve_qp(H, f, lb, ub, G, h, warm_start=cold.active, backend=backend)
    assert np.all(cold.iterations > 0)
    assert np.all(warm.iterations <= 1)
    assert np.all(warm.iterations < cold.iterations)
    np.testing.assert_allclose(warm.u, cold.u, rtol=0, atol=1e-11)
    # a warm start from a neighbouring problem's solution still lands on the right answer
    f2 = f + 0.05 * _rng(9).standard_normal(f.shape)
    a = solve_qp(H, f2, lb, ub, G, h, warm_start=cold.active, backend=backend)
    b = solve_qp(H, f2, lb, ub, G, h, backend=backend)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-10)
    assert np.mean(a.iterations) < np.mean(b.iterations)


@pytest.mark.parametrize("backend", BACKENDS)
def test_box_case_agrees_with_solve_box_qp(backend):
    rng = _rng(10)
    H = _hessians(rng, 50, 7)
    f = 3 * rng.standard_normal((50, 7))
    lb, ub = -rng.uniform(0.1, 1, (50, 7)), rng.uniform(0.1, 1, (50, 7))
    s = solve_qp(H, f, lb, ub, backend=backend)
    r = solve_box_qp(H, f, lb, ub, backend="numpy")
    np.testing.assert_allclose(s.u, r.u, rtol=0, atol=1e-10)
    np.testing.assert_allclose(s.active[..., :7], r.active)
    assert s.y.shape == (50, 0)


def test_workspace_equals_batch_bit_for_bit():
    """QPWorkspace runs the batch kernel's code: the same numbers, bit for bit."""
    for _kind, H, f, lb, ub, G, h, _xs in _batches(11, 3, 10):
        k, m = f.shape[1], h.shape[1]
        s = solve_qp(H, f, lb, ub, G, h, backend="numba")
        ws = QPWorkspace(k, m)
        for b in range(10):
            u = ws.solve(H[b], f[b], lb[b], ub[b], G[b], h[b])
            assert np.array_equal(u, s.u[b])
            assert np.array_equal(ws.y, s.y[b]) and np.array_equal(ws.z_lb, s.z_lb[b])
            assert np.array_equal(ws.active, s.active[b])
            assert ws.kkt == s.kkt[b] and ws.iterations == s.iterations[b] and ws.objective == s.objective[b]
            u2 = ws.solve(H[b], f[b], lb[b], ub[b], G[b], h[b], warm_start=ws.active)
            assert ws.iterations == 0
            np.testing.assert_allclose(u2, s.u[b], rtol=0, atol=1e-11)


def test_workspace_errors():
    ws = QPWorkspace(2, 1)
    H, f, lb, ub, G, h = np.eye(2), np.zeros(2), -np.ones(2), np.ones(2), np.ones((1, 2)), np.ones(1)
    with pytest.raises(ShapeError, match=r"G: expected shape \(1, 2\), found \(2, 2\)"):
        ws.solve(H, f, lb, ub, np.ones((2, 2)), h)
    with pytest.raises(ShapeError, match=r"h: expected shape \(1,\), found \(3,\)"):
        ws.solve(H, f, lb, ub, G, np.ones(3))
    with pytest.raises(OutOfRangeError, match="h: expected numbers or"):
        ws.solve(H, f, lb, ub, G, np.array([np.nan]))
    with pytest.raises(NonConvexError, match="lambda_min = -1"):
        ws.solve(-np.eye(2), f, lb, ub, G, h)
    with pytest.raises(OutOfRangeError, match="lb <= ub"):
        ws.solve(H, f, np.ones(2), -np.ones(2), G, h)
    u = ws.solve(H, f, lb, ub, G, h)  # still usable
    assert ws.status == C.STATUS_OPTIMAL and np.all(u == 0)


# ----------------------------------------------------------------------------------------------------------------------
# validation and failures


def test_validation_messages():
    H, f, lb, ub = np.eye(3), np.zeros(3), -np.ones(3), np.ones(3)
    G, h = np.ones((2, 3)), np.ones(2)
    with pytest.raises(ShapeError, match=r"G: expected shape \(\.\.\., m, k\) with k = 3, found \(2, 4\)"):
        solve_qp(H, f, lb, ub, np.ones((2, 4)), h)
    with pytest.raises(ShapeError, match=r"h: expected shape \(\.\.\., m\) with m = 2"):
        solve_qp(H, f, lb, ub, G, np.ones(3))
    with pytest.raises(OutOfRangeError, match=r"h: expected numbers or \+inf, found NaN"):
        solve_qp(H, f, lb, ub, G, np.array([1.0, np.nan]))
    with pytest.raises(OutOfRangeError, match=r"h: .*found -inf"):
        solve_qp(H, f, lb, ub, G, np.array([1.0, -np.inf]))
    with pytest.raises(NonFiniteError, match="G: expected finite values"):
        solve_qp(H, f, lb, ub, np.array([[1.0, np.inf, 0.0], [0.0, 0.0, 0.0]]), h)
    with pytest.raises(ShapeError, match="h: expected an array when G is given"):
        solve_qp(H, f, lb, ub, G, None)
    with pytest.raises(ShapeError, match="G: expected an array when h is given"):
        solve_qp(H, f, lb, ub, None, h)
    with pytest.raises(NotSymmetricError, match="H: expected a symmetric"):
        solve_qp(np.triu(np.ones((3, 3))), f, lb, ub, G, h)
    with pytest.raises(ShapeError, match=r"f: expected shape \(\.\.\., 3,\)"):
        solve_qp(H, np.zeros(2), lb, ub, G, h)
    with pytest.raises(OutOfRangeError, match="lb, ub: expected lb <= ub"):
        solve_qp(H, f, ub, lb, G, h)
    with pytest.raises(OutOfRangeError, match="lb: expected numbers or"):
        solve_qp(H, f, np.array([np.nan, 0, 0]), ub, G, h)
    with pytest.raises(ShapeError, match=r"H, f, lb, ub, G, h: .* found H \(2,\), f \(3,\)"):
        solve_qp(np.broadcast_to(H, (2, 3, 3)), np.zeros((3, 3)), lb, ub, G, h)
    with pytest.raises(ShapeError, match=r"warm_start: expected shape \(\.\.\., k \+ m\) = \(\.\.\., 5\)"):
        solve_qp(H, f, lb, ub, G, h, warm_start=np.zeros(3))
    with pytest.raises(OutOfRangeError, match="warm_start: expected entries 0 or 1 for the rows of G"):
        solve_qp(H, f, lb, ub, G, h, warm_start=[0, 0, 0, 0, -1])
    with pytest.raises(OutOfRangeError, match="nonconvex: expected 'global' or 'raise'"):
        solve_qp(H, f, lb, ub, G, h, nonconvex="local")  # type: ignore[arg-type]
    with pytest.raises(OutOfRangeError, match="node_limit"):
        solve_qp(H, f, lb, ub, G, h, node_limit=0)
    with pytest.raises(OutOfRangeError, match="gap_tol"):
        solve_qp(H, f, lb, ub, G, h, gap_tol=-1.0)
    with pytest.raises(OutOfRangeError, match="on_failure"):
        solve_qp(H, f, lb, ub, G, h, on_failure="ignore")  # type: ignore[arg-type]
    with pytest.raises(NonConvexError, match=r"H: expected a positive definite .* lambda_min = -2"):
        solve_qp(np.diag([1.0, -2.0, 1.0]), f, lb, ub, G, h, nonconvex="raise")
    # +inf in h leaves the row out; m = 0 is fine
    s = solve_qp(H, -5 * np.ones(3), lb, ub, G, np.array([np.inf, 0.5]))
    assert s.certified and np.all(np.isfinite(s.u))
    assert solve_qp(H, f, lb, ub, np.zeros((0, 3)), np.zeros(0)).y.shape == (0,)


@pytest.mark.parametrize("backend", BACKENDS)
def test_uncertified_raises_or_flags(backend):
    H, f, lb, ub, G, h, _xs = _degenerate(_rng(12), 4, 8, 16)
    with pytest.raises(UncertifiedSolutionError, match="expected a certified answer"):
        solve_qp(H, f, lb, ub, G, h, max_iter=1, backend=backend)
    s = solve_qp(H, f, lb, ub, G, h, max_iter=1, on_failure="flag", backend=backend)
    assert not s.certified and np.all(s.status == C.STATUS_FAILED)
    # an impossible tolerance: no answer certifies
    s = solve_qp(H, f, lb, ub, G, h, tol=1e-300, on_failure="flag", backend=backend)
    assert np.any(s.status == C.STATUS_FAILED)


def test_batch_broadcasting():
    rng = _rng(13)
    H = _hessians(rng, 1, 4)[0]
    f = rng.standard_normal((2, 3, 4))
    G = rng.standard_normal((5, 4))
    s = solve_qp(H, f, -np.ones(4), np.ones(4), G, np.ones(5))
    assert s.u.shape == (2, 3, 4) and s.y.shape == (2, 3, 5) and s.status.shape == (2, 3)
    one = solve_qp(H, f[1, 2], -np.ones(4), np.ones(4), G, np.ones(5))
    np.testing.assert_allclose(s.u[1, 2], one.u, rtol=0, atol=1e-14)


def test_workspace_docstring_example():
    import doctest

    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    globs = {"np": np, "QPWorkspace": QPWorkspace, "STATUS_OPTIMAL": C.STATUS_OPTIMAL}
    tests = finder.find(QPWorkspace, "QPWorkspace", globs=globs)
    assert sum(len(t.examples) for t in tests) >= 3
    for test in tests:
        runner.run(test)
    assert runner.summarize(verbose=False).failed == 0
