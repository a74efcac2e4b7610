"""Tests of :mod:`dualmpc.policies.base`: MPCCost, PolicyResult, the Policy protocol, as_policy and the argument checks."""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ShapeError
from dualmpc.policies.base import (
    call_keywords,
    check_belief,
    check_rng,
    check_state,
    check_step,
    is_randomized,
    require_rng,
)
from tests.policies.helpers import builtin_policies

# ----------------------------------------------------------------------------------------------------------------------
# as_policy and FunctionPolicy


def test_as_policy_wraps_a_plain_function(paper):
    def feedback(x, belief):
        return -(x @ np.array([[1.0], [2.0]]))  # u = -K x, (..., 2) -> (..., 1)

    pol = dm.as_policy(feedback, m=1)
    assert isinstance(pol, dm.FunctionPolicy) and isinstance(pol, dm.Policy)
    res = pol(np.array([[0.4, 0.1], [1.0, -1.0]]), paper.belief0)
    assert isinstance(res, dm.PolicyResult)
    np.testing.assert_allclose(res.u, [[-0.6], [1.0]], rtol=1e-15)  # -(0.4 + 0.2) rounds once
    np.testing.assert_allclose(pol(paper.x0, paper.belief0).u, [-0.6], rtol=1e-15)  # unbatched, as above
    # a constant output is broadcast to the batch
    const = dm.as_policy(lambda x, b: np.array([0.5]), m=1)
    np.testing.assert_array_equal(const(np.zeros((3, 2)), paper.belief0).u, np.full((3, 1), 0.5))
    # a function returning a PolicyResult passes it through
    pr = dm.PolicyResult(u=np.array([1.0]))
    assert dm.as_policy(lambda x, b: pr, m=1)(paper.x0, paper.belief0) is pr
    # built-in policies pass through unchanged
    ce = dm.CEPolicy(paper.cost)
    assert dm.as_policy(ce, m=1) is ce
    with pytest.raises(dm.ShapeError, match="policy output u"):
        dm.as_policy(lambda x, b: np.zeros(2), m=1)(paper.x0, paper.belief0)
    with pytest.raises(dm.InvalidTypeError, match="fn: expected a callable"):
        dm.as_policy(3.0, m=1)


def test_function_policy_passes_t_and_rng_only_where_the_function_takes_them(paper):
    seen = {}

    def plain(x, belief):
        return np.zeros(1)

    def timed(x, belief, *, t):
        seen["t"] = t
        return np.zeros(1)

    def drawing(x, belief, t=0, rng=None):
        seen["rng"] = rng
        return np.full(1, rng.standard_normal())

    def anything(x, belief, **kw):
        seen["kw"] = sorted(kw)
        return np.zeros(1)

    g = np.random.default_rng(3)
    assert dm.as_policy(plain, m=1)(paper.x0, paper.belief0, t=4, rng=g).u.shape == (1,)
    dm.as_policy(timed, m=1)(paper.x0, paper.belief0, t=4, rng=g)
    assert seen["t"] == 4
    u = dm.as_policy(drawing, m=1)(paper.x0, paper.belief0, t=4, rng=np.random.default_rng(3)).u
    assert seen["rng"] is not None and u[0] == np.random.default_rng(3).standard_normal()
    dm.as_policy(anything, m=1)(paper.x0, paper.belief0, t=1, rng=g)
    assert seen["kw"] == ["rng", "t"]
    assert call_keywords(plain) == frozenset() and call_keywords(timed) == {"t"}
    assert call_keywords(drawing) == call_keywords(anything) == {"t", "rng"}
    assert call_keywords(np.add) == frozenset()  # a ufunc has no inspectable signature


def test_randomized_is_declared_or_read_from_the_signature(paper):
    rand = {type(p).__name__: is_randomized(p) for p in builtin_policies(paper.cost, paper.system, paper.sigma_w2)}
    assert rand == {
        "CEPolicy": False,
        "DualPolicy": False,
        "OraclePolicy": False,
        "ExcitedCEPolicy": True,
        "ThompsonPolicy": True,
        "HorizonDualPolicy": False,
        "FunctionPolicy": False,
    }
    assert is_randomized(lambda x, b, *, rng: 0.0) and not is_randomized(lambda x, b: 0.0)
    assert dm.as_policy(lambda x, b, *, rng: np.zeros(1), m=1).randomized

    class Declared:
        randomized = False

        def __call__(self, x, belief, *, t=0, rng=None):
            return dm.PolicyResult(u=np.zeros(1))

    assert not is_randomized(Declared()) and not dm.as_policy(Declared(), m=1).randomized


