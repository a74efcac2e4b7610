"""Tests of :mod:`dualmpc.policies.constraints`: state and input-rate constraints of CE, dual and oracle MPC.

Every reference here is the test's own: the states are simulated step by step (``_simulate``), the rows of the
independent solvers are built from that simulation, not from :func:`constraint_rows`.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.policies.constraints import (
    MPCConstraints,
    check_constraints,
    constraint_rows,
    row_backoff,
    state_sensitivity,
)
from dualmpc.qp.dense import STATUS_INFEASIBLE, QPSolution

SIGMA_W2 = 5e-4


def _simulate(A, B, x0, U):
    """x_0 .. x_N of x_{k+1} = A x_k + B u_k, one step at a time (U: (N, m))."""
    xs = [np.asarray(x0, dtype=float)]
    for u in U:
        xs.append(A @ xs[-1] + B @ u)
    return np.array(xs)


def _affine(A, B, x0, N, m):
    """The simulated states as an affine map of the stacked inputs: X (N+1, n) = X0 + M @ U, M (N+1, n, N m)."""
    X0 = _simulate(A, B, x0, np.zeros((N, m)))
    M = np.stack([_simulate(A, B, x0, np.eye(N * m)[j].reshape(N, m)) - X0 for j in range(N * m)], axis=-1)
    return X0, M


def _rows_from_simulation(cons, A, B, x0, u_prev, N):
    """Rows G U <= h of every constraint, built from the simulation (the reference of the independent solvers)."""
    n, m = B.shape
    X0, M = _affine(A, B, x0, N, m)
    E = [np.eye(N * m)[k * m : (k + 1) * m] for k in range(N)]
    G, h = [], []
    for k in range(1, N + 1):
        for i in range(n):
            if cons.x_max is not None and np.isfinite(np.broadcast_to(cons.x_max, (n,))[i]):
                G.append(M[k, i])
                h.append(np.broadcast_to(cons.x_max, (n,))[i] - X0[k, i])
            if cons.x_min is not None and np.isfinite(np.broadcast_to(cons.x_min, (n,))[i]):
                G.append(-M[k, i])
                h.append(X0[k, i] - np.broadcast_to(cons.x_min, (n,))[i])
    if cons.d is not None:
        for k in range(N):
            for j in range(cons.d.shape[0]):
                G.append(cons.C[j] @ M[k] + cons.D[j] @ E[k])
                h.append(cons.d[j] - cons.C[j] @ X0[k])
    if cons.d_N is not None:
        for j in range(cons.d_N.shape[0]):
            G.append(cons.C_N[j] @ M[N])
            h.append(cons.d_N[j] - cons.C_N[j] @ X0[N])
    for k in range(N):
        D = E[k] - (E[k - 1] if k else 0.0)
        prev = u_prev if k == 0 else np.zeros(m)
        for i in range(m):
            if cons.du_max is not None:
                G.append(D[i])
                h.append(np.broadcast_to(cons.du_max, (m,))[i] + prev[i])
            if cons.du_min is not None:
                G.append(-D[i])
                h.append(-np.broadcast_to(cons.du_min, (m,))[i] - prev[i])
    return np.array(G), np.array(h)


def _paper_belief(paper, rng, E, sigma_scale=1.0):
    """Beliefs around the paper's prior mean (perturbed), covariance ``sigma_scale`` times a random SPD one."""
    theta = paper.theta0 + 0.05 * rng.standard_normal((E, 6))
    L = rng.standard_normal((E, 6, 6)) * 0.3
    Sigma = sigma_scale * (L @ np.swapaxes(L, -1, -2) + 0.2 * np.eye(6))
    return dm.Belief(theta, Sigma, 2)


# ----------------------------------------------------------------------------------------------------------------------
# validation


