"""Tests of :mod:`dualmpc._numba`: the compiled (numba) backend against the numpy reference path.

The numpy path of :func:`dualmpc.solve_box_qp` and of the closed loop is the reference implementation; the
compiled kernels must take the same decisions (active sets, solver paths, convexity verdicts) and agree with it to
rounding. They are not bit-identical to it (Cholesky and Jacobi rotations there, LU and LAPACK's eigvalsh here),
so floating-point results are compared with tolerances, each stated beside its assertion; integer codes must be
equal. The compiled path itself must be bit-identical whatever the number of threads or the batch split.
"""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

import dualmpc as dm
from dualmpc.study.closed_loop import simulate_learning
from dualmpc.study.config import paper_config
from dualmpc.study.noise import LEARN_PHASE, episode_noise
from dualmpc.study.run import run_study
from dualmpc.study.spec import LearningSpec
from tests.helpers import indefinite_box_qps as _indefinite  # one generator for both modules
from tests.helpers import three_state_two_input_config as _custom_config

pytest.importorskip("numba")

FIELDS = ("u", "objective", "status", "path", "kkt", "lambda_min", "iterations", "active")


# ----------------------------------------------------------------------------------------------------------------------
# generators (finite bounds only: the compiled path needs them, solve_box_qp falls back to numpy otherwise)


def _convex(rng, nb, k):
    """nb strictly convex box QPs of size k: H = G G'/k + mu I, mu in [1e-2, 1], so cond(H) <= ~500.

    Mixed-width boxes (widths from 1e-3 to 1e2 within a problem) with most variables ending on a bound, and
    2 % of the variables fixed (lb = ub).
    """
    G = rng.standard_normal((nb, k, k))
    H = G @ np.swapaxes(G, -1, -2) / k + 10 ** rng.uniform(-2, 0, (nb, 1, 1)) * np.eye(k)
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    f = rng.standard_normal((nb, k)) * rng.uniform(0.1, 5.0, (nb, 1))
    width = 10 ** rng.uniform(-3, 2, (nb, k))
    lb = -rng.uniform(0.0, 1.0, (nb, k)) * width
    ub = rng.uniform(0.0, 1.0, (nb, k)) * width
    ub = np.where(rng.random((nb, k)) < 0.02, lb, ub)
    return H, f, lb, ub


def _psd_singular(rng, nb, k, r):
    """nb positive semidefinite box QPs of size k with rank(H) = r < k (r = 0: H = 0, a linear program)."""
    G = rng.standard_normal((nb, k, r))
    H = G @ np.swapaxes(G, -1, -2)
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    f = rng.standard_normal((nb, k))
    lb = -rng.uniform(0.1, 1.0, (nb, k))
    ub = rng.uniform(0.1, 1.0, (nb, k))
    return H, f, lb, ub


def _both(args, **kw):
    ref = dm.solve_box_qp(*args, backend="numpy", **kw)
    fast = dm.solve_box_qp(*args, backend="numba", **kw)
    return ref, fast