def test_function_policy_checks_the_belief_and_the_state(paper):
    pol = dm.as_policy(lambda x, b: np.zeros(1), m=1)
    with pytest.raises(InvalidTypeError, match="belief: expected a Belief, found ndarray"):
        pol(paper.x0, paper.theta0)
    two_inputs = dm.Belief(np.zeros(8), np.eye(8), 2)  # n = 2, m = 2
    with pytest.raises(ShapeError, match=r"belief: expected m = 1 \(the policy's input width\), found n = 2, m = 2"):
        pol(paper.x0, two_inputs)
    with pytest.raises(ShapeError, match=r"x: expected shape \(\.\.\., 2,\), found \(3,\)"):
        pol(np.zeros(3), paper.belief0)
    with pytest.raises(dm.NonFiniteError, match="x"):
        pol(np.array([np.nan, 0.0]), paper.belief0)
    with pytest.raises(OutOfRangeError, match="t: expected an integer >= 0"):
        pol(paper.x0, paper.belief0, t=-1)
    with pytest.raises(InvalidTypeError, match="rng"):
        pol(paper.x0, paper.belief0, rng=np.random.RandomState(0))  # type: ignore[arg-type]
    with pytest.raises(InvalidTypeError, match="fn: expected a callable"):
        dm.FunctionPolicy(fn=3.0, m=1)  # type: ignore[arg-type]


def test_every_builtin_policy_passes_through_as_policy_and_is_a_policy(paper):
    for pol in builtin_policies(paper.cost, paper.system, paper.sigma_w2):
        assert isinstance(pol, dm.Policy)
        assert dm.as_policy(pol, m=1) is pol
        if not isinstance(pol, dm.FunctionPolicy):
            with pytest.raises(
                ShapeError, match=f"fn: expected a policy with m = 2 inputs, found a {type(pol).__name__}"
            ):
                dm.as_policy(pol, m=2)


# ----------------------------------------------------------------------------------------------------------------------
# PolicyResult


def test_policy_result_info_is_an_empty_read_only_mapping_by_default():
    r = dm.PolicyResult(u=np.zeros(1))
    assert dict(r.info) == {}
    diag = {"iterations": np.array(3)}
    r2 = dm.PolicyResult(u=np.zeros(1), info=diag)
    diag["iterations"] = np.array(4)  # the result keeps its own copy of the mapping
    assert r2.info["iterations"] == 3
    with pytest.raises(TypeError):
        r2.info["status"] = 0  # type: ignore[index]
    with pytest.raises(InvalidTypeError, match="info: expected a mapping"):
        dm.PolicyResult(u=np.zeros(1), info=[1, 2])  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------------------------
# the shared argument checks


def test_argument_checks_name_the_argument(paper):
    np.testing.assert_array_equal(check_state([[1, 2]], 2), [[1.0, 2.0]])
    with pytest.raises(ShapeError, match="x: expected shape"):
        check_state(np.zeros(3), 2)
    b0 = paper.belief0
    assert check_belief(b0, paper.cost) is b0
    with pytest.raises(InvalidTypeError, match="belief: expected a Belief, found NoneType"):
        check_belief(None, paper.cost)
    with pytest.raises(ShapeError, match=r"belief: expected n = 2, m = 1 \(from the cost\), found n = 2, m = 2"):
        check_belief(dm.Belief(np.zeros(8), np.eye(8), 2), paper.cost)
    assert check_step(np.int64(5)) == 5
    for bad, err in ((1.5, InvalidTypeError), (True, InvalidTypeError), (-1, OutOfRangeError)):
        with pytest.raises(err, match="t: expected an integer"):
            check_step(bad)
    g = np.random.default_rng(0)
    assert check_rng(None) is None and check_rng(g) is g and require_rng(g) is g
    for bad in (None, 3, np.random.RandomState(0)):
        with pytest.raises(InvalidTypeError, match=r"rng: expected a numpy.random.Generator, e.g. .*SeedSequence"):
            require_rng(bad, "MyPolicy")
    with pytest.raises(InvalidTypeError, match=r"MyPolicy draws random numbers.*found NoneType"):
        require_rng(None, "MyPolicy")
    with pytest.raises(InvalidTypeError, match="rng"):
        check_rng(3)


# ----------------------------------------------------------------------------------------------------------------------
# MPCCost