BAD = [
    ({"x_min": "a"}, dm.InvalidTypeError, "x_min"),
    ({"x_min": [[1.0]]}, dm.ShapeError, "x_min"),
    ({"x_max": [np.nan, 1.0]}, dm.NonFiniteError, "x_max"),
    ({"x_min": [np.inf, 0.0]}, dm.OutOfRangeError, "x_min"),
    ({"x_max": -np.inf}, dm.OutOfRangeError, "x_max"),
    ({"x_min": [1.0, 0.0], "x_max": [0.0, 1.0]}, dm.OutOfRangeError, "x_min, x_max"),
    ({"x_min": [0.0, 0.0, 0.0], "x_max": [1.0, 1.0]}, dm.ShapeError, "x_min, x_max"),
    ({"C": np.ones((2, 2))}, dm.ShapeError, "d:"),
    ({"d": [1.0]}, dm.ShapeError, "C, D"),
    ({"C": np.ones((2, 2)), "d": [1.0]}, dm.ShapeError, "C, d"),
    ({"D": np.ones((1, 1)), "d": [1.0, 2.0]}, dm.ShapeError, "D, d"),
    ({"C": np.ones(2), "d": [1.0]}, dm.ShapeError, "C:"),
    ({"C": [[np.inf, 0.0]], "d": [1.0]}, dm.NonFiniteError, "C"),
    ({"C": [[1.0, 0.0]], "d": 1.0}, dm.ShapeError, "d:"),
    ({"C_N": np.eye(2)}, dm.ShapeError, "d_N"),
    ({"d_N": [1.0, 1.0]}, dm.ShapeError, "C_N"),
    ({"C_N": np.eye(2), "d_N": [1.0]}, dm.ShapeError, "C_N, d_N"),
    ({"du_min": 0.5}, dm.OutOfRangeError, "du_min"),
    ({"du_max": [-0.1]}, dm.OutOfRangeError, "du_max"),
    ({"du_min": [np.nan]}, dm.NonFiniteError, "du_min"),
    ({"soft": ["x", "rate"]}, dm.OutOfRangeError, "soft"),
    ({"soft": 3}, dm.InvalidTypeError, "soft"),
    ({"slack_l1": 0.0}, dm.OutOfRangeError, "slack_l1"),
    ({"slack_l2": -1.0}, dm.OutOfRangeError, "slack_l2"),
    ({"slack_l1": np.inf}, dm.NonFiniteError, "slack_l1"),
    ({"fallback": "clip"}, dm.OutOfRangeError, "fallback"),
    ({"tighten": "chance"}, dm.OutOfRangeError, "tighten"),
    ({"kappa": -1.0}, dm.OutOfRangeError, "kappa"),
    ({"kappa": "1"}, dm.InvalidTypeError, "kappa"),
]


@pytest.mark.parametrize(("kwargs", "exc", "name"), BAD)
def test_bad_fields_raise_naming_the_field(kwargs, exc, name):
    with pytest.raises(exc) as info:
        MPCConstraints(**kwargs)
    assert str(info.value).startswith(name), str(info.value)
    assert "expected" in str(info.value) and "found" in str(info.value)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"x_min": [0.0, 0.0, 0.0]}, "constraints.x_min"),
        ({"x_max": [1.0]}, "constraints.x_max"),
        ({"C": np.ones((1, 3)), "d": [1.0]}, "constraints.C"),
        ({"D": np.ones((1, 2)), "d": [1.0]}, "constraints.D"),
        ({"C_N": np.ones((1, 1)), "d_N": [1.0]}, "constraints.C_N"),
        ({"du_min": [-1.0, -1.0]}, "constraints.du_min"),
        ({"du_max": [1.0, 1.0]}, "constraints.du_max"),
    ],
)
def test_sizes_are_checked_against_the_cost(paper, kwargs, name):
    cons = MPCConstraints(**kwargs)
    with pytest.raises(dm.ShapeError, match=name):
        check_constraints(cons, paper.cost)
    with pytest.raises(dm.ShapeError, match=name):
        dm.CEPolicy(paper.cost, constraints=cons)
    with pytest.raises(dm.InvalidTypeError, match="constraints"):
        dm.CEPolicy(paper.cost, constraints={"x_max": 1.0})


def test_from_dict_and_sizes():
    cons = MPCConstraints.from_dict({"x_max": [1.0, 2.0], "du_max": 0.5, "soft": "x"})
    assert cons.n == 2 and cons.m is None and cons.soft == frozenset({"x"}) and cons.rate_limited
    assert MPCConstraints(x_max=1.0).n is None
    with pytest.raises(dm.UnknownKeywordError, match="u_rate"):
        MPCConstraints.from_dict({"u_rate": 1.0})


