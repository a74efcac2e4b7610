"""Tests of :func:`dualmpc.policies.check.check_policy`: every built-in policy passes, and each check can fail."""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.exceptions import PolicyCheckError
from dualmpc.policies.base import require_rng
from dualmpc.policies.check import CHECKS, check_policy
from tests.helpers import three_state_two_input_config
from tests.policies.helpers import BUILTIN_KINDS, builtin_policy

# ----------------------------------------------------------------------------------------------------------------------
# every built-in policy honours the protocol


@pytest.mark.parametrize("kind", BUILTIN_KINDS)
def test_builtin_policies_pass_on_the_paper_cost(paper, kind):
    check_policy(builtin_policy(kind, paper.cost, paper.system, paper.sigma_w2), paper.cost)


@pytest.mark.parametrize("kind", BUILTIN_KINDS)
def test_builtin_policies_pass_at_the_papers_prior(paper, kind):
    """Sigma_0 = I: the dual QP is non-convex and solved by enumeration (D-NONCONVEX); still every check holds."""
    check_policy(builtin_policy(kind, paper.cost, paper.system, paper.sigma_w2), paper.cost, belief=paper.belief0)


@pytest.mark.parametrize("kind", BUILTIN_KINDS)
def test_builtin_policies_pass_with_three_states_two_inputs_and_a_given_belief_batch(kind):
    cfg = three_state_two_input_config()
    system, cost = cfg.system.build(), cfg.cost.build()
    theta0, Sigma0 = cfg.prior.build(system)
    rng = np.random.default_rng(5)
    theta = theta0 + 0.01 * rng.standard_normal((3, system.p))
    belief = dm.Belief(theta, np.array([1e-3, 1e-2, 1e-4])[:, None, None] * Sigma0, system.n)
    check_policy(builtin_policy(kind, cost, system, system.sigma_w2, alpha=0.01), cost, belief=belief, seed=11)


def test_check_policy_validates_its_own_arguments(paper):
    ce = dm.CEPolicy(paper.cost)
    with pytest.raises(dm.InvalidTypeError, match="cost: expected an MPCCost"):
        check_policy(ce, "cost")  # type: ignore[arg-type]
    with pytest.raises(dm.OutOfRangeError, match="seed"):
        check_policy(ce, paper.cost, seed=-1)
    with pytest.raises(dm.ShapeError, match="belief: expected n = 2, m = 1"):
        check_policy(ce, paper.cost, belief=dm.Belief(np.zeros(8), np.eye(8), 2))
    deep = dm.Belief(np.broadcast_to(paper.theta0, (2, 2, 6)), paper.Sigma0, 2)
    with pytest.raises(dm.ShapeError, match=r"belief: expected batch shape \(\) or \(B,\), found \(2, 2\)"):
        check_policy(ce, paper.cost, belief=deep)


def test_policy_check_error_is_ours_and_a_value_error():
    assert issubclass(PolicyCheckError, dm.DualMPCError) and issubclass(PolicyCheckError, ValueError)
    assert "PolicyCheckError" in dm.exceptions.__all__


# ----------------------------------------------------------------------------------------------------------------------
# hand-made bad policies: each check can fail


class Good:
    """A policy that honours the protocol (CE MPC); each subclass below breaks one rule."""

    def __init__(self, cost: dm.MPCCost) -> None:
        self.cost = cost
        self.ce = dm.CEPolicy(cost)

    def __call__(self, x, belief, *, t=0, rng=None):
        return self.result(x, belief, rng, self.ce(x, belief, t=t, rng=rng).u)

    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=u)

    def clip(self, u):
        return np.clip(u, self.cost.u_min, self.cost.u_max)


class NeedsKeywords(Good):
    def __call__(self, x, belief, *, t, rng):  # t and rng without defaults
        return super().__call__(x, belief, t=t, rng=rng)


class AsksWronglyForNothing(Good):
    def __call__(self, x, belief, *, t=0, rng=None):
        if rng is None:
            raise dm.InvalidTypeError("give me a seed")  # an error of ours, but not naming rng
        return super().__call__(x, belief, t=t, rng=rng)


class ReturnsAnArray(Good):
    def result(self, x, belief, rng, u):
        return u


class ReturnsIntegers(Good):
    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=np.rint(u).astype(int))


class ExtraAxis(Good):
    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=u[..., None])


class IgnoresTheBatch(Good):
    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=u.reshape(-1, u.shape[-1])[0])  # the first item's input for every batch


class NaNs(Good):
    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=np.where(np.abs(x[..., :1]) > 10.0, np.nan, u))  # NaN for large states


class OutOfBox(Good):
    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=2.0 * u)  # an unclipped gain: leaves the box where the CE input saturates


class HiddenState(Good):
    calls = 0

    def result(self, x, belief, rng, u):
        self.calls += 1
        return dm.PolicyResult(u=self.clip(u + 1e-3 * self.calls))


class UnseededDraws(Good):
    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=self.clip(u + 1e-3 * np.random.default_rng().standard_normal(u.shape)))


class Draws(Good):
    """A randomised policy done right: CE plus small draws from the generator it is given, which it requires."""

    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=self.clip(u + 1e-3 * self.draw(require_rng(rng, "Draws"), u.shape)))

    def draw(self, rng, shape):
        return rng.standard_normal(shape)


class DrawsButSaysItDoesNot(Draws):
    randomized = False


class DrawsOutOfOrder(Draws):
    """Draws the batch's numbers in reverse order: not what its items draw one after another."""

    def draw(self, rng, shape):
        return rng.standard_normal(shape)[::-1]


class DependsOnTheBatch(Good):
    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=self.clip(u + 1e-6 * (x.ndim - 1)))  # shifts a batch, not a single state