def _assert_agree(ref, fast, H, f):
    """The compiled solution is the reference one: same decisions, values equal to rounding."""
    # both solve the same face system (Cholesky vs LU, one refinement step each): the forward error is
    # <= cond(H_FF) * eps * |u| <= ~500 * 2.2e-16 * 1e2 ~ 1e-11 for these generators, so 1e-10 absolute
    # is rounding, while a different active set or vertex moves u by far more
    np.testing.assert_allclose(fast.u, ref.u, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(fast.status, ref.status)
    np.testing.assert_array_equal(fast.path, ref.path)
    np.testing.assert_array_equal(fast.active, ref.active)  # the same rule on u, whose bound entries are copied
    # the same primal-dual active-set iteration from the same start visits the same faces
    np.testing.assert_array_equal(fast.iterations, ref.iterations)
    # the certification threshold of solve_box_qp (observed ~1e-15 on both)
    assert np.all(ref.kkt <= 1e-10) and np.all(fast.kkt <= 1e-10)
    # eigenvalues of symmetric H are perturbed by at most ||dH||_2 (Weyl), and both eigensolvers are backward
    # stable (~eps ||H||_2): compare lambda_min to 1e-10 relative to max(1, ||H||_2)
    scale = np.maximum(1.0, np.max(np.abs(np.linalg.eigvalsh(H)), axis=-1))
    np.testing.assert_array_less(np.abs(fast.lambda_min - ref.lambda_min), 1e-10 * scale)
    # the same numpy formula at u's that agree to rounding; at a minimiser the objective is stationary along the
    # free variables and the bound ones are copied, so it agrees to the rounding of its own terms (eps * sum |terms|)
    au = np.abs(ref.u)
    terms = 0.5 * np.einsum("...i,...ij,...j->...", au, np.abs(H), au) + np.sum(np.abs(f) * au, axis=-1)
    np.testing.assert_array_less(np.abs(fast.objective - ref.objective), 1e-10 * (1.0 + terms))


# ----------------------------------------------------------------------------------------------------------------------
# solve_box_qp: numba vs numpy


def test_convex_batches_agree():
    rng = np.random.default_rng(900)
    n_active = n_total = 0
    for k in range(1, 21):
        H, f, lb, ub = _convex(rng, 100, k)
        ref, fast = _both((H, f, lb, ub))
        _assert_agree(ref, fast, H, f)
        assert np.all(fast.path != dm.PATH_ENUMERATION) and np.all(fast.status == dm.STATUS_OPTIMAL)
        n_active += int(np.sum(ref.active != 0))
        n_total += ref.active.size
    assert n_active / n_total > 0.5  # the generator exercises the bounds: most variables end on one


def test_indefinite_batches_agree():
    rng = np.random.default_rng(901)
    n_nonconvex = 0
    for k in range(1, 7):
        H, f, lb, ub = _indefinite(rng, 100, k)
        ref, fast = _both((H, f, lb, ub))
        _assert_agree(ref, fast, H, f)
        n_nonconvex += int(np.sum(fast.path == dm.PATH_ENUMERATION))
    assert n_nonconvex > 300  # most of them take the exact non-convex path


def test_psd_singular_batches_agree():
    """Singular H (lambda_min within rounding of 0) counts as non-convex on both paths and is enumerated."""
    rng = np.random.default_rng(902)
    for k in range(1, 7):
        for r in range(k):
            H, f, lb, ub = _psd_singular(rng, 40, k, r)
            ref, fast = _both((H, f, lb, ub))
            _assert_agree(ref, fast, H, f)
            np.testing.assert_array_equal(fast.path, dm.PATH_ENUMERATION)
            np.testing.assert_array_equal(fast.status, dm.STATUS_GLOBAL)


def test_method_enumerate_agrees():
    rng = np.random.default_rng(903)
    for k in range(1, 8):
        for gen in (_convex, _indefinite):
            H, f, lb, ub = gen(rng, 40, k)
            ref, fast = _both((H, f, lb, ub), method="enumerate")
            _assert_agree(ref, fast, H, f)
            np.testing.assert_array_equal(fast.path, dm.PATH_ENUMERATION)
            if gen is _convex:
                np.testing.assert_array_equal(fast.status, dm.STATUS_OPTIMAL)


def test_method_enumerate_convexity_verdict_uses_the_spectrum_scale():
    """lambda_min = 1e-11 with lambda_max = 1e3 is below pd_tol * max(1, |lambda|_max) = 1e-9: not convex.

    Regression: the compiled wrapper once judged convexity by lambda_min > pd_tol * max(1, |lambda_min|) under
    method="enumerate", labelling this problem "optimal" where the numpy path (and its own auto path) say "global".
    """
    rng = np.random.default_rng(904)
    Qm, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    H = Qm @ np.diag([1e-11, 1.0, 1e3]) @ Qm.T
    H = 0.5 * (H + H.T)
    args = (H, np.ones(3), -np.ones(3), np.ones(3))
    for method in ("enumerate", "auto"):
        ref, fast = _both(args, method=method)
        assert ref.status == fast.status == dm.STATUS_GLOBAL, method
        assert ref.path == fast.path == dm.PATH_ENUMERATION, method
        np.testing.assert_allclose(fast.u, ref.u, rtol=0, atol=1e-10)  # as in _assert_agree


def test_warm_start_agrees():
    rng = np.random.default_rng(905)
    H, f, lb, ub = _convex(rng, 200, 10)
    cold = dm.solve_box_qp(H, f, lb, ub, backend="numpy")
    for ws in (cold.active, rng.integers(-1, 2, (200, 10))):
        ref, fast = _both((H, f, lb, ub), warm_start=ws)
        _assert_agree(ref, fast, H, f)
    ref, fast = _both((H, f, lb, ub), warm_start=cold.active)
    assert np.all(fast.iterations <= 2)  # the solution's own active set: one face solve and the stability check


def test_fallback_path_agrees():
    """max_iter = 1 stops the batched active-set iteration, so every problem goes through the primal fallback."""
    rng = np.random.default_rng(906)
    H, f, lb, ub = _convex(rng, 100, 12)
    ref, fast = _both((H, f, lb, ub), max_iter=1)
    _assert_agree(ref, fast, H, f)
    assert np.any(fast.path == dm.PATH_FALLBACK)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_nonconvex_raise_and_too_large_raise_on_both(backend):
    rng = np.random.default_rng(907)
    H, f, lb, ub = _convex(rng, 5, 3)
    H[3] = -H[3]
    with pytest.raises(dm.NonConvexError, match=r"H: expected a positive definite Hessian.*lambda_min"):
        dm.solve_box_qp(H, f, lb, ub, nonconvex="raise", backend=backend)
    # above the enumeration size: branch and bound, the same on both backends
    Hn, fn, lbn, ubn = _indefinite(rng, 2, 13)
    sol = dm.solve_box_qp(Hn, fn, lbn, ubn, backend=backend)
    other = dm.solve_box_qp(Hn, fn, lbn, ubn, backend="numpy" if backend == "numba" else "numba")
    assert np.all(sol.path == dm.PATH_BNB) and sol.certified
    np.testing.assert_array_equal(sol.u, other.u)
    np.testing.assert_array_equal(sol.nodes, other.nodes)
    Hn, fn, lbn, ubn = _indefinite(rng, 2, 4)
    with pytest.raises(dm.ProblemTooLargeError, match=r"max_enum_size = 3.*k = 4"):
        dm.solve_box_qp(Hn, fn, lbn, ubn, max_enum_size=3, method="enumerate", backend=backend)


def test_on_failure_flag_with_an_unreachable_tol():
    """tol = 1e-300: only residuals that are exactly 0 certify.

    Whether a residual of a free variable rounds to exactly 0 depends on the order of the sums, so the two
    backends may flag different problems (and then run the fallback on different problems); that is a
    tolerance-boundary difference, not a different decision. What must agree: the minimisers, each backend's
    status against its own residual, and every problem whose solution has no free variable (residual exactly 0).
    """
    rng = np.random.default_rng(908)
    tiny = 1e-300
    for gen in (_convex, _indefinite):
        H, f, lb, ub = gen(rng, 200, 4)
        ref, fast = _both((H, f, lb, ub), tol=tiny, on_failure="flag")
        np.testing.assert_allclose(fast.u, ref.u, rtol=0, atol=1e-10)  # as in _assert_agree
        for sol in (ref, fast):
            assert not sol.certified
            np.testing.assert_array_equal(sol.status == dm.STATUS_FAILED, sol.kkt > tiny)
        all_bound = np.all(ref.active != 0, axis=-1)
        assert np.any(all_bound) and np.any(~all_bound)
        np.testing.assert_array_equal(ref.kkt[all_bound], 0.0)  # gradient signs right, bounds copied: exactly 0
        np.testing.assert_array_equal(fast.kkt[all_bound], 0.0)
        np.testing.assert_array_equal(fast.status[all_bound], ref.status[all_bound])
        np.testing.assert_array_equal(fast.path[all_bound], ref.path[all_bound])
        # where the verdicts differ, both residuals are rounding (the default tol certifies them)
        differ = fast.status != ref.status
        assert np.all(ref.kkt[differ] <= 1e-15) and np.all(fast.kkt[differ] <= 1e-15)
        # enumeration or not is decided by convexity, before tol matters (active set vs fallback is decided by tol)
        np.testing.assert_array_equal(fast.path == dm.PATH_ENUMERATION, ref.path == dm.PATH_ENUMERATION)


def test_compute_lambda_min_false():
    """Convexity by a Cholesky factorisation instead of Jacobi: lambda_min is NaN, the solution is unchanged."""
    rng = np.random.default_rng(909)
    for gen, k in ((_convex, 8), (_indefinite, 4), (_convex, 20)):
        H, f, lb, ub = gen(rng, 100, k)
        ref = dm.solve_box_qp(H, f, lb, ub, backend="numpy")
        with_lam = dm.solve_box_qp(H, f, lb, ub, backend="numba")
        nolam = dm.solve_box_qp(H, f, lb, ub, backend="numba", compute_lambda_min=False)
        assert np.all(np.isnan(nolam.lambda_min)) and not np.any(np.isnan(with_lam.lambda_min))
        # the same convexity verdict here (no lambda_min near pd_tol), hence the same arithmetic: bit-identical
        for name in ("u", "status", "path", "kkt", "iterations", "active"):
            np.testing.assert_array_equal(getattr(nolam, name), getattr(with_lam, name), err_msg=name)
        np.testing.assert_allclose(nolam.u, ref.u, rtol=0, atol=1e-10)  # as in _assert_agree
        np.testing.assert_array_equal(nolam.status, ref.status)
        np.testing.assert_array_equal(nolam.path, ref.path)


# ----------------------------------------------------------------------------------------------------------------------
# the compiled path: invariance to threads and batching


def _mixed_batch(rng, k):
    parts = [_convex(rng, 150, k), _indefinite(rng, 150, k), _psd_singular(rng, 30, k, k - 1)]
    H, f, lb, ub = (np.concatenate([p[i] for p in parts]) for i in range(4))
    perm = rng.permutation(f.shape[0])
    return H[perm], f[perm], lb[perm], ub[perm]


@pytest.mark.parametrize("k", [1, 5, 9])
def test_compiled_path_is_invariant_to_threads_and_batch_split(k):
    """Each problem is solved on its own (no shared state), so neither threads nor the split change a bit."""
    rng = np.random.default_rng(910 + k)
    H, f, lb, ub = _mixed_batch(rng, k)
    ws = rng.integers(-1, 2, f.shape)
    kw = {"backend": "numba", "warm_start": ws}
    one = dm.solve_box_qp(H, f, lb, ub, threads=1, **kw)
    two = dm.solve_box_qp(H, f, lb, ub, threads=2, **kw)
    cuts = np.sort(rng.choice(np.arange(1, f.shape[0]), 6, replace=False))
    pieces = [
        dm.solve_box_qp(H[a:b], f[a:b], lb[a:b], ub[a:b], threads=1, backend="numba", warm_start=ws[a:b])
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, f.shape[0]], strict=True)
    ]
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(two, name), getattr(one, name), err_msg=name)
        whole = np.concatenate([getattr(p, name) for p in pieces])
        np.testing.assert_array_equal(whole, getattr(one, name), err_msg=name)
    # the same problems laid out as a (.., .., k) batch
    shaped = dm.solve_box_qp(
        H.reshape(11, 30, k, k), f.reshape(11, 30, k), lb.reshape(11, 30, k), ub.reshape(11, 30, k),
        threads=2, backend="numba", warm_start=ws.reshape(11, 30, k),
    )  # fmt: skip
    np.testing.assert_array_equal(shaped.u.reshape(-1, k), one.u)
    np.testing.assert_array_equal(shaped.status.reshape(-1), one.status)