def test_u_prev_is_required_with_rate_limits_and_checked(paper):
    pol = dm.CEPolicy(paper.cost, constraints=MPCConstraints(du_min=-1.0, du_max=1.0))
    with pytest.raises(dm.ShapeError, match=r"^u_prev"):
        pol(paper.x0, paper.belief0)
    with pytest.raises(dm.ShapeError, match=r"^u_prev"):
        pol(paper.x0, paper.belief0, u_prev=[0.0, 0.0])
    with pytest.raises(dm.OutOfRangeError, match=r"^u_prev"):
        pol(paper.x0, paper.belief0, u_prev=[11.0])
    with pytest.raises(dm.NonFiniteError, match=r"^u_prev"):
        pol(paper.x0, paper.belief0, u_prev=[np.nan])
    pol(paper.x0, paper.belief0, u_prev=[0.0])  # fine
    dm.CEPolicy(paper.cost, constraints=MPCConstraints(x_max=1.0))(paper.x0, paper.belief0)  # no rate: not needed


def test_make_policy_passes_the_constraints(paper):
    cons = MPCConstraints(x_max=1.0)
    assert dm.make_policy("ce", cost=paper.cost, constraints=cons).constraints is cons
    assert dm.make_policy("dual", cost=paper.cost, alpha=1.0, sigma_w2=SIGMA_W2, constraints=cons).constraints is cons
    assert dm.make_policy("oracle", cost=paper.cost, system=paper.system, constraints=cons).constraints is cons


# ----------------------------------------------------------------------------------------------------------------------
# the rows


@pytest.mark.parametrize(("n", "m", "N"), [(2, 1, 3), (3, 2, 4), (1, 1, 1)])
def test_row_residuals_are_bound_minus_the_simulated_state(n, m, N):
    rng = np.random.default_rng(10 * n + m + N)
    E = 4
    A = rng.standard_normal((E, n, n)) * 0.6
    B = rng.standard_normal((E, n, m))
    x0 = rng.standard_normal((E, n))
    U = rng.standard_normal((E, N, m))
    u_prev = rng.standard_normal((E, m))
    x_min = -rng.uniform(0.5, 2.0, n)
    x_max = rng.uniform(0.5, 2.0, n)
    x_min[0] = -np.inf  # left out
    C, D, d = rng.standard_normal((2, n)), rng.standard_normal((2, m)), rng.uniform(0.5, 1.0, 2)
    C_N, d_N = rng.standard_normal((3, n)), rng.uniform(0.5, 1.0, 3)
    du_min, du_max = -rng.uniform(0.1, 1.0, m), rng.uniform(0.1, 1.0, m)
    cons = MPCConstraints(x_min=x_min, x_max=x_max, C=C, D=D, d=d, C_N=C_N, d_N=d_N, du_min=du_min, du_max=du_max)
    rows = constraint_rows(cons, A, B, x0, N, u_prev=u_prev)
    expected_count = N * (2 * n - 1) + 2 * N + 3 + 2 * N * m
    assert rows.G.shape == (E, expected_count, N * m) and rows.h.shape == (E, expected_count)
    worst = 0.0
    for e in range(E):
        X = _simulate(A[e], B[e], x0[e], U[e])
        resid = rows.h[e] - rows.G[e] @ U[e].reshape(-1)
        for r in range(expected_count):
            g, k, i, side = rows.group[r], rows.step[r], rows.index[r], rows.side[r]
            if g == "x":
                want = x_max[i] - X[k, i] if side > 0 else X[k, i] - x_min[i]
            elif g == "stage":
                want = d[i] - C[i] @ X[k] - D[i] @ U[e, k]
            elif g == "terminal":
                want = d_N[i] - C_N[i] @ X[N]
            else:
                du = U[e, k, i] - (U[e, k - 1, i] if k else u_prev[e, i])
                want = du_max[i] - du if side > 0 else du - du_min[i]
            worst = max(worst, abs(resid[r] - want))
    assert worst <= 1e-12, worst
    assert not np.any(rows.group[rows.side < 0] == "x") or np.all(rows.index[(rows.group == "x") & (rows.side < 0)] > 0)


# ----------------------------------------------------------------------------------------------------------------------
# never-binding constraints: the unconstrained policies, to 1e-9


