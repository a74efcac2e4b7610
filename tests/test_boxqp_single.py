"""Tests of :class:`dualmpc.BoxQPWorkspace`, the single-problem entry point of the box-QP solver.

It runs the compiled kernel code of ``solve_box_qp(..., backend="numba")`` one problem per call, so it is compared
with that bit for bit (same options), with the numpy reference path to rounding, with DAQP (convex problems) and
with ``solve_box_qp(nonconvex="global")`` (non-convex problems).
"""

from __future__ import annotations

import doctest

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.qp import box as boxqp
from tests.helpers import daqp_box_qp as _daqp
from tests.helpers import indefinite_box_qps as _indefinite

pytest.importorskip("numba")

FIELDS = ("status", "path", "kkt", "lambda_min", "iterations")


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(20_240_4, spawn_key=key))


def _convex(rng, nb, k):
    """nb strictly convex box QPs: H = G G'/k + mu I, mu in [0.1, 1] (cond(H) <= ~100), mixed box widths.

    The unconstrained minimiser is scaled so that many, not all, bounds are active; 2 % of the variables are fixed
    (lb = ub).
    """
    G = rng.standard_normal((nb, k, k))
    H = G @ np.swapaxes(G, -1, -2) / k + rng.uniform(0.1, 1.0, (nb, 1, 1)) * np.eye(k)
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    f = rng.standard_normal((nb, k)) * rng.uniform(0.2, 3.0, (nb, 1))
    width = 10 ** rng.uniform(-1, 1, (nb, k))
    lb = -rng.uniform(0.0, 1.0, (nb, k)) * width
    ub = rng.uniform(0.0, 1.0, (nb, k)) * width
    ub = np.where(rng.random((nb, k)) < 0.02, lb, ub)
    return H, f, lb, ub


def _solve_all(ws, H, f, lb, ub, **kw):
    """Every problem of a batch through one workspace; returns u and the per-solve results, as arrays."""
    nb, k = f.shape
    u = np.empty((nb, k))
    res = {name: np.empty(nb) for name in (*FIELDS, "objective")}
    active = np.empty((nb, k), dtype=np.int8)
    for i in range(nb):
        got = ws.solve(H[i], f[i], lb[i], ub[i], out=u[i], **kw)
        assert got is u[i] or np.shares_memory(got, u[i])
        for name in res:
            res[name][i] = getattr(ws, name)
        active[i] = ws.active
    return u, res, active


def _assert_same_as_batch(u, res, active, sol):
    """The workspace's results are solve_box_qp(backend="numba")'s: the same kernel code, bit for bit."""
    np.testing.assert_array_equal(u, sol.u)
    for name in FIELDS:
        np.testing.assert_array_equal(res[name], getattr(sol, name), err_msg=name)
    np.testing.assert_array_equal(active, sol.active)
    # the objective: a loop in the kernel, einsum in solve_box_qp, at the same u: rounding of its terms only
    np.testing.assert_allclose(res["objective"], sol.objective, rtol=1e-12, atol=1e-12)


def test_work_array_layout():
    from dualmpc import _codes as C
    from dualmpc._numba import closed_loop as K

    for k in (1, 3, 12, 50):  # the int64 and int8 views of the work array lie after the float64 scratch, inside it
        size, o_int, o_byte = K.single_layout(k)
        assert o_int >= C.W_SCRATCH + 3 * k * k + 4 * k and o_byte >= 8 * (o_int + k) and 8 * size >= o_byte + 2 * k
    assert "BoxQPWorkspace" in dm.__all__ and dm.BoxQPWorkspace is boxqp.BoxQPWorkspace


# ----------------------------------------------------------------------------------------------------------------------
# convex problems