# ----------------------------------------------------------------------------------------------------------------------
# the closed loop and the study: numba vs numpy


def _assert_datasets_agree(ref: xr.Dataset, fast: xr.Dataset) -> None:
    assert set(fast.data_vars) == set(ref.data_vars)
    for name in ref.data_vars:
        a, b = ref[name].values, fast[name].values
        assert a.shape == b.shape, name
        if a.dtype.kind in "iub":
            np.testing.assert_array_equal(b, a, err_msg=name)  # solver path codes: the same decisions
            continue
        np.testing.assert_array_equal(np.isnan(b), np.isnan(a), err_msg=name)
        if np.all(np.isnan(a)):
            continue  # e.g. a summary statistic undefined for so short a run
        if name == "kkt_max":
            # residuals are rounding (~1e-16) on both, not comparable to each other; both are certified
            assert np.nanmax(a) <= 1e-10 and np.nanmax(b) <= 1e-10
            continue
        # Each step adds rounding of ~1e-13 (other summation orders, Cholesky vs LU, Jacobi vs LAPACK) and the
        # closed loop and the belief update carry it forward over the steps (observed <= ~1e-12 of each
        # variable's scale); a different decision (active set, vertex of the box) changes a trace by 1e-3 or
        # more. 1e-9 of the variable's largest magnitude separates the two. Variables that shrink by orders of
        # magnitude (Sigma, down to ~1e-5; G, a finite-difference ratio divided by eps ||Sigma||_F, so its
        # rounding grows as ||Sigma||_F shrinks) are thereby compared relative to their scale, not entrywise.
        scale = np.nanmax(np.abs(a))
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9 * scale, err_msg=name)


