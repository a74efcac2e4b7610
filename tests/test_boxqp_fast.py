"""Tests of :mod:`dualmpc._numba.boxqp`, the index-based batch kernel behind ``solve_box_qp(backend="numba")``.

References: DAQP (an independent active-set solver) and the numpy path of ``solve_box_qp`` for convex problems;
``method="enumerate"`` and the previous compiled kernel ``dualmpc._numba.closed_loop.boxqp_batch`` for the rest. The new
kernel performs the old one's floating-point operations in the same order, so against the old kernel (and hence
against :class:`dualmpc.BoxQPWorkspace`, which runs the old kernel's code) results are compared bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.qp import box as boxqp
from tests.helpers import indefinite_box_qps as _indefinite_box_qps

pytest.importorskip("numba")

from dualmpc._numba import boxqp as FK
from dualmpc._numba import closed_loop as K
from tests.helpers import daqp_box_qp as _daqp

ROOT_SEED = 20_250_4  # issue #4
FIELDS = ("u", "status", "path", "kkt", "lambda_min", "iterations", "active")


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(ROOT_SEED, spawn_key=key))


def _convex(rng, nb, k, *, cond_scaling=True):
    """nb strictly convex box QPs: H = D (G G'/k + mu I) D, mu in [1e-2, 1], D in [0.3, 3] for a third of them
    (cond(H) up to ~1e4); mixed box widths (1e-2 .. 10), about three quarters of the bounds active at the solution
    (|u| <= 10), 2 % of the variables fixed (lb = ub)."""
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


def _old_kernel(H, f, lb, ub, *, warm=None, want_lam=False, max_iter=None, force_enum=False, tol=1e-10):
    """``_kernels.boxqp_batch`` with solve_box_qp's defaults; returns a dict of its outputs (active by the rule of
    ``boxqp._state_from_u``, as ``_solve_numba`` computed it)."""
    nb, k = f.shape
    state = np.zeros((nb, k), np.int8) if warm is None else np.array(np.sign(warm), dtype=np.int8)
    mi = max(10, 2 * k) if max_iter is None else max_iter
    out = K.boxqp_batch(H, f, lb, ub, state, 1e-12, tol, mi, 12, want_lam, False, force_enum)
    u, status, path, kkt, lam, iters, code = out
    return {
        "u": u, "status": status, "path": path, "kkt": kkt, "lambda_min": lam, "iterations": iters, "code": code,
        "active": boxqp._state_from_u(u, lb, ub),
    }  # fmt: skip


def _assert_bitwise(sol, ref, fields=FIELDS):
    for name in fields:
        np.testing.assert_array_equal(getattr(sol, name), ref[name], err_msg=name)  # NaN == NaN here


def _mixed(rng, k, n=120):
    """Convex, indefinite and positive semidefinite singular problems, shuffled."""
    G = rng.standard_normal((n // 4, k, max(k - 1, 0)))
    Hs = G @ np.swapaxes(G, -1, -2)
    parts = [
        _convex(rng, n, k),
        _indefinite_box_qps(rng, n // 2, k),
        (0.5 * (Hs + np.swapaxes(Hs, -1, -2)), rng.standard_normal((n // 4, k)), -np.ones((n // 4, k)),
         np.ones((n // 4, k))),
    ]  # fmt: skip
    H, f, lb, ub = (np.concatenate([p[i] for p in parts]) for i in range(4))
    perm = rng.permutation(f.shape[0])
    return H[perm], f[perm], lb[perm], ub[perm]


# ----------------------------------------------------------------------------------------------------------------------
# convex problems: DAQP, the numpy path, the old kernel


@pytest.mark.parametrize(("k", "n"), [(1, 2000), (2, 2000), (3, 3000), (5, 2000), (12, 1200), (50, 20)])
def test_convex_problems_match_daqp_numpy_and_the_old_kernel(k, n):
    """10,220 seeded convex problems in all (k = 1, 2, 3, 5, 12 and a few at 50), one batched call per size."""
    H, f, lb, ub = _convex(_rng(1, k), n, k)
    sol = dm.solve_box_qp(H, f, lb, ub, backend="numba", compute_lambda_min=False)
    assert np.all(sol.status == dm.STATUS_OPTIMAL) and np.all(sol.kkt <= 1e-10)  # the certificate
    assert np.all(sol.path != dm.PATH_ENUMERATION)
    # the same floating-point operations as the old kernel: the same bits
    _assert_bitwise(sol, _old_kernel(H, f, lb, ub))
    np.testing.assert_allclose(sol.objective, boxqp._objective(H, f, sol.u), rtol=1e-12, atol=1e-12)  # loop vs einsum
    np.testing.assert_array_equal(sol.active, boxqp._state_from_u(sol.u, lb, ub))
    # the kernel's residual is kkt_residual's (the same formula; sums in another order)
    np.testing.assert_allclose(sol.kkt, dm.kkt_residual(H, f, lb, ub, sol.u), rtol=0, atol=1e-15)
    # the numpy path (LU where the kernel uses Cholesky, both with one refinement step): cond(H) <= ~1e4, |u| <= 10,
    # so the two face solves agree to ~cond * eps * |u| ~ 1e-11; a different face moves u by far more than 1e-8
    ref = dm.solve_box_qp(H, f, lb, ub, backend="numpy")
    np.testing.assert_allclose(sol.u, ref.u, rtol=0, atol=1e-8)
    np.testing.assert_array_equal(sol.status, ref.status)
    # DAQP, an independent active-set method: both exact on the same face, so 1e-8 (relative to 1 + |u|)
    for i in range(n):
        x = _daqp(H[i], f[i], lb[i], ub[i])
        np.testing.assert_array_less(np.abs(sol.u[i] - x), 1e-8 * (1.0 + np.abs(x)))
    if k > 1:
        assert 0.2 < np.mean(sol.active != 0) < 0.8  # the generator exercises the bounds and the interior


@pytest.mark.parametrize("k", [3, 5])
def test_compute_lambda_min_true_and_false(k):
    """With compute_lambda_min the eigenvalues decide convexity (and are returned); without, a Cholesky test."""
    H, f, lb, ub = _mixed(_rng(2, k), k)
    with_lam = dm.solve_box_qp(H, f, lb, ub, backend="numba")
    _assert_bitwise(with_lam, _old_kernel(H, f, lb, ub, want_lam=True))
    lam = np.linalg.eigvalsh(H)
    scale = np.maximum(1.0, np.max(np.abs(lam), axis=-1))
    # closed form (k = 3) or Jacobi rotations vs LAPACK: backward stable, so to ~eps * ||H|| (1e-10 is generous)
    np.testing.assert_array_less(np.abs(with_lam.lambda_min - lam[:, 0]), 1e-10 * scale)
    no_lam = dm.solve_box_qp(H, f, lb, ub, backend="numba", compute_lambda_min=False)
    assert np.all(np.isnan(no_lam.lambda_min))
    _assert_bitwise(no_lam, _old_kernel(H, f, lb, ub))
    # no eigenvalue near the convexity threshold here: the same verdicts, hence the same arithmetic
    for name in ("u", "status", "path", "kkt", "iterations"):
        np.testing.assert_array_equal(getattr(no_lam, name), getattr(with_lam, name), err_msg=name)


def test_fallback_path_max_iter_one():
    """max_iter = 1 stops the primal-dual iteration, so the primal active-set fallback finishes the problems."""
    H, f, lb, ub = _convex(_rng(3), 300, 12)
    sol = dm.solve_box_qp(H, f, lb, ub, max_iter=1, backend="numba", compute_lambda_min=False)
    assert np.sum(sol.path == dm.PATH_FALLBACK) > 100 and np.all(sol.status == dm.STATUS_OPTIMAL)
    _assert_bitwise(sol, _old_kernel(H, f, lb, ub, max_iter=1))
    np.testing.assert_allclose(sol.u, dm.solve_box_qp(H, f, lb, ub, backend="numpy").u, rtol=0, atol=1e-8)


# ----------------------------------------------------------------------------------------------------------------------
# warm starts


@pytest.mark.parametrize("k", [3, 8])
def test_warm_starts(k):
    H, f, lb, ub = _convex(_rng(4, k), 400, k)
    cold = dm.solve_box_qp(H, f, lb, ub, backend="numba")
    # from the solution's own active set: one face solve and the check that it is stable
    warm = dm.solve_box_qp(H, f, lb, ub, warm_start=cold.active, backend="numba")
    assert np.all(warm.iterations <= 2) and np.mean(warm.iterations) < np.mean(cold.iterations)
    np.testing.assert_allclose(warm.u, cold.u, rtol=0, atol=1e-12)  # the same final face, another path to it
    _assert_bitwise(warm, _old_kernel(H, f, lb, ub, warm=cold.active, want_lam=True))
    # from random active sets (any sign is taken as -1 / 0 / +1), batch-broadcast: the same minimiser, bit for bit
    # as the old kernel
    ws = _rng(5, k).integers(-3, 4, (400, k))
    sol = dm.solve_box_qp(H, f, lb, ub, warm_start=ws, backend="numba", compute_lambda_min=False)
    _assert_bitwise(sol, _old_kernel(H, f, lb, ub, warm=ws))
    np.testing.assert_allclose(sol.u, cold.u, rtol=0, atol=1e-8)  # a unique minimiser
    one = dm.solve_box_qp(H, f, lb, ub, warm_start=np.array([1] + [0] * (k - 1)), backend="numba")
    np.testing.assert_allclose(one.u, cold.u, rtol=0, atol=1e-8)
    with pytest.raises(dm.ShapeError, match=rf"warm_start: expected shape \(\.\.\., {k}\)"):
        dm.solve_box_qp(H, f, lb, ub, warm_start=np.zeros(k + 1), backend="numba")


# ----------------------------------------------------------------------------------------------------------------------
# non-convex problems, degenerate ones


@pytest.mark.parametrize("k", [1, 2, 3, 4, 6])
def test_nonconvex_problems_match_enumeration_and_the_old_kernel(k):
    H, f, lb, ub = _indefinite_box_qps(_rng(6, k), 200, k)
    sol = dm.solve_box_qp(H, f, lb, ub, backend="numba")
    lam = np.linalg.eigvalsh(H)
    nonconvex = lam[:, 0] <= 1e-12 * np.maximum(1.0, np.max(np.abs(lam), axis=-1))  # solve_box_qp's test
    assert np.sum(nonconvex) > 60  # about half for k = 1, most for larger k
    np.testing.assert_array_equal(sol.path == dm.PATH_ENUMERATION, nonconvex)
    np.testing.assert_array_equal(sol.status, np.where(nonconvex, dm.STATUS_GLOBAL, dm.STATUS_OPTIMAL))
    _assert_bitwise(sol, _old_kernel(H, f, lb, ub, want_lam=True))
    ref = dm.solve_box_qp(H, f, lb, ub, method="enumerate", backend="numpy")
    # global minima agree to rounding (objectives are O(1)); a wrong face would differ by far more
    np.testing.assert_allclose(sol.objective, ref.objective, rtol=0, atol=1e-10)
    np.testing.assert_allclose(sol.u, ref.u, rtol=0, atol=1e-8)  # generic data: a unique global minimiser
    # method="enumerate" on the compiled path, bit for bit as the old kernel's enumeration
    enum = dm.solve_box_qp(H, f, lb, ub, method="enumerate", backend="numba")
    _assert_bitwise(enum, _old_kernel(H, f, lb, ub, want_lam=True, force_enum=True))
    np.testing.assert_array_equal(enum.path, dm.PATH_ENUMERATION)
    np.testing.assert_array_equal(enum.status, np.where(nonconvex, dm.STATUS_GLOBAL, dm.STATUS_OPTIMAL))


def test_degenerate_problems():
    """Zero-curvature directions with bounds, active bounds with zero multipliers, lb == ub."""
    rng = _rng(7)
    # 1. H positive semidefinite of rank 1 and H = 0 (a linear program): minimum at a vertex or on an edge
    g = rng.standard_normal((50, 3))
    H = np.concatenate([g[:, :, None] * g[:, None, :], np.zeros((50, 3, 3))])
    f = rng.standard_normal((100, 3))
    lb, ub = -rng.uniform(0.5, 1.0, (100, 3)), rng.uniform(0.5, 1.0, (100, 3))
    sol = dm.solve_box_qp(H, f, lb, ub, backend="numba")
    assert np.all(sol.path == dm.PATH_ENUMERATION) and np.all(sol.status == dm.STATUS_GLOBAL)
    _assert_bitwise(sol, _old_kernel(H, f, lb, ub, want_lam=True))
    ref = dm.solve_box_qp(H, f, lb, ub, method="enumerate", backend="numpy")
    np.testing.assert_allclose(sol.objective, ref.objective, rtol=0, atol=1e-12)  # O(1) objectives, exact vertices
    np.testing.assert_array_equal(sol.u[50:], np.where(f[50:] > 0, lb[50:], ub[50:]))  # H = 0: the signs of f
    # 2. active bounds with zero multipliers: the unconstrained minimiser lies exactly on the box (H = I, f = -c)
    c = np.array([[1.0, -0.5, 0.25], [-1.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    Hi = np.broadcast_to(np.eye(3), (3, 3, 3))
    lbi, ubi = np.array([-1.0, -0.5, -2.0]), np.array([1.0, 1.0, 2.0])
    for warm in (None, np.array([1, -1, 0]), np.array([-1, 1, 1])):
        sol = dm.solve_box_qp(Hi, -c, lbi, ubi, warm_start=warm, backend="numba")
        assert np.all(sol.status == dm.STATUS_OPTIMAL) and np.all(sol.kkt == 0.0)
        np.testing.assert_array_equal(sol.u, c)  # exact: 1 * u = c in binary
        _assert_bitwise(sol, _old_kernel(np.ascontiguousarray(Hi), -c, np.tile(lbi, (3, 1)), np.tile(ubi, (3, 1)),
                                         warm=None if warm is None else np.tile(warm, (3, 1)), want_lam=True))  # fmt: skip
        np.testing.assert_allclose(sol.u, dm.solve_box_qp(Hi, -c, lbi, ubi, backend="numpy").u, rtol=0, atol=1e-15)
    # 3. lb == ub on every variable, on some, and on a non-convex problem
    H, f, lb, ub = _convex(_rng(8), 200, 4)
    ub[:, 1] = lb[:, 1]
    sol = dm.solve_box_qp(H, f, lb, ub, backend="numba")
    np.testing.assert_array_equal(sol.u[:, 1], lb[:, 1])  # copied, never computed
    assert np.all(sol.status == dm.STATUS_OPTIMAL)
    for i in range(0, 200, 10):
        np.testing.assert_array_less(np.abs(sol.u[i] - _daqp(H[i], f[i], lb[i], ub[i])), 1e-8)  # as above
    sol = dm.solve_box_qp(H, f, lb, lb, backend="numba")
    np.testing.assert_array_equal(sol.u, lb)
    assert np.all(sol.kkt == 0.0) and sol.certified
    Hn, fn, lbn, ubn = _indefinite_box_qps(_rng(9), 50, 3)
    ubn[:, 2] = lbn[:, 2]
    sol = dm.solve_box_qp(Hn, fn, lbn, ubn, backend="numba")
    _assert_bitwise(sol, _old_kernel(Hn, fn, lbn, ubn, want_lam=True))
    np.testing.assert_allclose(
        sol.objective, dm.solve_box_qp(Hn, fn, lbn, ubn, method="enumerate", backend="numpy").objective, atol=1e-10
    )  # as in the non-convex test


# ----------------------------------------------------------------------------------------------------------------------
# errors, on_failure, NaN


def test_nonconvex_raise_too_large_and_on_failure():
    H, f, lb, ub = _convex(_rng(10), 20, 3)
    H[7] = -H[7]
    for lam in (True, False):  # the message gives lambda_min either way (from numpy when the kernel used Cholesky)
        with pytest.raises(dm.NonConvexError, match=r"positive definite Hessian.*lambda_min = -[0-9].*for problem"):
            dm.solve_box_qp(H, f, lb, ub, nonconvex="raise", compute_lambda_min=lam, backend="numba")
    Hn, fn, lbn, ubn = _indefinite_box_qps(_rng(11), 3, 5)
    with pytest.raises(dm.ProblemTooLargeError, match=r"max_enum_size = 4.*found k = 5"):
        dm.solve_box_qp(Hn, fn, lbn, ubn, max_enum_size=4, backend="numba")
    with pytest.raises(dm.ProblemTooLargeError, match=r"max_enum_size = 4.*found k = 5"):
        Hc, fc, lbc, ubc = _convex(_rng(11), 3, 5)
        dm.solve_box_qp(Hc, fc, lbc, ubc, max_enum_size=4, method="enumerate", backend="numba")
    # an unreachable tol: raise by default, flag on request; the flagged status agrees with the residual
    tiny = 1e-300
    for args in (_convex(_rng(12), 100, 4), _indefinite_box_qps(_rng(13), 100, 4)):
        with pytest.raises(dm.UncertifiedSolutionError, match=r"expected a certified solution.*residual"):
            dm.solve_box_qp(*args, tol=tiny, backend="numba")
        sol = dm.solve_box_qp(*args, tol=tiny, on_failure="flag", backend="numba")
        assert not sol.certified and np.any(sol.status != dm.STATUS_FAILED)
        np.testing.assert_array_equal(sol.status == dm.STATUS_FAILED, sol.kkt > tiny)
        _assert_bitwise(sol, _old_kernel(*args, want_lam=True, tol=tiny))


def test_nan_and_inf_data_are_never_certified():
    """With validate=False nothing checks the data: the kernel's residual is NaN for NaN data and for infinite data
    (whose residual scale 1 + max|f| + max|Hu| is infinite), so such problems fail."""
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
    # no face qualifies (every objective NaN): u NaN (the old kernel left u = 0 there), failed
    Hn, fn, lbn, ubn = np.full((1, 1, 1), np.nan), np.zeros((1, 1)), -np.ones((1, 1)), np.ones((1, 1))
    sol = dm.solve_box_qp(Hn, fn, lbn, ubn, validate=False, on_failure="flag", backend="numba")
    assert sol.status[0] == dm.STATUS_FAILED and np.isnan(sol.kkt[0]) and np.isnan(sol.u[0, 0])
    # NaN bounds (solve_box_qp sends non-finite bounds to numpy; the kernel itself must still not certify them)
    out = _kernel_direct(H[:2], f[:2], np.where([[True, False, False]], np.nan, lb[:2]), ub[:2])
    np.testing.assert_array_equal(out["status"], dm.STATUS_FAILED)
    assert out["flags"] & FK.FLAG_FAILED


def _kernel_direct(H, f, lb, ub):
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


# ----------------------------------------------------------------------------------------------------------------------
# threads, blocks, wiring


@pytest.mark.parametrize("k", [3, 7])
def test_threads_and_block_size_do_not_change_a_bit(k, monkeypatch):
    H, f, lb, ub = _mixed(_rng(15, k), k, n=400)  # 700 problems
    ws = _rng(16, k).integers(-1, 2, f.shape)
    kw = {"backend": "numba", "warm_start": ws, "on_failure": "flag"}
    one = dm.solve_box_qp(H, f, lb, ub, threads=1, **kw)
    for threads, block in ((2, None), (2, 7), (3, 64), (1, 1)):
        if block is not None:
            monkeypatch.setattr(boxqp, "_block_size", lambda nb, t, kk, block=block: block)
        other = dm.solve_box_qp(H, f, lb, ub, threads=threads, **kw)
        for name in (*FIELDS, "objective"):
            np.testing.assert_array_equal(getattr(other, name), getattr(one, name), err_msg=f"{name} {threads} {block}")
        monkeypatch.undo()
    # shaped batches are the same problems
    kw["warm_start"] = ws.reshape(7, 100, k)
    shaped = dm.solve_box_qp(
        H.reshape(7, 100, k, k), f.reshape(7, 100, k), lb.reshape(7, 100, k), ub.reshape(7, 100, k), threads=2, **kw
    )
    for name in (*FIELDS, "objective"):
        np.testing.assert_array_equal(getattr(shaped, name).reshape(getattr(one, name).shape), getattr(one, name))


def test_block_size():
    # about four blocks per thread, at least ~2 ms of solves (100,000 / k^2 problems), at most 65,536 problems
    assert boxqp._block_size(100_000, 2, 3) == 12_500
    assert boxqp._block_size(10_000, 2, 3) == 11_111  # one block: no thread pool
    assert boxqp._block_size(10_000, 2, 12) == 1_250
    assert boxqp._block_size(10**8, 2, 3) == 65_536
    assert boxqp._block_size(10, 4, 50) == 40


def test_auto_and_numba_backends_use_the_new_kernel(monkeypatch):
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
    for name in (*FIELDS, "objective"):
        np.testing.assert_array_equal(getattr(auto, name), getattr(numba, name), err_msg=name)
    dm.solve_box_qp(H[:100], f[:100], lb[:100], ub[:100])  # auto, small: numpy
    assert sum(calls) == 40_000