def test_far_bounds_give_the_unconstrained_policies(paper):
    rng = np.random.default_rng(3)
    E = 5
    belief = _paper_belief(paper, rng, E)
    x = rng.standard_normal((E, 2))
    u_prev = rng.uniform(-10.0, 10.0, (E, 1))
    far = MPCConstraints(
        x_min=-1e6, x_max=1e6, C=np.ones((1, 2)), D=np.ones((1, 1)), d=[1e6], C_N=np.eye(2), d_N=[1e6, 1e6],
        du_min=-1e6, du_max=1e6,
    )  # fmt: skip
    pairs = [
        (dm.CEPolicy(paper.cost), dm.CEPolicy(paper.cost, constraints=far)),
        (
            dm.DualPolicy(paper.cost, alpha=paper.alpha, sigma_w2=SIGMA_W2),
            dm.DualPolicy(paper.cost, alpha=paper.alpha, sigma_w2=SIGMA_W2, constraints=far),
        ),
        (dm.OraclePolicy(paper.cost, paper.system), dm.OraclePolicy(paper.cost, paper.system, constraints=far)),
    ]
    for plain, constrained in pairs:
        r0 = plain(x, belief)
        r1 = constrained(x, belief, u_prev=u_prev)
        assert np.max(np.abs(r1.U - r0.U)) <= 1e-9 and np.max(np.abs(r1.u - r0.u)) <= 1e-9, type(plain).__name__
        assert isinstance(r1.qp, QPSolution) and not np.any(r1.info["fallback"])
    dual = pairs[1][0](x, belief)
    assert np.all(dual.lambda_min_L < 0) and np.all(dual.qp.lambda_min < 0)  # the dual QPs are non-convex


# ----------------------------------------------------------------------------------------------------------------------
# fallback, soft constraints


def test_infeasible_hard_problem_falls_back_to_the_soft_one(paper):
    belief = paper.belief0
    x = np.array([[0.1, 0.0], [3.0, 2.0], [0.2, -0.1]])  # item 1: x_1[0] > 3 whatever u_0 in [-10, 10]
    hard = MPCConstraints(x_max=[0.3, np.inf], C_N=[[0.0, 1.0]], d_N=[0.5])
    soft_all = MPCConstraints(x_max=[0.3, np.inf], C_N=[[0.0, 1.0]], d_N=[0.5], soft=("x", "stage", "terminal"))
    for make in (
        lambda c: dm.CEPolicy(paper.cost, constraints=c),
        lambda c: dm.DualPolicy(paper.cost, alpha=paper.alpha, sigma_w2=SIGMA_W2, constraints=c),
    ):
        r = make(hard)(x, belief)
        assert r.info["fallback"].tolist() == [False, True, False]
        assert r.qp.status[1] == STATUS_INFEASIBLE
        s = make(soft_all)(x[1], belief)
        assert np.max(np.abs(r.U[1] - s.U)) <= 1e-9
        assert np.max(np.abs(r.info["slack"][1] - s.info["slack"])) <= 1e-9 and r.info["slack"][1].max() > 1.0
        assert np.all(r.info["slack"][[0, 2]] == 0.0)
        with pytest.raises(dm.InfeasibleError, match=r"^constraints\.fallback") as info:
            make(MPCConstraints(x_max=[0.3, np.inf], fallback="raise"))(x, belief)
        assert "(1,)" in str(info.value)


def test_soft_slack_is_the_violation_of_the_predicted_state(paper):
    rng = np.random.default_rng(11)
    E = 6
    belief = _paper_belief(paper, rng, E)
    x = rng.uniform(-2.0, 2.0, (E, 2))
    cons = MPCConstraints(
        x_min=[-0.2, -0.3], x_max=[0.2, 0.3], C_N=[[1.0, 1.0]], d_N=[0.1], C=[[0.0, 1.0]], D=[[0.1]], d=[0.2],
        soft=("x", "stage", "terminal"),
    )  # fmt: skip
    worst, positive = 0.0, 0
    for pol in (
        dm.CEPolicy(paper.cost, constraints=cons),
        dm.DualPolicy(paper.cost, alpha=paper.alpha, sigma_w2=SIGMA_W2, constraints=cons),
    ):
        r = pol(x, belief)
        rows = r.info["rows"]
        for e in range(E):
            X = _simulate(belief.A[e], belief.B[e], x[e], r.U[e])
            for j in range(rows.n_state):
                g, k, i, side = rows.group[j], rows.step[j], rows.index[j], rows.side[j]
                if g == "x":
                    v = X[k, i] - cons.x_max[i] if side > 0 else cons.x_min[i] - X[k, i]
                elif g == "stage":
                    v = cons.C[i] @ X[k] + cons.D[i] @ r.U[e, k] - cons.d[i]
                else:
                    v = cons.C_N[i] @ X[k] - cons.d_N[i]
                worst = max(worst, abs(r.info["slack"][e, j] - max(v, 0.0)))
                positive += v > 1e-6
    assert worst <= 1e-9, worst
    assert positive >= 10  # the test measures violated rows, not only zeros


