"""The dual MPC with the covariance propagated over the horizon (dualmpc.policies.horizon) and condense_stages.

Checked against independent computations: the information form of the predicted covariances,
direct simulation of the cost, central finite differences of J, CE MPC at alpha = 0, a grid
search over the box, and local perturbations of the answer.
"""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.exceptions import InvalidTypeError, NonConvexError, OutOfRangeError
from dualmpc.model.information import info_weight
from dualmpc.policies.horizon import (
    HORIZON_INFO,
    SQP_CONVERGED,
    SQP_MAX_ITER,
    HorizonDualPolicy,
    horizon_objective,
    predict_covariances,
)
from dualmpc.policies.mpc import CEPolicy, DualPolicy
from dualmpc.qp.condense import condense, condense_stages, mpc_cost

SEED = 20261214


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(SEED, spawn_key=key))


def _model(paper):
    return paper.A0, paper.B0


def test_condense_stages_equals_condense_for_a_constant_stage_matrix():
    rng = _rng(1)
    n, m, N = 3, 2, 4
    A, B = rng.standard_normal((6, n, n)), rng.standard_normal((6, n, m))
    x0 = rng.standard_normal((6, n))
    L = rng.standard_normal((6, n + m, n + m))
    L = L + np.swapaxes(L, -1, -2)
    P = np.eye(n)
    a = condense(A, B, x0, L, P, N)
    b = condense_stages(A, B, x0, np.broadcast_to(L[:, None], (6, N, n + m, n + m)), P, N)
    # two different formulations of the same sums: agreement to rounding of O(10^2) entries
    np.testing.assert_allclose(b.H, a.H, rtol=1e-12, atol=1e-11)
    np.testing.assert_allclose(b.f, a.f, rtol=1e-12, atol=1e-11)
    np.testing.assert_allclose(b.c, a.c, rtol=1e-12, atol=1e-11)


def test_condense_stages_reproduces_the_directly_simulated_cost():
    rng = _rng(2)
    n, m, N = 2, 1, 5
    A, B = rng.standard_normal((8, n, n)), rng.standard_normal((8, n, m))
    x0 = rng.standard_normal((8, n))
    Ls = rng.standard_normal((8, N, n + m, n + m))
    Ls = Ls + np.swapaxes(Ls, -1, -2)
    P = np.diag([2.0, 1.0])
    qp = condense_stages(A, B, x0, Ls, P, N)
    U = rng.standard_normal((8, N, m))
    Uf = U.reshape(8, N * m)
    J = 0.5 * np.einsum("bi,bij,bj->b", Uf, qp.H, Uf) + np.einsum("bi,bi->b", qp.f, Uf) + qp.c
    direct = mpc_cost(A, B, x0, U, Ls, P, per_stage=True)
    np.testing.assert_allclose(J, direct, rtol=1e-10, atol=1e-9)  # rounding of cancelling O(10^3) terms


def test_predicted_covariances_equal_the_information_form(paper, random_spd):
    rng = _rng(3)
    n, p = 2, 6
    Sigma = random_spd(rng, p, batch=(4,))
    Z = rng.standard_normal((4, 3, 3))
    Sig, _ = predict_covariances(Sigma, Z, paper.sigma_w2, n)
    info = np.linalg.inv(Sigma)
    for k in range(4):
        expect = np.linalg.inv(info)
        np.testing.assert_allclose(Sig[:, k], expect, rtol=1e-8, atol=1e-12)  # two inversions of cond ~1e4
        if k < 3:
            zz = np.einsum("bi,bj->bij", Z[:, k], Z[:, k])
            info = info + np.einsum("bij,ac->biajc", zz, np.eye(n)).reshape(4, p, p) / paper.sigma_w2


def test_objective_equals_its_definition(paper):
    rng = _rng(4)
    A, B = _model(paper)
    x = np.array([0.4, 0.1])
    for scale in (1.0, 1e-3):
        Sigma = scale * paper.Sigma0
        U = rng.uniform(-5.0, 5.0, (3, 1))
        J, _, Sig = horizon_objective(A, B, x, Sigma, U, paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2)
        xs = [x]
        for k in range(3):
            xs.append(A @ xs[-1] + B @ U[k])
        expect = xs[3] @ paper.Q @ xs[3]
        for k in range(3):
            z = np.concatenate([xs[k], U[k]])
            W = info_weight(Sig[k], sigma_w2=paper.sigma_w2, n=2)
            expect += z @ (paper.cost.stage - W) @ z
        np.testing.assert_allclose(J, expect, rtol=1e-12)


