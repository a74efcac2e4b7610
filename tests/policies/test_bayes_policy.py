"""BayesOptimalPolicy: the DP's input behind the Policy protocol (dualmpc.policies.bayes)."""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ShapeError
from dualmpc.model.bayes import DPGrid, ScalarGainProblem, solve_bayes_dp
from dualmpc.policies.bayes import BayesOptimalPolicy
from dualmpc.policies.check import check_policy

PROBLEM = ScalarGainProblem(a=1.0, sigma_w2=0.25, q=1.0, r=1.0, q_T=1.0, u_min=-2.0, u_max=2.0, T=10)


@pytest.fixture(scope="module")
def policy():
    grid = DPGrid(x_max=5.0, n_x=9, mu_min=-2.0, mu_max=3.0, n_mu=11, s2_min=1e-3, s2_max=0.5, n_s2=4,
                  n_u=21, n_quad=6, u_tol=1e-6)  # fmt: skip
    return BayesOptimalPolicy(solve_bayes_dp(PROBLEM, grid, threads=1), threads=1)


def _belief(mu, s2):
    mu, s2 = np.broadcast_arrays(np.asarray(mu, float), np.asarray(s2, float))
    theta = np.stack([np.ones_like(mu), mu], axis=-1)
    Sigma = np.zeros((*mu.shape, 2, 2))
    Sigma[..., 0, 0] = 1e-6
    Sigma[..., 1, 1] = s2
    return dm.Belief(theta, Sigma, 1)


def test_check_policy_passes(policy):
    belief = _belief([0.5, 0.8, -0.3, 1.5], [0.5, 0.1, 0.2, 0.01])
    check_policy(policy, policy.cost, belief=belief, seed=3)


def test_input_is_the_solution_policy_at_the_gain_belief(policy):
    x = np.array([[1.0], [-0.4], [3.0]])
    belief = _belief([0.5, 1.2, -0.7], [0.5, 0.05, 0.2])
    r = policy(x, belief, t=2)
    assert r.u.shape == (3, 1)
    want = policy.solution.policy(2, x[:, 0], [0.5, 1.2, -0.7], [0.5, 0.05, 0.2])
    np.testing.assert_array_equal(r.u[:, 0], want)
    # the belief over a is not read
    other = dm.Belief(belief.theta + np.array([0.3, 0.0]), belief.Sigma, 1)
    np.testing.assert_array_equal(policy(x, other, t=2).u, r.u)


def test_beyond_the_horizon_and_bad_input(policy):
    b = _belief(0.5, 0.5)
    policy(np.array([1.0]), b, t=PROBLEM.T - 1)
    with pytest.raises(OutOfRangeError, match=f"t: expected an integer <= {PROBLEM.T - 1}, found {PROBLEM.T}"):
        policy(np.array([1.0]), b, t=PROBLEM.T)
    with pytest.raises(ShapeError, match="x: expected shape"):
        policy(np.array([1.0, 2.0]), b)
    with pytest.raises(InvalidTypeError, match="solution: expected a BayesDPSolution"):
        BayesOptimalPolicy("sol")  # type: ignore[arg-type]
    with pytest.raises(OutOfRangeError, match="threads: expected an integer >= 1, found 0"):
        BayesOptimalPolicy(policy.solution, threads=0)