# ----------------------------------------------------------------------------------------------------------------------
# independent solvers


def _daqp(H, f, lb, ub, G, h):
    import daqp

    k, r = f.shape[0], h.shape[0]
    A = np.concatenate([np.eye(k), G])
    bu = np.concatenate([ub, h])
    bl = np.concatenate([lb, np.full(r, -1e30)])
    sense = np.zeros(k + r, np.int32)
    x, _f, exitflag, _info = daqp.solve(
        np.ascontiguousarray(H), np.ascontiguousarray(f), np.ascontiguousarray(A[k:]), bu, bl, sense, primal_tol=1e-10
    )
    return np.asarray(x), exitflag


def _simulated_cost(A, B, x0, Lstage, P, N, m):
    """H, f of sum_k z_k' L z_k + x_N' P x_N over U from the simulated affine map (1/2 U'HU + f'U + const)."""
    n = A.shape[0]
    X0, M = _affine(A, B, x0, N, m)
    H = np.zeros((N * m, N * m))
    f = np.zeros(N * m)
    for k in range(N):
        Tk = np.concatenate([M[k], np.eye(N * m)[k * m : (k + 1) * m]])
        sk = np.concatenate([X0[k], np.zeros(m)])
        H += 2.0 * Tk.T @ Lstage @ Tk
        f += 2.0 * Tk.T @ Lstage @ sk
    H += 2.0 * M[N].T @ P @ M[N]
    f += 2.0 * M[N].T @ P @ X0[N]
    assert Lstage.shape == (n + m, n + m)
    return 0.5 * (H + H.T), f


def test_constrained_ce_against_daqp(paper):
    rng = np.random.default_rng(21)
    E = 40
    belief = _paper_belief(paper, rng, E)
    x = rng.uniform(-1.0, 1.0, (E, 2))
    u_prev = rng.uniform(-3.0, 3.0, (E, 1))
    cons = MPCConstraints(
        x_min=[-1.2, -0.9], x_max=[1.2, 0.9], C=[[0.5, 1.0]], D=[[0.05]], d=[1.0], C_N=[[1.0, 0.5]], d_N=[0.7],
        du_min=-4.0, du_max=4.0,
    )  # fmt: skip
    r = dm.CEPolicy(paper.cost, constraints=cons)(x, belief, u_prev=u_prev)
    cost = paper.cost
    worst, binding, solved = 0.0, 0, 0
    for e in range(E):
        A, B = belief.A[e], belief.B[e]
        H, f = _simulated_cost(A, B, x[e], cost.stage, cost.P, cost.N, 1)
        G, h = _rows_from_simulation(cons, A, B, x[e], u_prev[e], cost.N)
        U, flag = _daqp(H, f, cost.lb, cost.ub, G, h)
        if flag != 1:  # DAQP: infeasible; the policy must have fallen back
            assert r.info["fallback"][e], (e, flag)
            continue
        assert not r.info["fallback"][e]
        solved += 1
        worst = max(worst, float(np.max(np.abs(r.u[e] - U[:1]))))
        binding += int(np.any(np.abs(G @ U - h) <= 1e-8))
    assert worst <= 1e-7, worst
    assert solved >= 25 and binding >= 10 and solved < E, (solved, binding)  # binding rows and fallbacks both seen


def test_constrained_nonconvex_dual_against_scip(paper):
    from tests.qp.reference import scip_global

    rng = np.random.default_rng(5)
    E = 4
    belief = _paper_belief(paper, rng, E, sigma_scale=0.05)
    x = rng.uniform(-0.8, 0.8, (E, 2))
    cons = MPCConstraints(x_min=[-1.0, -1.0], x_max=[0.5, 1.0], C_N=[[1.0, 1.0]], d_N=[0.8])
    pol = dm.DualPolicy(paper.cost, alpha=paper.alpha, sigma_w2=SIGMA_W2, constraints=cons)
    r = pol(x, belief)
    start = time.perf_counter()
    worst, nonconvex, binding = 0.0, 0, 0
    for e in range(E):
        A, B, Sigma = belief.A[e], belief.B[e], belief.Sigma[e]
        W = np.einsum("iaja->ij", Sigma.reshape(3, 2, 3, 2)) / SIGMA_W2  # [W]_ij = tr(Sigma_ij) / sigma_w^2
        L = paper.cost.stage - paper.alpha * W
        H, f = _simulated_cost(A, B, x[e], L, paper.cost.P, paper.cost.N, 1)
        G, h = _rows_from_simulation(cons, A, B, x[e], np.zeros(1), paper.cost.N)
        nonconvex += np.linalg.eigvalsh(H)[0] < 0
        s = scip_global(H, f, paper.cost.lb, paper.cost.ub, G, h, time_limit=5.0)
        assert s.proved_optimal, s.status
        worst = max(worst, float(np.max(np.abs(r.u[e] - s.u[:1]))))
        binding += int(np.any(np.abs(G @ s.u - h) <= 1e-6))
    assert worst <= 1e-7, worst
    assert nonconvex == E and binding >= 2, (nonconvex, binding)
    assert time.perf_counter() - start < 20.0