@pytest.mark.parametrize("scale", [1.0, 1e-2, 1e-4])
def test_gradient_matches_central_differences(paper, scale):
    rng = _rng(5, int(-np.log10(scale)))
    A, B = _model(paper)
    for _ in range(5):
        x = rng.normal(size=2) * 0.3
        U = rng.uniform(-8.0, 8.0, (3, 1))
        Sigma = scale * paper.Sigma0
        kw = {"alpha": 1.0, "sigma_w2": paper.sigma_w2}
        _, g, _ = horizon_objective(A, B, x, Sigma, U, paper.cost, **kw)
        h = 1e-5
        fd = np.empty(3)
        for i in range(3):
            e = np.zeros((3, 1))
            e[i] = h
            jp = horizon_objective(A, B, x, Sigma, U + e, paper.cost, grad=False, **kw)[0]
            jm = horizon_objective(A, B, x, Sigma, U - e, paper.cost, grad=False, **kw)[0]
            fd[i] = (jp - jm) / (2 * h)
        # central difference error O(h^2 |J'''|) plus rounding |J| eps / h: about 1e-8 relative here
        np.testing.assert_allclose(g.ravel(), fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_alpha_zero_is_ce_mpc(paper):
    rng = _rng(6)
    x = rng.normal(size=(10, 2))
    A, B = _model(paper)
    res = HorizonDualPolicy(paper.cost, alpha=0.0, sigma_w2=paper.sigma_w2).solve_model(x, A, B, paper.Sigma0)
    ce = CEPolicy(paper.cost).solve_model(x, A, B)
    np.testing.assert_allclose(res.U, ce.U, atol=1e-10)  # J is the CE quadratic: the start is optimal
    assert np.all(res.status == SQP_CONVERGED) and np.all(res.iterations == 0)


def test_vanishing_covariance_gives_the_fixed_covariance_dual(paper):
    rng = _rng(7)
    x = rng.normal(size=(10, 2)) * 0.3
    A, B = _model(paper)
    Sigma = 1e-9 * paper.Sigma0
    res = HorizonDualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2).solve_model(x, A, B, Sigma)
    du = DualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2).solve_model(x, A, B, Sigma)
    # W(Sigma) ~ 2e-6: the covariance barely changes along the horizon; both are CE to ~1e-6
    np.testing.assert_allclose(res.U, du.U, atol=1e-8)
    assert np.all(res.status == SQP_CONVERGED)


@pytest.mark.parametrize("scale", [1.0, 1e-2, 1e-4])
def test_answers_are_kkt_points_never_worse_than_the_start_and_locally_optimal(paper, scale):
    rng = _rng(8, int(-np.log10(scale)))
    A, B = _model(paper)
    x = rng.normal(size=(30, 2)) * 0.3
    Sigma = scale * paper.Sigma0
    pol = HorizonDualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2)
    res = pol.solve_model(x, A, B, Sigma)
    assert np.all(res.status == SQP_CONVERGED)
    assert np.all(res.residual <= pol.tol)
    assert np.all(res.J <= res.J_start + 64 * np.finfo(float).eps * np.abs(res.J_start))
    assert np.all(res.U >= -10.0) and np.all(res.U <= 10.0)
    # no feasible perturbation of size 1e-3 does better (a local minimum, not a saddle)
    kw = {"alpha": 1.0, "sigma_w2": paper.sigma_w2, "grad": False}
    for _ in range(20):
        dU = rng.uniform(-1e-3, 1e-3, res.U.shape)
        trial = np.clip(res.U + dU, -10.0, 10.0)
        Jt = horizon_objective(A, B, x, Sigma, trial, paper.cost, **kw)[0]
        assert np.all(Jt >= res.J - 1e-9 * np.maximum(1.0, np.abs(res.J)))


@pytest.mark.slow  # a 41^3 grid for 4 states: 2-6 s on 2 cores
def test_grid_search_finds_nothing_better_where_the_problem_is_benign(paper):
    # late in learning (Sigma = 1e-4 I) J is close to the convex CE cost: the SQP answer is the global one
    A, B = _model(paper)
    Sigma = 1e-4 * paper.Sigma0
    rng = _rng(9)
    xs = rng.normal(size=(4, 2)) * 0.3
    g = np.linspace(-10.0, 10.0, 41)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3, 1)
    pol = HorizonDualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2)
    for x in xs:
        res = pol.solve_model(x, A, B, Sigma)
        Jg = horizon_objective(A, B, x, Sigma, grid, paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2, grad=False)[0]
        assert res.J <= Jg.min() + 1e-9 * abs(res.J)