@pytest.mark.parametrize("k", [3, 12])
def test_convex_problems_equal_solve_box_qp_and_match_daqp(k):
    """1000 seeded convex problems of size k, one workspace for all of them."""
    H, f, lb, ub = _convex(_rng(1, k), 1000, k)
    ws = dm.BoxQPWorkspace(k)
    u, res, active = _solve_all(ws, H, f, lb, ub)
    _assert_same_as_batch(u, res, active, dm.solve_box_qp(H, f, lb, ub, backend="numba", compute_lambda_min=False))
    assert np.all(res["status"] == dm.STATUS_OPTIMAL) and np.all(res["kkt"] <= 1e-10)  # the certificate
    assert np.all(np.isnan(res["lambda_min"]))  # compute_lambda_min=False by default
    # the numpy reference path (LU where the kernel uses Cholesky): cond(H) <= ~100 and |u| <= 10, so the two face
    # solves agree to ~cond * eps * |u| ~ 2e-13; 1e-11 is rounding, a different active set moves u by far more
    ref = dm.solve_box_qp(H, f, lb, ub, backend="numpy")
    np.testing.assert_allclose(u, ref.u, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(res["path"], ref.path)
    np.testing.assert_array_equal(res["iterations"], ref.iterations)  # the same iteration visits the same faces
    np.testing.assert_array_equal(active, ref.active)
    # DAQP, an independent active-set solver: both exact on the same face, so 1e-8 (relative to 1 + |u|) is safe
    for i in range(1000):
        x = _daqp(H[i], f[i], lb[i], ub[i])
        np.testing.assert_array_less(np.abs(u[i] - x), 1e-8 * (1.0 + np.abs(x)))
    assert np.mean(active != 0) > 0.3  # the generator exercises the bounds


def test_compute_lambda_min_true_equals_the_default_of_solve_box_qp():
    H, f, lb, ub = _convex(_rng(2), 300, 5)
    ws = dm.BoxQPWorkspace(5, compute_lambda_min=True)
    u, res, active = _solve_all(ws, H, f, lb, ub)
    _assert_same_as_batch(u, res, active, dm.solve_box_qp(H, f, lb, ub, backend="numba"))
    assert np.all(res["lambda_min"] > 0)


def test_infinite_bounds_on_a_convex_problem():
    """Allowed as in solve_box_qp (which takes its numpy path for them): the same minimiser to rounding."""
    H, f, lb, ub = _convex(_rng(3), 50, 4)
    lb[:, 0] = -np.inf
    ub[:, 1] = np.inf
    lb[::2, 2], ub[::2, 2] = -np.inf, np.inf
    u, res, _ = _solve_all(dm.BoxQPWorkspace(4), H, f, lb, ub)
    ref = dm.solve_box_qp(H, f, lb, ub)
    np.testing.assert_allclose(u, ref.u, rtol=0, atol=1e-11)  # as in the convex test
    assert np.all(res["status"] == dm.STATUS_OPTIMAL)


def test_fallback_path_equals_solve_box_qp():
    """max_iter = 1 cuts the primal-dual iteration short, so the primal active-set fallback finishes."""
    H, f, lb, ub = _convex(_rng(4), 200, 12)
    ws = dm.BoxQPWorkspace(12, max_iter=1)
    u, res, active = _solve_all(ws, H, f, lb, ub)
    sol = dm.solve_box_qp(H, f, lb, ub, max_iter=1, backend="numba", compute_lambda_min=False)
    _assert_same_as_batch(u, res, active, sol)
    assert np.any(res["path"] == dm.PATH_FALLBACK) and np.all(res["status"] == dm.STATUS_OPTIMAL)


# ----------------------------------------------------------------------------------------------------------------------
# non-convex problems


def test_nonconvex_problems_equal_solve_box_qp_global():
    n_nonconvex = 0
    for k in range(1, 8):
        H, f, lb, ub = _indefinite(_rng(5, k), 150, k)
        ws = dm.BoxQPWorkspace(k)
        u, res, active = _solve_all(ws, H, f, lb, ub)
        _assert_same_as_batch(u, res, active, dm.solve_box_qp(H, f, lb, ub, backend="numba", compute_lambda_min=False))
        ref = dm.solve_box_qp(H, f, lb, ub, nonconvex="global", backend="numpy")
        nonconvex = ref.path == dm.PATH_ENUMERATION
        n_nonconvex += int(np.sum(nonconvex))
        np.testing.assert_array_equal(res["path"], ref.path)
        np.testing.assert_array_equal(res["status"], ref.status)
        assert np.all(res["status"][nonconvex] == dm.STATUS_GLOBAL) and np.all(res["kkt"] <= 1e-10)
        # the same vertex or face (a generic global minimiser is unique): the face solves agree to rounding, while a
        # different face moves u by O(0.1) for this data; objectives are O(1)
        np.testing.assert_allclose(u, ref.u, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res["objective"], ref.objective, rtol=0, atol=1e-10)
    assert n_nonconvex > 600  # the generator is mostly indefinite


def test_nonconvex_at_the_enumeration_limit():
    """k = 12 (3^12 faces each), the default max_enum_size: two problems, the same as solve_box_qp's kernel."""
    H, f, lb, ub = _indefinite(_rng(6), 2, 12)
    ws = dm.BoxQPWorkspace(12, compute_lambda_min=True)
    u, res, active = _solve_all(ws, H, f, lb, ub)
    _assert_same_as_batch(u, res, active, dm.solve_box_qp(H, f, lb, ub, backend="numba"))
    assert np.all(res["path"] == dm.PATH_ENUMERATION) and np.all(res["status"] == dm.STATUS_GLOBAL)
    assert np.all(res["lambda_min"] < 0)


def test_nonconvex_raise():
    H, f, lb, ub = _indefinite(_rng(7), 1, 3)
    H = H[0] - 5.0 * np.eye(3)  # clearly indefinite
    for lam in (False, True):  # the message gives lambda_min either way
        ws = dm.BoxQPWorkspace(3, nonconvex="raise", compute_lambda_min=lam)
        with pytest.raises(dm.NonConvexError, match=r"H: expected a positive definite Hessian.*found lambda_min = -"):
            ws.solve(H, f[0], lb[0], ub[0])
    Hc, fc, lbc, ubc = _convex(_rng(7), 1, 3)
    assert ws.solve(Hc[0], fc[0], lbc[0], ubc[0]) is not None and ws.certified  # a convex one still solves


def test_too_large_and_unbounded_nonconvex_problems_raise():
    H, f, lb, ub = _indefinite(_rng(8), 1, 13)
    with pytest.raises(dm.ProblemTooLargeError, match=r"max_enum_size = 12.*found k = 13"):
        dm.BoxQPWorkspace(13).solve(H[0], f[0], lb[0], ub[0])
    H4, f4, lb4, ub4 = _indefinite(_rng(8), 1, 4)
    with pytest.raises(dm.ProblemTooLargeError, match=r"max_enum_size = 3.*found k = 4"):
        dm.BoxQPWorkspace(4, max_enum_size=3).solve(H4[0], f4[0], lb4[0], ub4[0])
    Hn = -np.eye(2)
    with pytest.raises(dm.NonConvexError, match="lb, ub: expected finite bounds"):
        dm.BoxQPWorkspace(2).solve(Hn, np.zeros(2), np.array([-1.0, -np.inf]), np.ones(2))
    # a convex problem of any size needs no enumeration
    Hc, fc, lbc, ubc = _convex(_rng(8), 1, 20)
    dm.BoxQPWorkspace(20).solve(Hc[0], fc[0], lbc[0], ubc[0])


# ----------------------------------------------------------------------------------------------------------------------
# warm starts and reuse


def test_warm_start_from_its_own_active_set():
    H, f, lb, ub = _convex(_rng(9), 100, 10)
    ws = dm.BoxQPWorkspace(10)
    cold_u, cold, cold_active = _solve_all(ws, H, f, lb, ub)
    # as solve_box_qp(warm_start=cold.active), bit for bit
    sol = dm.solve_box_qp(H, f, lb, ub, warm_start=cold_active, backend="numba", compute_lambda_min=False)
    u = np.empty(10)
    for i in range(100):
        ws.solve(H[i], f[i], lb[i], ub[i])  # leaves problem i's active set in ws.active
        ws.solve(H[i], f[i], lb[i], ub[i], out=u, warm_start=ws.active)
        np.testing.assert_array_equal(u, sol.u[i])
        assert ws.iterations == sol.iterations[i] <= 2  # one face solve and the check that it is stable
        # the same minimiser as the cold start; one face solve instead of several: equal to rounding
        np.testing.assert_allclose(u, cold_u[i], rtol=0, atol=1e-13)
    assert np.mean(cold["iterations"]) > 2
    # another array (any integer or float signs) is copied in, and the same start gives the same result
    for start in (cold_active[7].copy(), cold_active[7].astype(float) * 3.0, list(cold_active[7])):
        ws.solve(H[3], f[3], lb[3], ub[3])  # another active set in ws.active before each
        ws.solve(H[7], f[7], lb[7], ub[7], out=u, warm_start=start)
        np.testing.assert_array_equal(u, sol.u[7])
        assert ws.iterations == sol.iterations[7]
    # a warm start does not carry over: the next call without one is cold again
    ws.solve(H[3], f[3], lb[3], ub[3], out=u)
    assert ws.iterations == cold["iterations"][3]


def test_warm_start_errors_and_no_leak_after_an_error():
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


def test_reuse_across_different_problems_gives_fresh_results():
    """One workspace for an interleaved sequence of convex and non-convex problems = one fresh workspace each."""
    Hc, fc, lbc, ubc = _convex(_rng(11), 40, 5)
    Hn, fn, lbn, ubn = _indefinite(_rng(11), 40, 5)
    H, f, lb, ub = (np.concatenate(p) for p in ((Hc, Hn), (fc, fn), (lbc, lbn), (ubc, ubn)))
    perm = _rng(11, 1).permutation(80)
    H, f, lb, ub = H[perm], f[perm], lb[perm], ub[perm]
    shared = dm.BoxQPWorkspace(5)
    u, res, active = _solve_all(shared, H, f, lb, ub)
    for i in range(80):
        fresh = dm.BoxQPWorkspace(5)
        np.testing.assert_array_equal(fresh.solve(H[i], f[i], lb[i], ub[i]), u[i])
        assert [getattr(fresh, n) for n in ("status", "path", "iterations")] == [
            res[n][i] for n in ("status", "path", "iterations")
        ]
        np.testing.assert_array_equal(fresh.active, active[i])
    assert {dm.PATH_ENUMERATION, dm.PATH_ACTIVE_SET} <= set(res["path"].tolist())


def test_outputs():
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


def test_docstring_example():
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    globs = {"np": np, "BoxQPWorkspace": dm.BoxQPWorkspace, "STATUS_OPTIMAL": dm.STATUS_OPTIMAL}
    for test in finder.find(dm.BoxQPWorkspace, "BoxQPWorkspace", globs=globs):
        runner.run(test)
    assert runner.summarize(verbose=False).failed == 0


# ----------------------------------------------------------------------------------------------------------------------
# certification


def test_uncertified_raises_or_is_flagged_as_solve_box_qp():
    tiny = 1e-300  # an unreachable certificate threshold: only exactly-zero residuals pass
    Hc, fc, lbc, ubc = _convex(_rng(13), 30, 4)
    Hn, fn, lbn, ubn = _indefinite(_rng(13), 30, 4)
    for H, f, lb, ub in ((Hc, fc, lbc, ubc), (Hn, fn, lbn, ubn)):
        ws = dm.BoxQPWorkspace(4, tol=tiny)
        sol = dm.solve_box_qp(H, f, lb, ub, tol=tiny, on_failure="flag", backend="numba", compute_lambda_min=False)
        failed = np.flatnonzero(sol.status == dm.STATUS_FAILED)
        assert failed.size
        with pytest.raises(dm.UncertifiedSolutionError, match=r"expected a certified solution.*found residual"):
            ws.solve(H[failed[0]], f[failed[0]], lb[failed[0]], ub[failed[0]])
        flagged = dm.BoxQPWorkspace(4, tol=tiny, on_failure="flag")
        u, res, active = _solve_all(flagged, H, f, lb, ub)
        _assert_same_as_batch(u, res, active, sol)  # the same status for every problem, failed or not
        ok = res["status"] != dm.STATUS_FAILED
        assert np.all(res["kkt"][ok] <= tiny)  # whatever is not flagged really meets the threshold
        flagged.solve(H[failed[0]], f[failed[0]], lb[failed[0]], ub[failed[0]])
        assert not flagged.certified
        with pytest.raises(dm.UncertifiedSolutionError):  # and solve_box_qp raises for the same problems
            dm.solve_box_qp(H, f, lb, ub, tol=tiny, backend="numba")


# ----------------------------------------------------------------------------------------------------------------------
# argument checks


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
def test_wrong_shape_or_dtype_raises_naming_the_argument(arg, bad, exc, msg):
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
def test_bad_data_is_rejected_without_check(nonconvex):
    """The kernel's own checks: NaN data would otherwise pass the certificate (numba's max drops NaN)."""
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


def test_other_memory_layouts_are_copied_not_rejected():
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


def test_check_true_validates_and_converts():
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
def test_constructor_arguments_are_validated(kw, exc, msg):
    kw = {"k": 3, **kw}
    with pytest.raises(exc, match=msg):
        dm.BoxQPWorkspace(**kw)