# ----------------------------------------------------------------------------------------------------------------------
# input-rate limits


@pytest.mark.parametrize("kind", ["ce", "dual", "oracle"])
def test_rate_limits_hold_with_the_previous_input(paper, kind):
    rng = np.random.default_rng(31)
    E = 6
    belief = _paper_belief(paper, rng, E)
    x = rng.uniform(-2.0, 2.0, (E, 2))
    u_prev = rng.uniform(-5.0, 5.0, (E, 1))
    lo, hi = -0.5, 0.8
    cons = MPCConstraints(du_min=lo, du_max=hi)
    kw = {"ce": {}, "dual": {"alpha": paper.alpha, "sigma_w2": SIGMA_W2}, "oracle": {"system": paper.system}}[kind]
    free = dm.make_policy(kind, cost=paper.cost, **kw)(x, belief)
    r = dm.make_policy(kind, cost=paper.cost, constraints=cons, **kw)(x, belief, u_prev=u_prev)
    steps = np.diff(np.concatenate([u_prev[:, None, :], r.U], axis=1), axis=1)
    assert np.all(steps >= lo - 1e-9) and np.all(steps <= hi + 1e-9)
    assert np.any(np.abs(steps - hi) <= 1e-9) or np.any(np.abs(steps - lo) <= 1e-9)  # binding
    free_steps = np.diff(np.concatenate([u_prev[:, None, :], free.U], axis=1), axis=1)
    assert np.any((free_steps < lo) | (free_steps > hi))
    assert np.max(np.abs(r.u - free.u)) > 1e-3


# ----------------------------------------------------------------------------------------------------------------------
# cautious tightening


def test_propagated_std_against_monte_carlo_and_finite_differences(paper):
    rng = np.random.default_rng(41)
    n, m, N = 2, 1, 3
    A, B = paper.A0, paper.B0
    theta = dm.vec(np.concatenate([A, B], axis=1))
    x0 = np.array([0.4, -0.3])
    U = rng.uniform(-2.0, 2.0, (N, m))
    J = state_sensitivity(A, B, x0, U)
    assert J.shape == (N + 1, n, n * (n + m)) and np.all(J[0] == 0.0)

    def states(th):
        Th = dm.mat(th, n)
        return _simulate(Th[:, :n], Th[:, n:], x0, U)

    # finite differences: x_k(theta) is a polynomial of degree k in theta; central differences err by O(h^2)
    hstep = 1e-6
    Jfd = np.stack([(states(theta + hstep * e) - states(theta - hstep * e)) / (2 * hstep) for e in np.eye(6)], -1)
    fd_err = float(np.max(np.abs(J - Jfd)) / np.max(np.abs(J)))
    assert fd_err <= 1e-7, fd_err
    # Monte Carlo at a small covariance: the first-order std is exact up to O(sigma) relative (the neglected
    # second-order terms of x_k(theta)); with 20000 draws the sample std has a relative standard error of
    # 1/sqrt(2 * 20000) = 0.5%, so a 3% tolerance is six standard errors plus the O(sigma) = O(1e-3) bias
    Lc = rng.standard_normal((6, 6)) * 0.3
    Sigma = 1e-6 * (Lc @ Lc.T + 0.1 * np.eye(6))
    draws = rng.multivariate_normal(theta, Sigma, size=20000)
    X = np.array([states(th) for th in draws])
    mc = X[:, 1:].std(axis=0)
    first = np.sqrt(np.einsum("kip,pq,kiq->ki", J, Sigma, J))[1:]
    rel = float(np.max(np.abs(mc - first) / first))
    assert rel <= 0.03, rel
    # the back-off of the rows is kappa times that std along each row's direction
    cons = MPCConstraints(x_max=[1.0, 1.0], C_N=[[1.0, -1.0]], d_N=[1.0], tighten="sigma", kappa=2.0)
    rows = constraint_rows(cons, A, B, x0, N)
    back = row_backoff(rows, J, Sigma, 2.0)
    np.testing.assert_allclose(back[: 2 * N], 2.0 * first.reshape(-1), rtol=1e-12)
    c = np.array([1.0, -1.0])
    np.testing.assert_allclose(back[-1], 2.0 * np.sqrt(c @ J[N] @ Sigma @ J[N].T @ c), rtol=1e-12)