class MixesTheBeliefBatch(Good):
    def result(self, x, belief, rng, u):
        return dm.PolicyResult(u=self.clip(u * (1.0 + np.mean(belief.Sigma))))  # the mean over all beliefs


class NoBeliefBatches(Good):
    """Refuses belief batches with an error of ours: those checks are skipped, and the policy passes."""

    def __call__(self, x, belief, *, t=0, rng=None):
        if isinstance(belief, dm.Belief) and belief.batch_shape != ():
            raise dm.ShapeError(f"belief: expected batch shape (), found {belief.batch_shape}")
        return super().__call__(x, belief, t=t, rng=rng)


class MutatesX(Good):
    def result(self, x, belief, rng, u):
        x[...] = 0.0
        return dm.PolicyResult(u=u)


class MutatesTheBelief(Good):
    def result(self, x, belief, rng, u):
        belief.Sigma[..., 0, 0] += 1.0
        return dm.PolicyResult(u=u)


class Unchecked:
    """Linear feedback that checks nothing."""

    def __init__(self, cost: dm.MPCCost) -> None:
        self.cost = cost

    def __call__(self, x, belief, *, t=0, rng=None):
        x = np.asarray(x, dtype=float)
        u = np.clip(-0.5 * x[..., :1], self.cost.u_min, self.cost.u_max)
        return dm.PolicyResult(u=u)


class RawValueError(Unchecked):
    def __call__(self, x, belief, *, t=0, rng=None):
        if np.shape(x)[-1] != self.cost.n:
            raise ValueError("bad x")  # not a ShapeError
        return super().__call__(x, belief, t=t, rng=rng)


class NaNTolerant(Good):
    def __call__(self, x, belief, *, t=0, rng=None):
        return super().__call__(np.nan_to_num(np.asarray(x, dtype=float)), belief, t=t, rng=rng)


class AnyBelief(Good):
    def __call__(self, x, belief, *, t=0, rng=None):
        if not isinstance(belief, dm.Belief):
            return dm.PolicyResult(u=np.zeros(self.cost.m))
        return super().__call__(x, belief, t=t, rng=rng)


class AnyInputWidth(Good):
    def __call__(self, x, belief, *, t=0, rng=None):
        if isinstance(belief, dm.Belief) and belief.m != self.cost.m:
            return dm.PolicyResult(u=np.zeros(self.cost.m))
        return super().__call__(x, belief, t=t, rng=rng)


BAD = [
    (lambda cost: 3.0, "callable", "a callable policy"),
    (NeedsKeywords, "plain call", "TypeError"),
    (AsksWronglyForNothing, "plain call", "InvalidTypeError: give me a seed"),
    (lambda cost: lambda x, b: dm.CEPolicy(cost)(x, b), "keywords", "unexpected keyword argument"),
    (ReturnsAnArray, "result type", "a PolicyResult, found ndarray"),
    (ReturnsIntegers, "result type", "a real floating-point ndarray, found ndarray of dtype int64"),
    (ExtraAxis, "shape", r"u of shape \(1,\) for policy\(x, belief\), found shape \(1, 1\)"),
    (IgnoresTheBatch, "shape", r"u of shape \(4, 1\) for a batch of states of shape \(4, 2\), found shape \(1,\)"),
    (NaNs, "finite", "finite u for a batch of states"),
    (OutOfBox, "input box", r"u within \[u_min, u_max\] of the cost"),
    (HiddenState, "determinism", "the same u for the same rng seed"),
    (UnseededDraws, "determinism", "the same u for the same rng seed"),
    (DrawsButSaysItDoesNot, "determinism", "the same u for any rng seed"),
    (DrawsOutOfOrder, "batch", r"the batch \(states\) to give its items' inputs"),
    (DependsOnTheBatch, "batch", r"the batch \(states\)"),
    (MixesTheBeliefBatch, "batch", r"the batch \(beliefs\)"),
    (MutatesX, "no mutation", r"the call to leave x unchanged, found x\[0\] changed"),
    (MutatesTheBelief, "no mutation", r"leave belief.Sigma unchanged"),
    (Unchecked, "bad input", r"ShapeError for x of shape \(3,\) with n = 2, found no error"),
    (RawValueError, "bad input", "ShapeError for x of shape .*, found ValueError: bad x"),
    (NaNTolerant, "bad input", "NonFiniteError for x holding NaN, found no error"),
    (AnyBelief, "bad input", "InvalidTypeError for a belief that is not a Belief"),
    (AnyInputWidth, "bad input", "ShapeError for a belief with m = 2 inputs"),
]


@pytest.mark.parametrize(("make", "check", "found"), BAD, ids=[f"{c}-{getattr(m, '__name__', '')}" for m, c, _ in BAD])
def test_each_bad_policy_fails_the_check_it_breaks(paper, make, check, found):
    with pytest.raises(PolicyCheckError, match=rf"^check_policy: check '{check}' failed: expected (.*)?{found}"):
        check_policy(make(paper.cost), paper.cost)


def test_every_check_is_shown_to_fail():
    assert {check for _, check, _ in BAD} == set(CHECKS)


def test_a_policy_without_belief_batches_passes(paper):
    check_policy(NoBeliefBatches(paper.cost), paper.cost)
    check_policy(Good(paper.cost), paper.cost)  # and the bases of the bad policies are good
    check_policy(Draws(paper.cost), paper.cost)


def test_the_failing_call_is_chained_to_the_error(paper):
    with pytest.raises(PolicyCheckError) as info:
        check_policy(NeedsKeywords(paper.cost), paper.cost)
    assert isinstance(info.value.__cause__, TypeError)
