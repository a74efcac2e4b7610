"""The covariance-propagated dual MPC with state and input-rate constraints (HorizonDualPolicy(constraints=...)).

Checked against independent computations: the rows rebuilt from a simulation of the mean model
(tests.policies.test_constraints), scipy's SLSQP on J with those rows from several starts, the
multipliers of the active constraints by non-negative least squares, and the violations of the
simulated prediction.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize, nnls

import dualmpc as dm
from dualmpc.exceptions import ShapeError
from dualmpc.policies.constraints import MPCConstraints
from dualmpc.policies.horizon import HORIZON_INFO, SQP_CONVERGED, HorizonDualPolicy, horizon_objective
from dualmpc.policies.mpc import CEPolicy, DualPolicy
from dualmpc.qp.condense import predict_states
from tests.policies.test_constraints import _daqp, _rows_from_simulation

SEED = 20261224
KW = {"alpha": 1.0}


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(SEED, spawn_key=key))


def _batch(paper, nb: int, key: int):
    """States near the paper's x0 and covariances from 1e-3 to 1 times the prior (alpha W from small to dominant)."""
    rng = _rng(key)
    x = paper.x0 + 0.1 * rng.standard_normal((nb, 2))
    Sigma = np.geomspace(1e-3, 1.0, nb)[:, None, None] * paper.Sigma0
    return x, Sigma


def _policy(paper, cons, **kw):
    return HorizonDualPolicy(paper.cost, sigma_w2=paper.sigma_w2, constraints=cons, **KW, **kw)


def _J(paper, x, Sigma, U):
    return horizon_objective(paper.A0, paper.B0, x, Sigma, U, paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2,
                             grad=False)[0]  # fmt: skip


def test_no_constraints_is_the_box_path_and_u_prev_is_ignored(paper):
    x, Sigma = _batch(paper, 4, 1)
    free = _policy(paper, None).solve_model(x, paper.A0, paper.B0, Sigma)
    again = _policy(paper, None).solve_model(x, paper.A0, paper.B0, Sigma, u_prev=np.ones((4, 1)))
    for name in ("U", "J", "residual", "iterations", "status"):
        np.testing.assert_array_equal(getattr(again, name), getattr(free, name))
    assert free.slack is None and free.penalty is None and free.rows is None