def test_tightening_backs_the_bounds_off_and_kappa_zero_is_no_tightening(paper):
    rng = np.random.default_rng(51)
    E = 5
    belief = _paper_belief(paper, rng, E, sigma_scale=1e-3)
    x = rng.uniform(-0.5, 0.5, (E, 2))
    base = {"x_min": [-0.5, -0.6], "x_max": [0.5, 0.6]}
    for make in (
        lambda c: dm.CEPolicy(paper.cost, constraints=c),
        lambda c: dm.DualPolicy(paper.cost, alpha=paper.alpha, sigma_w2=SIGMA_W2, constraints=c),
    ):
        plain = make(MPCConstraints(**base))(x, belief)
        zero = make(MPCConstraints(**base, tighten="sigma", kappa=0.0))(x, belief)
        assert np.array_equal(zero.U, plain.U) and np.all(zero.info["backoff"] == 0.0)
        tight = make(MPCConstraints(**base, tighten="sigma", kappa=3.0))(x, belief)
        back = tight.info["backoff"]
        assert back.shape == (E, 4 * paper.cost.N) and np.all(back > 0.0)
        # the plan respects the backed-off bounds (prediction with the posterior mean)
        rows = tight.info["rows"]
        for e in range(E):
            if tight.info["fallback"][e]:
                continue
            X = _simulate(belief.A[e], belief.B[e], x[e], tight.U[e])
            for j in range(rows.n_state):
                k, i, side = rows.step[j], rows.index[j], rows.side[j]
                if side > 0:
                    assert X[k, i] <= base["x_max"][i] - back[e, j] + 1e-9
                else:
                    assert X[k, i] >= base["x_min"][i] + back[e, j] - 1e-9
        assert np.max(np.abs(tight.u - plain.u)) > 1e-4
    # the oracle has no covariance: nothing is backed off
    o_plain = dm.OraclePolicy(paper.cost, paper.system, constraints=MPCConstraints(**base))(x)
    o_tight = dm.OraclePolicy(paper.cost, paper.system, constraints=MPCConstraints(**base, tighten="sigma", kappa=3.0))(
        x
    )
    assert np.array_equal(o_plain.U, o_tight.U) and "backoff" not in o_tight.info


def test_nonconvex_raise_still_names_alpha_with_constraints(paper):
    pol = dm.DualPolicy(
        paper.cost, alpha=paper.alpha, sigma_w2=SIGMA_W2, nonconvex="raise", constraints=MPCConstraints(x_max=1.0)
    )
    with pytest.raises(dm.NonConvexError, match=r"^alpha: expected alpha below"):
        pol(paper.x0, paper.belief0)
    clipped = dm.DualPolicy(
        paper.cost, alpha=paper.alpha, sigma_w2=SIGMA_W2, nonconvex="clip", constraints=MPCConstraints(x_max=1.0)
    )(paper.x0, paper.belief0)
    assert clipped.alpha < paper.alpha and clipped.info["status"] == 0


@pytest.mark.parametrize("kind", ["ce", "dual", "oracle"])
def test_constrained_policies_keep_the_protocol(paper, kind):
    """Soft, tightened constraints: batching, input box, unchanged arguments (check_policy)."""
    cons = MPCConstraints(x_min=-0.5, x_max=[0.5, 0.5], soft="x", tighten="sigma", kappa=0.5)
    kw = {"ce": {}, "dual": {"alpha": paper.alpha, "sigma_w2": SIGMA_W2}, "oracle": {"system": paper.system}}[kind]
    dm.check_policy(dm.make_policy(kind, cost=paper.cost, constraints=cons, **kw), paper.cost)