CONFIGS = {
    "paper": lambda: paper_config().replace(steps=30, episodes=3),
    "custom_3x2": lambda: _custom_config(steps=30, episodes=3, alpha=1.0),
    "joseph": lambda: paper_config().replace(steps=30, episodes=3, belief_form="joseph"),
    "clip": lambda: paper_config().replace(steps=30, episodes=3, nonconvex="clip"),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_run_study_numba_matches_numpy(name):
    cfg = CONFIGS[name]()
    ref = run_study(cfg, backend="numpy")
    fast = run_study(cfg, backend="numba")
    assert ref.attrs["backend"] == "numpy" and fast.attrs["backend"] == "numba"
    _assert_datasets_agree(ref, fast)
    paths = fast["qp_path_dual"].values[:, :, :-1]
    if name == "clip":
        # clipping alpha keeps every dual QP convex
        assert np.all(paths != dm.PATH_ENUMERATION)
        # at (1 + eps) Sigma the policy clips again (H_w scales by 1 + eps), so a clipped step has the same QP and
        # the same input: the kernel once reused the clipped alpha of Sigma there, and u_dual_eps drifted by O(1)
        system, cost, s = cfg.system.build(), cfg.cost.build(), cfg.study
        Theta = dm.mat(ref["theta_hat"].values[:, :, :-1], system.n)
        a_max = dm.max_alpha_hessian(
            Theta[..., : system.n], Theta[..., system.n :], ref["Sigma"].values[:, :, :-1],
            Q=cost.Q, R=cost.R, P=cost.P, N=cost.N, sigma_w2=system.sigma_w2,
        )  # fmt: skip
        clipped = 0.9 * a_max < 0.99 * s.alpha  # clip_fraction * a_max below alpha, with a margin
        assert np.any(clipped) and np.any(~clipped)
        for ds in (ref, fast):
            du = ds["u_dual_eps"].values[:, :, :-1] - ds["u_dual"].values[:, :, :-1]
            # the two QPs differ by rounding of the clipped alpha (~1e-16 relative) times cond(H) (~1e4)
            np.testing.assert_allclose(du[clipped], 0.0, rtol=0, atol=1e-10)
    else:
        # the comparison covers both the exact non-convex path and the convex one
        assert np.any(paths == dm.PATH_ENUMERATION) and np.any(paths == dm.PATH_ACTIVE_SET)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_run_study_nonconvex_raise_with_the_papers_alpha(backend):
    cfg = paper_config().replace(steps=5, episodes=2, nonconvex="raise")
    with pytest.raises(dm.NonConvexError, match=r"alpha: expected alpha below .*alpha = 1"):
        run_study(cfg, backend=backend)


def test_information_form_runs_on_numpy():
    """The kernels implement the covariance and Joseph forms only; belief_form="information" uses numpy silently."""
    cfg = paper_config().replace(steps=10, episodes=2, belief_form="information")
    fast = run_study(cfg, backend="numba")
    assert fast.attrs["backend"] == "numpy"
    ref = run_study(cfg, backend="numpy")
    for name in ref.data_vars:
        np.testing.assert_array_equal(fast[name].values, ref[name].values, err_msg=name)  # the very same code


def test_run_study_threads_do_not_change_a_bit():
    cfg = paper_config().replace(steps=25, episodes=3)
    one = run_study(cfg, backend="numba", threads=1)
    for threads in (2, 4):
        other = run_study(cfg, backend="numba", threads=threads)
        assert set(other.data_vars) == set(one.data_vars)
        for name in one.data_vars:
            np.testing.assert_array_equal(other[name].values, one[name].values, err_msg=f"{name}, threads={threads}")


def test_store_belief_false_drops_only_the_belief_traces():
    cfg = paper_config().replace(steps=20, episodes=3)
    system, cost = cfg.system.build(), cfg.cost.build()
    theta0, Sigma0 = cfg.prior.build(system)
    s = cfg.study
    spec = LearningSpec(
        system=system, cost=cost, theta0=theta0, Sigma0=Sigma0, x0=np.asarray(s.x0, dtype=float),
        alpha=s.alpha, eps=s.eps,
    )  # fmt: skip
    noise = episode_noise(s.seed, np.arange(s.episodes), s.steps, system.n, system.sigma_w2, phase=LEARN_PHASE)
    full = simulate_learning(spec, noise, backend="numba", store_belief=True)
    lean = simulate_learning(spec, noise, backend="numba", store_belief=False)
    assert set(full) - set(lean) == {"theta_hat", "Sigma"} and set(lean) <= set(full)
    for key, val in lean.items():
        np.testing.assert_array_equal(val, full[key], err_msg=key)  # the same kernel, only the stores skipped
    # and the full run is the reference's
    ref = simulate_learning(spec, noise, backend="numpy")
    assert set(ref) == set(full)
    scale = np.max(np.abs(ref["Sigma"]))
    np.testing.assert_allclose(full["Sigma"], ref["Sigma"], rtol=1e-9, atol=1e-9 * scale)  # as in the study test
    np.testing.assert_allclose(full["theta_hat"], ref["theta_hat"], rtol=1e-9, atol=1e-9)  # theta is O(1)


def test_nan_data_is_never_certified_by_the_compiled_residual():
    from dualmpc._numba import boxqp as FK

    def residual(H, f, lb, ub, u):  # the kernels' residual of problem 0 of a one-problem batch
        hu = np.empty(3)
        FK._matvec(H[None], 0, 3, u, hu)
        return FK._residual(f[None], lb[None], ub[None], 0, 3, u, hu)

    eye = np.eye(3)
    ones = np.ones(3)
    assert residual(eye, -ones, -ones, ones, ones) == 0.0  # u = 1 is the exact solution
    for name in ("H", "f", "lb", "ub", "u"):
        args = {"H": eye.copy(), "f": -ones.copy(), "lb": -ones.copy(), "ub": ones.copy(), "u": ones.copy()}
        arr = args[name]
        arr.flat[1] = np.nan
        r = residual(args["H"], args["f"], args["lb"], args["ub"], args["u"])
        assert np.isnan(r), name  # numba's max(0.0, nan) is 0.0: the residual must not drop it


SPECIALISED = {
    **CONFIGS,  # joseph and clip share the paper's sizes: one specialised compilation for three configs
    "paper_all_kernel_methods": lambda: paper_config().replace(
        steps=30, episodes=3, methods=["dual", "ce", "oracle", "ce_excite", "thompson"]
    ),
}


@pytest.mark.parametrize("name", list(SPECIALISED))
def test_size_specialised_kernels_give_the_same_numbers_bit_for_bit(name, monkeypatch):
    """The kernels compiled for the system's sizes (loops unrolled, helpers inlined) are the same arithmetic."""
    from dualmpc._numba import closed_loop as K

    ran: list[str] = []  # which kernels each run used: the comparison must not be of a kernel with itself
    for attr in ("learn_kernel", "learn_kernel_fixed", "post_kernel", "post_kernel_fixed"):
        real = getattr(K, attr)
        monkeypatch.setattr(K, attr, lambda *a, _r=real, _n=attr: (ran.append(_n), _r(*a))[1])
    cfg = SPECIALISED[name]()
    generic = run_study(cfg, backend="numba", specialize=False)
    assert set(ran) == {"learn_kernel", "post_kernel"}
    ran.clear()
    fixed = run_study(cfg, backend="numba", specialize=True)
    assert set(ran) == {"learn_kernel_fixed", "post_kernel_fixed"}
    assert set(fixed.data_vars) == set(generic.data_vars)
    for var in generic.data_vars:
        np.testing.assert_array_equal(fixed[var].values, generic[var].values, err_msg=var)
    if name == "paper":  # the summary form too, chunk by chunk with the next chunk's noise drawn meanwhile
        a = run_study(cfg.replace(episodes=5), backend="numba", summary=True, chunk_episodes=2, specialize=False)
        b = run_study(cfg.replace(episodes=5), backend="numba", summary=True, chunk_episodes=2, specialize=True)
        for var in a.data_vars:
            np.testing.assert_array_equal(b[var].values, a[var].values, err_msg=var)


def test_specialised_kernels_are_chosen_for_large_studies_only(monkeypatch):
    from dualmpc._numba import closed_loop as K
    from dualmpc.study import kernels as CL  # SPECIALIZE_WORK lives there since the study split

    used: list[str] = []
    for attr in ("learn_kernel", "learn_kernel_fixed", "post_kernel", "post_kernel_fixed"):
        real = getattr(K, attr)
        monkeypatch.setattr(K, attr, lambda *a, _r=real, _n=attr: (used.append(_n), _r(*a))[1])
    cfg = paper_config().replace(steps=10, episodes=2)  # 60 item-steps
    monkeypatch.setattr(CL, "SPECIALIZE_WORK", 61)
    run_study(cfg, backend="numba")
    assert set(used) == {"learn_kernel", "post_kernel"}
    used.clear()
    monkeypatch.setattr(CL, "SPECIALIZE_WORK", 60)  # the whole study's size decides, also in chunks
    run_study(cfg, backend="numba", summary=True, chunk_episodes=1)
    assert set(used) == {"learn_kernel_fixed", "post_kernel_fixed"}
    with pytest.raises(dm.InvalidTypeError, match=r"^specialize: expected a bool or None, found str"):
        run_study(cfg, backend="numba", specialize="yes")  # type: ignore[arg-type]


def test_the_kernels_write_every_per_step_scalar_of_the_schema():
    # the compiled path's slot map names exactly the closed loop's per-step outputs, in the same order
    from dualmpc import _codes as C
    from dualmpc.results.schema import STEP_SCALARS
    from dualmpc.study.kernels import _SCALAR_NAMES

    assert tuple(name for name, _ in _SCALAR_NAMES) == STEP_SCALARS
    assert len({getattr(C, slot) for _, slot in _SCALAR_NAMES}) == len(STEP_SCALARS)