def test_bounds_that_never_bind_give_the_unconstrained_answer(paper):
    x, Sigma = _batch(paper, 8, 2)
    big = 1e6
    cons = MPCConstraints(x_min=-big, x_max=big, C=[[1.0, 0.5]], D=[[0.1]], d=[big], C_N=[[1.0, 0.0]], d_N=[big],
                          du_min=-big, du_max=big, soft="stage")  # fmt: skip
    free = _policy(paper, None).solve_model(x, paper.A0, paper.B0, Sigma)
    con = _policy(paper, cons).solve_model(x, paper.A0, paper.B0, Sigma, u_prev=np.zeros((8, 1)))
    assert np.all(free.status == SQP_CONVERGED) and np.all(con.status == SQP_CONVERGED)
    np.testing.assert_allclose(con.u, free.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(con.U, free.U, rtol=0, atol=1e-9)
    np.testing.assert_allclose(con.J, free.J, rtol=1e-12)
    assert np.all(con.slack == 0.0) and np.all(con.penalty == 0.0) and not np.any(con.fallback)


def _kkt_residual(g, G, h, U, lb, ub, tol=1e-7):
    """First-order residual by NNLS over the active rows and bounds: min ||g + A_act' lam||, lam >= 0, relative."""
    act = [G[r] for r in range(G.shape[0]) if G[r] @ U >= h[r] - tol * max(1.0, abs(h[r]))]
    eye = np.eye(U.size)
    act += [-eye[i] for i in range(U.size) if U[i] <= lb[i] + tol]
    act += [eye[i] for i in range(U.size) if U[i] >= ub[i] - tol]
    if not act:
        return float(np.max(np.abs(g)) / max(1.0, np.max(np.abs(g))))
    Aact = np.array(act)
    _, rnorm = nnls(Aact.T, -g)
    return float(rnorm / max(1.0, np.max(np.abs(g))))


def _slsqp(fun, u0, lb, ub, G, h):
    """SLSQP on J with the rows, its answer projected back onto them by DAQP (SLSQP ends up to ~1e-5 outside)."""
    sol = minimize(fun, u0, jac=True, method="SLSQP", bounds=list(zip(lb, ub, strict=True)),
                   constraints=[{"type": "ineq", "fun": lambda u: h - G @ u, "jac": lambda u: -G}],
                   options={"ftol": 1e-15, "maxiter": 300})  # fmt: skip
    u_feas, flag = _daqp(np.eye(u0.size), -sol.x, lb, ub, G, h)
    assert flag == 1
    return fun(u_feas)[0]


@pytest.mark.parametrize("hessian", ["exact", "frozen"])
def test_binding_hard_bounds_feasible_never_worse_and_a_kkt_point(paper, hessian):
    # the free answers drive the velocity to |x2| > 3 in one step; here -0.6 <= x2 <= 0.6, x1 <= 1, and a stage row
    cons = MPCConstraints(x_min=[-np.inf, -0.6], x_max=[1.0, 0.6], C=[[1.0, 0.5]], D=[[0.05]], d=[0.9])
    nb = 12
    rng = _rng(3)
    x = paper.x0 + 0.1 * rng.standard_normal((nb, 2))
    Sigma = np.geomspace(1e-4, 1.0, nb)[:, None, None] * paper.Sigma0
    pol = _policy(paper, cons, hessian=hessian, max_iter=200)
    res = pol.solve_model(x, paper.A0, paper.B0, Sigma)
    start = DualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2, constraints=cons).solve_model(
        x, paper.A0, paper.B0, Sigma
    )
    assert not np.any(start.info["fallback"]) and not np.any(res.fallback)
    assert np.all(res.status == SQP_CONVERGED) and np.all(res.residual <= 1e-8)
    J_start = _J(paper, x, Sigma, start.U)
    np.testing.assert_array_equal(res.J_start, J_start)
    assert np.all(res.J <= J_start + 64 * np.finfo(float).eps * np.maximum(1.0, np.abs(J_start)))
    assert np.sum(res.J < J_start - 1e-6 * np.abs(J_start)) >= nb // 2  # the horizon cost does move the plan
    lb, ub = paper.cost.lb, paper.cost.ub
    gaps = []
    for b in range(nb):
        G, h = _rows_from_simulation(cons, paper.A0, paper.B0, x[b], np.zeros(1), paper.cost.N)
        U = res.U[b].reshape(-1)
        assert np.all(G @ U <= h + 1e-9), b
        assert np.all((U >= lb) & (U <= ub))

        def fun(u, b=b):
            J, g, _ = horizon_objective(paper.A0, paper.B0, x[b], Sigma[b], u.reshape(-1, 1), paper.cost,
                                        alpha=1.0, sigma_w2=paper.sigma_w2)  # fmt: skip
            return float(J), g.reshape(-1)

        # the SQP is a local method (D-HORIZON-SQP): SLSQP from the same start, and from feasible points
        # near the answer, finds nothing lower; from anywhere in the box only where the problem is benign
        starts = [start.U[b].reshape(-1)]
        starts += [_daqp(np.eye(3), -(U + 1e-2 * rng.standard_normal(3)), lb, ub, G, h)[0] for _ in range(3)]
        if Sigma[b, 0, 0] <= 1e-3:
            starts += [CEPolicy(paper.cost, constraints=cons).solve_model(x[b], paper.A0, paper.B0).U.reshape(-1),
                       np.zeros(3), *rng.uniform(-10.0, 10.0, (3, 3))]  # fmt: skip
        ref = [_slsqp(fun, u0, lb, ub, G, h) for u0 in starts]
        best = min(ref)
        assert res.J[b] <= best + 1e-7 * max(1.0, abs(best)), (b, res.J[b], best)
        gaps.append((ref[0] - res.J[b]) / max(1.0, abs(res.J[b])))
        _, g = fun(U)
        assert _kkt_residual(g, G, h, U, lb, ub) <= 1e-6, b
    # SLSQP from the dual plan reaches the same point (so the check is not vacuous); at the prior's covariance it
    # wanders to a worse one (J 1-5 % higher)
    assert np.sum(np.abs(gaps) < 1e-6) >= nb - 1


def test_soft_rows_carry_the_violation_of_the_prediction(paper):
    # a cheap L1 weight makes violating x2 <= 0 worth it; the slacks are the simulated violations, row by row
    cons = MPCConstraints(x_max=[np.inf, 0.0], soft="x", slack_l1=2.0, slack_l2=0.5)
    nb = 6
    x, Sigma = _batch(paper, nb, 5)
    res = _policy(paper, cons, max_iter=200).solve_model(x, paper.A0, paper.B0, Sigma)
    assert np.all(res.status == SQP_CONVERGED)
    X = predict_states(paper.A0, paper.B0, x, res.U)
    rows = res.rows
    assert list(rows.group) == ["x"] * 3 and list(rows.index) == [1] * 3
    expect = np.maximum(0.0, X[:, rows.step, rows.index] - 0.0)
    np.testing.assert_allclose(res.slack, expect, rtol=0, atol=1e-12)
    assert np.max(res.slack) > 0.1  # the soft rows are violated
    np.testing.assert_allclose(res.penalty, 2.0 * expect.sum(-1) + 0.25 * (expect**2).sum(-1), rtol=1e-14)
    merit, start = res.J + res.penalty, res.J_start + res.penalty_start
    assert np.all(merit <= start + 64 * np.finfo(float).eps * np.maximum(1.0, np.abs(start)))