def test_mpccost_from_dict_and_derived_arrays(paper):
    c = dm.MPCCost.from_dict({"Q": paper.Q, "R": 1.0, "P": paper.P, "N": 3, "u_min": -10, "u_max": 10})
    np.testing.assert_array_equal(c.R, [[1.0]])  # a scalar weight is a 1 x 1 matrix
    np.testing.assert_array_equal(c.lb, np.full(3, -10.0))
    np.testing.assert_array_equal(c.ub, np.full(3, 10.0))
    np.testing.assert_array_equal(c.stage, np.diag([10.0, 1.0, 1.0]))
    assert (c.n, c.m, c.N) == (2, 1, 3)
    with pytest.raises(ValueError, match="read-only"):
        c.Q[0, 0] = 1.0
    c2 = dm.MPCCost(Q=np.eye(2), R=np.eye(2), P=np.eye(2), N=2, u_min=[-1.0, -2.0], u_max=[1.0, 2.0])
    np.testing.assert_array_equal(c2.lb, [-1.0, -2.0, -1.0, -2.0])  # time-major stacking of U


# ----------------------------------------------------------------------------------------------------------------------
# MPCCost: infinite input bounds


def test_mpccost_accepts_infinite_bounds_and_ce_mpc_solves_unbounded_inputs(paper):
    cost = dm.MPCCost(Q=paper.Q, R=paper.R, P=paper.P, N=paper.N, u_min=-np.inf, u_max=np.inf)
    assert cost.u_min.tolist() == [-np.inf] and cost.u_max.tolist() == [np.inf]
    belief = dm.Belief(np.concatenate([dm.vec(np.hstack([paper.A0, paper.B0]))]), np.eye(6), 2)
    res = dm.CEPolicy(cost)(np.array([[5.0, 1.0]]), belief)
    assert np.all(np.isfinite(res.u)) and int(res.qp.status[0]) == 0  # certified (0 = optimal)
    one_sided = dm.MPCCost(Q=paper.Q, R=paper.R, P=paper.P, N=paper.N, u_min=-np.inf, u_max=1.0)
    assert one_sided.u_max.tolist() == [1.0]


@pytest.mark.parametrize(
    ("u_min", "u_max", "exc", "named"),
    [
        (np.nan, 1.0, dm.NonFiniteError, "u_min: expected numbers or +-inf, found NaN"),
        (-1.0, np.nan, dm.NonFiniteError, "u_max: expected numbers or +-inf, found NaN"),
        (np.inf, np.inf, OutOfRangeError, "u_min: expected u_min < +inf"),
        (-np.inf, -np.inf, OutOfRangeError, "u_max: expected u_max > -inf"),
        (1.0, -np.inf, OutOfRangeError, "u_max: expected u_max > -inf"),
        (2.0, 1.0, OutOfRangeError, "expected u_min <= u_max"),
    ],
)
def test_mpccost_refuses_nan_and_empty_boxes(paper, u_min, u_max, exc, named):
    with pytest.raises(exc, match=named.replace("+", r"\+").replace("(", r"\(")):
        dm.MPCCost(Q=paper.Q, R=paper.R, P=paper.P, N=paper.N, u_min=u_min, u_max=u_max)


# ----------------------------------------------------------------------------------------------------------------------
# batches that do not broadcast; zero states or inputs


@pytest.mark.parametrize("kind", ["ce", "dual", "function"])
def test_policy_call_refuses_a_state_batch_that_does_not_broadcast_with_the_belief(paper, kind):
    belief = dm.Belief(np.zeros((4, 6)), np.eye(6), 2)
    pol = {
        "ce": dm.CEPolicy(paper.cost),
        "dual": dm.DualPolicy(paper.cost, alpha=1e-4, sigma_w2=paper.system.sigma_w2),
        "function": dm.as_policy(lambda x, b: np.zeros((*x.shape[:-1], 1)), m=1),
    }[kind]
    with pytest.raises(ShapeError) as info:
        pol(np.zeros((5, 2)), belief)
    assert str(info.value) == "x, belief: expected batch shapes that broadcast together, found x (5,), belief (4,)"


def test_mpccost_refuses_zero_states_or_inputs():
    with pytest.raises(ShapeError, match=r"^Q: expected shape \(n, n\) with n >= 1 states, found \(0, 0\)$"):
        dm.MPCCost(Q=np.zeros((0, 0)), R=[[1.0]], P=np.zeros((0, 0)), N=2, u_min=-1.0, u_max=1.0)
    with pytest.raises(ShapeError, match=r"^R: expected shape \(m, m\) with m >= 1 inputs, found \(0, 0\)$"):
        dm.MPCCost(Q=np.eye(2), R=np.zeros((0, 0)), P=np.eye(2), N=2, u_min=np.zeros(0), u_max=np.zeros(0))
