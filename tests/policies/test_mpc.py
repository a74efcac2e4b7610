"""Tests of :mod:`dualmpc.policies.mpc`: CE (eq. (10)), dual (eq. (22)) and oracle MPC, and make_policy."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest

import dualmpc as dm
import dualmpc.policies.mpc


def _riccati_plan(A, B, Q, R, P, N, x0):
    """Finite-horizon LQR by the backward Riccati recursion: P_N = P, K_k = (R + B'P_{k+1}B)^{-1} B'P_{k+1}A.

    Returns the planned inputs u_k = -K_k x_k along x_{k+1} = A x_k + B u_k, shape (N, m).
    """
    Pk = P
    gains = []
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ Pk @ B, B.T @ Pk @ A)
        Pk = Q + A.T @ Pk @ (A - B @ K)
        gains.append(K)
    gains.reverse()
    x = x0
    U = []
    for K in gains:
        u = -K @ x
        U.append(u)
        x = A @ x + B @ u
    return np.array(U)


@pytest.fixture(params=["numpy", "numba"])
def backend(request, monkeypatch):
    """The policies' QPs on the given solve_box_qp backend (the policies themselves call it with backend="auto").

    For the tests of the QP's path, status and iterations, which both backends must satisfy.
    """
    monkeypatch.setattr(dualmpc.policies.mpc, "solve_box_qp", functools.partial(dm.solve_box_qp, backend=request.param))
    return request.param


# ----------------------------------------------------------------------------------------------------------------------
# CE


@pytest.mark.parametrize(("n", "m", "N"), [(2, 1, 3), (3, 2, 5), (1, 1, 1)])
def test_ce_with_inactive_bounds_is_finite_horizon_riccati(random_spd, n, m, N):
    rng = np.random.default_rng(700 + 10 * n + m)
    Q = random_spd(rng, n)
    R = random_spd(rng, m)
    P = random_spd(rng, n)
    cost = dm.MPCCost(Q=Q, R=R, P=P, N=N, u_min=-1e6, u_max=1e6)  # bounds far away: never active
    E = 5
    theta = rng.standard_normal((E, n * (n + m))) * 0.7
    belief = dm.Belief(theta, np.eye(n * (n + m)), n)
    x = 0.1 * rng.standard_normal((E, n))
    res = dm.CEPolicy(cost)(x, belief)
    assert res.u.shape == (E, m) and res.U.shape == (E, N, m)
    assert np.all(res.qp.active == 0)
    for e in range(E):
        A, B = belief.A[e], belief.B[e]  # the posterior-mean model mat(theta_hat)
        ref = _riccati_plan(A, B, Q, R, P, N, x[e])
        # two exact solutions of the same linear-quadratic problem (condensed solve vs recursion):
        # they differ by cond(H) * eps, cond(H) <= ~1e4 here
        np.testing.assert_allclose(res.U[e], ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(res.u[e], ref[0], rtol=1e-9, atol=1e-12)  # u_0 = -K_0 x_0


def test_ce_paper_posterior_mean_is_riccati(paper):
    big = dm.MPCCost(Q=paper.Q, R=paper.R, P=paper.P, N=paper.N, u_min=-1e6, u_max=1e6)
    res = dm.CEPolicy(big)(paper.x0, paper.belief0)
    ref = _riccati_plan(paper.A0, paper.B0, paper.Q, paper.R, paper.P, paper.N, paper.x0)
    np.testing.assert_allclose(res.u, ref[0], rtol=1e-9, atol=1e-12)  # as in the random Riccati test
    # with the paper's bounds |u| <= 10 the CE input is interior at x0, hence the same
    res10 = dm.CEPolicy(paper.cost)(paper.x0, paper.belief0)
    assert np.all(np.abs(res10.U) < 10)
    np.testing.assert_allclose(res10.u, ref[0], rtol=1e-9, atol=1e-12)  # as above


def test_ce_ignores_the_covariance(paper, random_spd):
    rng = np.random.default_rng(701)
    b1 = dm.Belief(paper.theta0, random_spd(rng, 6), 2)
    b2 = dm.Belief(paper.theta0, 1e-6 * random_spd(rng, 6), 2)
    ce = dm.CEPolicy(paper.cost)
    # certainty equivalence: Sigma never enters the CE problem, so the arithmetic is identical
    np.testing.assert_array_equal(ce(paper.x0, b1).u, ce(paper.x0, b2).u)


# ----------------------------------------------------------------------------------------------------------------------
# dual


def test_paper_dual_solution_is_the_global_minimiser(paper, backend):
    """At Sigma_0 = I_6, alpha = 1: L and H are negative definite and the dual MPC picks the best vertex."""
    W = dm.info_weight(paper.Sigma0, sigma_w2=paper.sigma_w2, n=2)
    L = dm.stage_matrix(paper.Q, paper.R, W, paper.alpha)
    # diag(10, 1, 1) - 4000 I, up to rounding of 4000
    np.testing.assert_allclose(np.linalg.eigvalsh(L), [-3999.0, -3999.0, -3990.0], rtol=1e-13, atol=0)
    H = dm.condense(paper.A0, paper.B0, paper.x0, L, paper.P, paper.N).H
    assert np.linalg.eigvalsh(H)[-1] < 0  # negative definite condensed Hessian

    res = dm.DualPolicy(cost=paper.cost, alpha=paper.alpha, sigma_w2=paper.sigma_w2)(paper.x0, paper.belief0)
    assert res.qp.status == dm.STATUS_GLOBAL and res.qp.path == dm.PATH_ENUMERATION
    assert res.qp.lambda_min < 0
    np.testing.assert_allclose(res.lambda_min_L, -3999.0, rtol=1e-13)  # as above
    J_dual = dm.mpc_cost(paper.A0, paper.B0, paper.x0, res.U, L, paper.P)

    # the objective by direct simulation (condense.mpc_cost) over every vertex ...
    vertices = np.array(list(itertools.product((-10.0, 10.0), repeat=3)))[:, :, None]
    J_vert = dm.mpc_cost(paper.A0, paper.B0, paper.x0, vertices, L, paper.P)
    # ... and over a fine grid (step 0.2, vertices included) of the three inputs
    g = np.linspace(-10.0, 10.0, 101)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3, 1)
    J_grid = dm.mpc_cost(paper.A0, paper.B0, paper.x0, grid, L, paper.P)
    # costs are O(1e6): 1e-9 relative is rounding of two evaluations in different order
    tol = 1e-9 * abs(J_dual)
    assert J_dual <= J_grid.min() + tol
    assert J_dual <= J_vert.min() + tol
    best = vertices[np.argmin(J_vert)]
    np.testing.assert_array_equal(res.U, best)  # the unique best vertex, reproduced exactly (bounds are copied)
    assert abs(res.u[0]) == paper.u_max  # u_0 sits on the bound


def test_alpha_zero_dual_equals_ce(paper, random_spd):
    rng = np.random.default_rng(710)
    E = 6
    Sigma = random_spd(rng, 6, batch=(E,))
    theta = paper.theta0 + 0.1 * rng.standard_normal((E, 6))
    belief = dm.Belief(theta, Sigma, 2)
    x = rng.standard_normal((E, 2))
    u_ce = dm.CEPolicy(paper.cost)(x, belief).u
    dual0 = dm.DualPolicy(cost=paper.cost, alpha=0.0, sigma_w2=paper.sigma_w2)(x, belief)
    S = dm.separation_gap(dual0.u, u_ce)
    # L = blkdiag(Q, R) - 0 * W is the CE stage matrix; only batched vs shared-L summation order can differ
    np.testing.assert_allclose(S, 0.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(dual0.alpha, 0.0)


def test_paper_first_step_has_a_positive_separation_gap(paper):
    """Proposition (lack of separation): with alpha > 0 and W != 0, u_dual differs from u_CE at the paper's start."""
    u_ce = dm.CEPolicy(paper.cost)(paper.x0, paper.belief0).u
    u_dual = dm.DualPolicy(cost=paper.cost, alpha=paper.alpha, sigma_w2=paper.sigma_w2)(paper.x0, paper.belief0).u
    assert dm.separation_gap(u_dual, u_ce) > 1.0  # u_dual = +-10 on the bound, u_CE is interior and O(1)


def test_covariance_sensitivity_converges_as_eps_goes_to_zero(paper, backend):
    """Proposition (dependence on covariance): with a stable active set G_t(eps) converges to the derivative."""
    Sigma = 1e-4 * np.eye(6)  # small: L(Sigma) > 0, the dual QP is convex and its solution interior
    belief = dm.Belief(paper.theta0, Sigma, 2)
    pol = dm.DualPolicy(cost=paper.cost, alpha=paper.alpha, sigma_w2=paper.sigma_w2, nonconvex="raise")
    base = pol(paper.x0, belief)
    assert base.qp.lambda_min > 0 and np.all(base.qp.active == 0)
    G = []
    for eps in (1e-2, 1e-3, 1e-4):
        pert = pol(paper.x0, belief.scaled(1 + eps))
        np.testing.assert_array_equal(pert.qp.active, base.qp.active)  # the active set does not change
        G.append(float(dm.covariance_sensitivity(pert.u, base.u, Sigma, eps=eps)))
    # the limit: u(s) = -H(s)^{-1} f(s) with L(s) = blkdiag(Q, R) - alpha s W, so
    # du/ds = -H^{-1} (dH/ds u + df/ds), dH/ds = -alpha H_W, df/ds = -alpha f_W (H_W, f_W: condensed W terms)
    W = dm.info_weight(Sigma, sigma_w2=paper.sigma_w2, n=2)
    L = dm.stage_matrix(paper.Q, paper.R, W, paper.alpha)
    qp = dm.condense(paper.A0, paper.B0, paper.x0, L, paper.P, paper.N)
    qw = dm.condense(paper.A0, paper.B0, paper.x0, W, np.zeros((2, 2)), paper.N)
    U = np.linalg.solve(qp.H, -qp.f)
    dU = np.linalg.solve(qp.H, paper.alpha * (qw.H @ U + qw.f))
    G_exact = abs(dU[0]) / np.linalg.norm(Sigma)
    assert G_exact > 0
    err = [abs(g - G_exact) for g in G]
    # forward differences: the error is O(eps), so each tenfold smaller eps shrinks it (here by ~10x)
    assert err[1] < 0.2 * err[0] and err[2] < 0.2 * err[1]
    assert abs(G[2] - G[1]) < abs(G[1] - G[0])
    assert err[2] <= 1e-3 * G_exact  # eps = 1e-4: relative error ~ eps, far below 1e-3


def test_dual_nonconvex_raise_names_alpha(paper, backend):
    pol = dm.DualPolicy(cost=paper.cost, alpha=paper.alpha, sigma_w2=paper.sigma_w2, nonconvex="raise")
    with pytest.raises(dm.NonConvexError, match=r"alpha: expected alpha below .*alpha = 1 .*largest safe alpha"):
        pol(paper.x0, paper.belief0)
    # a small alpha keeps the QP convex and nothing is raised
    ok = dm.DualPolicy(cost=paper.cost, alpha=1e-4, sigma_w2=paper.sigma_w2, nonconvex="raise")
    assert ok(paper.x0, paper.belief0).qp.lambda_min > 0


def test_dual_clip_gives_a_convex_qp(paper, backend):
    pol = dm.DualPolicy(cost=paper.cost, alpha=paper.alpha, sigma_w2=paper.sigma_w2, nonconvex="clip")
    res = pol(paper.x0, paper.belief0)
    assert res.qp.lambda_min > 0 and res.qp.path != dm.PATH_ENUMERATION and res.qp.status == dm.STATUS_OPTIMAL
    a_max = dm.max_alpha_hessian(
        paper.A0, paper.B0, paper.Sigma0, Q=paper.Q, R=paper.R, P=paper.P, N=paper.N, sigma_w2=paper.sigma_w2
    )
    # alpha is clipped to clip_fraction * the largest convex alpha; one multiplication apart
    np.testing.assert_allclose(res.alpha, 0.9 * a_max, rtol=1e-12)
    # a small alpha is not clipped
    small = dm.DualPolicy(cost=paper.cost, alpha=1e-5, sigma_w2=paper.sigma_w2, nonconvex="clip")
    assert small(paper.x0, paper.belief0).alpha == 1e-5


def test_dual_policy_lambda_min_L_and_plan_shapes(paper, random_spd):
    rng = np.random.default_rng(740)
    Sigma = random_spd(rng, 6, batch=(3,)) * 1e-3
    belief = dm.Belief(np.broadcast_to(paper.theta0, (3, 6)), Sigma, 2)
    pol = dm.DualPolicy(cost=paper.cost, alpha=0.7, sigma_w2=paper.sigma_w2)
    res = pol(np.zeros((3, 2)) + paper.x0, belief)
    W = dm.info_weight(Sigma, sigma_w2=paper.sigma_w2, n=2)
    L = dm.stage_matrix(paper.Q, paper.R, W, 0.7)
    # the same eigenvalue problem
    np.testing.assert_allclose(res.lambda_min_L, np.linalg.eigvalsh(L)[:, 0], rtol=1e-12, atol=1e-12)
    assert res.U.shape == (3, paper.N, 1)
    np.testing.assert_array_equal(res.u, res.U[:, 0])


# ----------------------------------------------------------------------------------------------------------------------
# oracle


def test_oracle_mismatch_is_zero_for_oracle_and_for_ce_with_the_true_model(paper):
    rng = np.random.default_rng(720)
    x = rng.standard_normal((7, 2))
    oracle = dm.OraclePolicy(cost=paper.cost, system=paper.system)
    u_orc = oracle(x).u
    # the oracle applied: M_orc = ||u - u_orc|| = 0 by construction, and it ignores any belief
    np.testing.assert_array_equal(dm.oracle_mismatch(oracle(x, paper.belief0).u, u_orc), 0.0)
    # CE with the true parameters is the oracle
    true_belief = dm.Belief(paper.system.theta, paper.Sigma0, 2)
    u_ce = dm.CEPolicy(paper.cost)(x, true_belief).u
    # the same QP, built from theta* by mat() instead of directly: identical up to rounding
    np.testing.assert_allclose(dm.oracle_mismatch(u_ce, u_orc), 0.0, rtol=0, atol=1e-12)
    # while the biased prior mean gives a nonzero mismatch
    assert np.all(dm.oracle_mismatch(dm.CEPolicy(paper.cost)(x, paper.belief0).u, u_orc) > 0)


# ----------------------------------------------------------------------------------------------------------------------
# batching


def test_batched_policy_calls_equal_loops_of_single_calls(paper, backend, random_spd):
    rng = np.random.default_rng(730)
    E = 8
    # covariances from tiny (convex dual QP) to the prior (non-convex): both dual paths in one batch
    scales = np.logspace(-5, 0, E)
    Sigma = random_spd(rng, 6, batch=(E,)) * scales[:, None, None]
    theta = paper.theta0 + 0.2 * rng.standard_normal((E, 6))
    belief = dm.Belief(theta, Sigma, 2)
    x = rng.standard_normal((E, 2))
    policies = {
        "ce": dm.CEPolicy(paper.cost),
        "dual": dm.DualPolicy(cost=paper.cost, alpha=paper.alpha, sigma_w2=paper.sigma_w2),
        "dual_clip": dm.DualPolicy(cost=paper.cost, alpha=paper.alpha, sigma_w2=paper.sigma_w2, nonconvex="clip"),
        "oracle": dm.OraclePolicy(cost=paper.cost, system=paper.system),
    }
    dual_paths = policies["dual"](x, belief).qp.path
    assert np.any(dual_paths == dm.PATH_ENUMERATION) and np.any(dual_paths != dm.PATH_ENUMERATION)
    for name, pol in policies.items():
        batched = pol(x, belief)
        assert batched.u.shape == (E, 1), name
        for e in range(E):
            one = pol(x[e], dm.Belief(theta[e], Sigma[e], 2))
            # the same QP per episode; batched kernels may only reorder sums
            np.testing.assert_allclose(batched.u[e], one.u, rtol=0, atol=1e-11, err_msg=name)
            np.testing.assert_allclose(batched.U[e], one.U, rtol=0, atol=1e-11, err_msg=name)


def test_warm_start_through_the_policy(paper, backend):
    rng = np.random.default_rng(731)
    x = rng.standard_normal((10, 2)) * 5
    ce = dm.CEPolicy(paper.cost)
    cold = ce(x, paper.belief0)
    warm = ce(x, paper.belief0, warm_start=cold.qp.active)
    np.testing.assert_allclose(warm.u, cold.u, rtol=0, atol=1e-13)  # the same final face solve
    assert np.all(warm.qp.iterations <= 2)


# ----------------------------------------------------------------------------------------------------------------------
# make_policy


def test_make_policy_builds_each_kind(paper):
    assert isinstance(dm.make_policy("ce", cost=paper.cost), dm.CEPolicy)
    d = dm.make_policy("dual", cost=paper.cost, alpha=0.5, sigma_w2=paper.sigma_w2, nonconvex="clip")
    assert isinstance(d, dm.DualPolicy) and d.alpha == 0.5 and d.nonconvex == "clip"
    o = dm.make_policy("oracle", cost=paper.cost, system=paper.system)
    assert isinstance(o, dm.OraclePolicy)
    with pytest.raises(dm.OutOfRangeError, match="kind: expected one of"):
        dm.make_policy("lqr", cost=paper.cost)
    with pytest.raises(
        dm.UnknownKeywordError, match=r"make_policy\('ce'\): expected keywords among \['cost', 'constraints'\]"
    ):
        dm.make_policy("ce", cost=paper.cost, alpha=1.0)


# ----------------------------------------------------------------------------------------------------------------------
# the protocol's keywords


@pytest.mark.parametrize("kind", ["ce", "dual", "oracle"])
def test_the_protocol_keywords_change_nothing(paper, kind):
    """CE, dual and oracle MPC are deterministic and time-invariant: ``t`` and ``rng`` are accepted and ignored."""
    pol = {
        "ce": dm.CEPolicy(paper.cost),
        "dual": dm.DualPolicy(cost=paper.cost, alpha=paper.alpha, sigma_w2=paper.sigma_w2),
        "oracle": dm.OraclePolicy(cost=paper.cost, system=paper.system),
    }[kind]
    x = np.array([[0.4, 0.1], [3.0, -1.0]])
    ref = pol(x, paper.belief0)
    for t, rng in ((0, None), (17, np.random.default_rng(1))):
        np.testing.assert_array_equal(pol(x, paper.belief0, t=t, rng=rng).u, ref.u)
    with pytest.raises(dm.OutOfRangeError, match="t: expected an integer >= 0"):
        pol(x, paper.belief0, t=-1)
    with pytest.raises(dm.InvalidTypeError, match=r"rng: expected a numpy\.random\.Generator"):
        pol(x, paper.belief0, rng=7)  # type: ignore[arg-type]
    with pytest.raises(dm.InvalidTypeError, match="belief: expected a Belief"):
        pol(x, paper.theta0)  # type: ignore[arg-type]
    with pytest.raises(dm.ShapeError, match="x: expected shape"):
        pol(np.zeros(3), paper.belief0)


def test_oracle_checks_a_belief_it_is_given(paper):
    oracle = dm.OraclePolicy(cost=paper.cost, system=paper.system)
    np.testing.assert_array_equal(oracle(paper.x0).u, oracle(paper.x0, paper.belief0).u)  # ignored when right
    with pytest.raises(dm.ShapeError, match=r"belief: expected n = 2, m = 1"):
        oracle(paper.x0, dm.Belief(np.zeros(8), np.eye(8), 2))


def test_dual_policy_with_infinite_bounds_and_a_nonconvex_qp_names_the_bounds_and_the_way_out(paper):
    cost = dm.MPCCost(Q=paper.Q, R=paper.R, P=paper.P, N=paper.N, u_min=-np.inf, u_max=np.inf)
    belief = dm.Belief(dm.vec(np.hstack([paper.A0, paper.B0])), np.eye(6), 2)
    x = np.array([1.0, 0.0])
    with pytest.raises(dm.NonConvexError) as info:
        dm.DualPolicy(cost, alpha=1.0, sigma_w2=paper.system.sigma_w2)(x, belief)
    assert str(info.value).startswith("cost.u_min, cost.u_max: expected finite input bounds")
    assert "nonconvex='clip'" in str(info.value)
    clipped = dm.DualPolicy(cost, alpha=1.0, sigma_w2=paper.system.sigma_w2, nonconvex="clip")(x, belief)
    assert np.all(np.isfinite(clipped.u)) and float(clipped.alpha) < 1.0