def test_an_infeasible_hard_problem_is_solved_all_soft_and_flagged(paper):
    # x2 from ~0.1 to <= 0.05 in one step needs |u_0| > 0.1, which the rate limits forbid around u_prev = 0
    cons = MPCConstraints(x_max=[np.inf, 0.05], du_min=-0.1, du_max=0.1)
    x, Sigma = _batch(paper, 4, 6)
    x[:, 1] = np.abs(x[:, 1]) + 0.3
    res = _policy(paper, cons).solve_model(x, paper.A0, paper.B0, Sigma, u_prev=np.zeros((4, 1)))
    assert np.all(res.fallback)
    X = predict_states(paper.A0, paper.B0, x, res.U)
    ns = res.rows.n_state
    np.testing.assert_allclose(res.slack, np.maximum(0.0, X[:, res.rows.step[:ns], 1] - 0.05), rtol=0, atol=1e-12)
    assert np.all(res.slack[:, 0] > 0.0)
    du = np.diff(np.concatenate([np.zeros((4, 1)), res.U[..., 0]], axis=-1), axis=-1)
    assert np.max(np.abs(du)) <= 0.1 + 1e-12  # the rate rows stay hard


def test_rate_limits_hold_and_u_prev_is_required(paper):
    cons = MPCConstraints(du_min=-1.5, du_max=0.75)
    nb = 8
    x, Sigma = _batch(paper, nb, 7)
    u_prev = _rng(8).uniform(-2.0, 2.0, (nb, 1))
    pol = _policy(paper, cons, max_iter=200)
    belief = dm.Belief(np.broadcast_to(paper.theta0, (nb, 6)), Sigma, 2)
    out = pol(x, belief, u_prev=u_prev)
    du = np.diff(np.concatenate([u_prev, out.U[..., 0]], axis=-1), axis=-1)
    assert np.all(du <= 0.75 + 1e-12) and np.all(du >= -1.5 - 1e-12)
    assert np.max(du) > 0.75 - 1e-9 or np.min(du) < -1.5 + 1e-9  # they bind
    assert set(HORIZON_INFO) | {"slack", "fallback", "penalty", "rows", "start_status"} <= set(out.info)
    assert np.all(out.info["status"] == SQP_CONVERGED)
    free = _policy(paper, None).solve_model(x, paper.A0, paper.B0, Sigma)
    assert np.any(np.abs(out.U - free.U) > 1e-3)
    one = pol(x[2], dm.Belief(paper.theta0, Sigma[2], 2), u_prev=u_prev[2])  # unbatched: the batch's item
    np.testing.assert_allclose(one.U, out.U[2], rtol=0, atol=1e-12)
    assert one.info["slack"].shape == (0,) and one.info["fallback"].shape == ()
    with pytest.raises(ShapeError, match=r"u_prev: expected the previous input"):
        pol(x, belief)


def test_tightened_rows_are_the_starting_dual_solves(paper):
    cons = MPCConstraints(x_min=[-np.inf, -0.6], x_max=[1.0, 0.6], tighten="sigma", kappa=2.0)
    x, Sigma = _batch(paper, 4, 9)
    Sigma = 1e-2 * Sigma  # back-offs of order 0.1 (the hard problem stays feasible)
    res = _policy(paper, cons).solve_model(x, paper.A0, paper.B0, Sigma)
    start = DualPolicy(paper.cost, alpha=1.0, sigma_w2=paper.sigma_w2, constraints=cons).solve_model(
        x, paper.A0, paper.B0, Sigma
    )
    np.testing.assert_array_equal(res.fallback, start.info["fallback"])
    assert not np.all(res.fallback)
    np.testing.assert_array_equal(res.backoff, start.info["backoff"])
    assert np.all(res.backoff > 0.0)  # every state row is at a step k >= 1, where x_k depends on theta
    np.testing.assert_array_equal(res.rows.h, start.info["rows"].h)
    G, h = res.rows.G, res.rows.h
    lhs = np.einsum("brk,bk->br", G, res.U.reshape(4, -1))
    assert np.all(lhs[~res.fallback] <= h[~res.fallback] + 1e-9)  # the backed-off rows hold
    ns = res.rows.n_state
    np.testing.assert_allclose(res.slack, np.maximum(0.0, lhs - h)[:, :ns], rtol=0, atol=1e-12)