def test_frozen_hessian_reaches_the_same_answer(paper):
    rng = _rng(10)
    A, B = _model(paper)
    x = rng.normal(size=(10, 2)) * 0.3
    Sigma = 1e-3 * paper.Sigma0
    kw = {"alpha": 1.0, "sigma_w2": paper.sigma_w2}
    exact = HorizonDualPolicy(paper.cost, **kw).solve_model(x, A, B, Sigma)
    frozen = HorizonDualPolicy(paper.cost, hessian="frozen", max_iter=500, **kw).solve_model(x, A, B, Sigma)
    assert np.all(frozen.status == SQP_CONVERGED)
    # both stop at residual <= 1e-8 of the same KKT point (curvature ~ 10): plans agree to ~1e-7
    np.testing.assert_allclose(frozen.U, exact.U, atol=1e-6)
    assert frozen.iterations.sum() >= exact.iterations.sum()


def test_iteration_limit_is_reported(paper):
    A, B = _model(paper)
    rng = _rng(11)
    x = rng.normal(size=(20, 2)) * 0.3
    res = HorizonDualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2, max_iter=1, hessian="frozen").solve_model(
        x, A, B, 1e-2 * paper.Sigma0
    )
    limited = res.status == SQP_MAX_ITER
    assert limited.any()  # the frozen Hessian needs several iterations on these problems
    assert np.all(res.residual[limited] > 1e-8) and np.all(res.iterations[limited] == 1)
    assert not res.converged[limited].any()


def test_policy_protocol_and_batch_invariance(paper):
    rng = _rng(12)
    x = rng.normal(size=(6, 2)) * 0.3
    pol = HorizonDualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2)
    belief = dm.Belief(np.broadcast_to(paper.theta0, (6, 6)), np.broadcast_to(1e-2 * paper.Sigma0, (6, 6, 6)), 2)
    batch = pol(x, belief).u
    one = np.concatenate([pol(x[i], dm.Belief(paper.theta0, 1e-2 * paper.Sigma0, 2)).u[None] for i in range(6)])
    np.testing.assert_allclose(batch, one, atol=1e-12)  # each item iterates on its own


def test_the_policy_call_hands_back_the_sqp_diagnostics(paper):
    rng = _rng(13)
    x = rng.normal(size=(5, 2)) * 0.3
    Sigma = 1e-2 * paper.Sigma0
    belief = dm.Belief(paper.theta0, Sigma, 2)
    pol = HorizonDualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2)
    r = pol(x, belief, t=3, rng=np.random.default_rng(0))  # the protocol's keywords, ignored
    assert isinstance(r, dm.PolicyResult) and not pol.randomized
    ref = pol.solve_model(x, paper.A0, paper.B0, Sigma)
    np.testing.assert_array_equal(r.u, ref.u)
    np.testing.assert_array_equal(r.U, ref.U)
    assert set(r.info) == set(HORIZON_INFO) == {"iterations", "status", "residual", "J", "J_start", "gradient_steps"}
    for name in HORIZON_INFO:
        np.testing.assert_array_equal(r.info[name], getattr(ref, name), err_msg=name)
    assert r.info["status"].shape == (5,) and np.all(r.info["status"] == SQP_CONVERGED)
    assert np.all(r.info["J"] <= r.info["J_start"] + 64 * np.finfo(float).eps * np.abs(r.info["J_start"]))


def test_raise_mode_raises_on_the_papers_non_convex_start(paper):
    pol = HorizonDualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2, nonconvex="raise")
    with pytest.raises(NonConvexError, match="alpha"):
        pol.solve_model(paper.x0, paper.A0, paper.B0, paper.Sigma0)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"alpha": -1.0}, "alpha"),
        ({"sigma_w2": 0.0}, "sigma_w2"),
        ({"max_iter": 0}, "max_iter"),
        ({"tol": 0.0}, "tol"),
        ({"nonconvex": "clip"}, "nonconvex"),
        ({"hessian": "bfgs"}, "hessian"),
    ],
)
def test_bad_options_name_the_argument(paper, kw, match):
    args = {"alpha": 1.0, "sigma_w2": paper.sigma_w2, **kw}
    with pytest.raises(OutOfRangeError, match=match):
        HorizonDualPolicy(paper.cost, **args)


def test_bad_cost_type():
    with pytest.raises(InvalidTypeError, match="cost"):
        HorizonDualPolicy("cost", alpha=1.0, sigma_w2=1.0)  # type: ignore[arg-type]
