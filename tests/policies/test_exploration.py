"""CE with excitation noise and Thompson-sampling MPC (dualmpc.policies.exploration)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

import dualmpc as dm
from dualmpc.exceptions import InvalidTypeError, NotPositiveDefiniteError, OutOfRangeError
from dualmpc.policies.exploration import ExcitedCEPolicy, ThompsonPolicy, posterior_sample
from dualmpc.policies.mpc import CEPolicy
from dualmpc.qp.box import solve_box_qp
from dualmpc.qp.condense import condense

SEED = 7


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(SEED, spawn_key=key))


def test_zero_variance_is_ce(paper):
    rng = _rng(1)
    x = rng.normal(size=(5, 2))
    pol = ExcitedCEPolicy(paper.cost, variance=0.0)
    r = pol(x, paper.belief0, t=0, rng=rng)
    np.testing.assert_array_equal(r.u, CEPolicy(paper.cost)(x, paper.belief0).u)


def test_excitation_is_ce_plus_scaled_draws_clipped_to_the_box(paper):
    rng = _rng(2)
    u_ce = rng.uniform(-12.0, 12.0, (1000, 1))
    xi = rng.standard_normal((1000, 1))
    pol = ExcitedCEPolicy(paper.cost, variance=4.0, decay=0.5)
    for t in (0, 3, 99):
        std = np.sqrt(4.0 * (t + 1.0) ** -0.5)
        u = pol.excite(u_ce, xi, t)
        np.testing.assert_array_equal(u, np.clip(u_ce + std * xi, -10.0, 10.0))
        assert np.all(np.abs(u) <= 10.0)
    np.testing.assert_allclose(pol.std(np.array([0, 3])), [2.0, 2.0 * 4**-0.25], rtol=1e-15)


def test_excited_call_draws_reproducibly_from_the_generator(paper):
    x = np.array([[0.4, 0.1], [0.0, 0.2]])
    pol = ExcitedCEPolicy(paper.cost, variance=0.25)
    a = pol(x, paper.belief0, t=0, rng=np.random.default_rng(3)).u
    b = pol(x, paper.belief0, t=0, rng=np.random.default_rng(3)).u
    c = pol(x, paper.belief0, t=0, rng=np.random.default_rng(4)).u
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_posterior_sample_has_the_posterior_mean_and_covariance(random_spd):
    rng = _rng(5)
    p = 6
    theta = rng.normal(size=p)
    Sigma = random_spd(rng, p)
    xi = rng.standard_normal((200_000, p))
    s = posterior_sample(theta, Sigma, xi)
    # the mean of 2e5 draws is within 5 standard errors per coordinate
    se = np.sqrt(np.diag(Sigma) / xi.shape[0])
    assert np.all(np.abs(s.mean(axis=0) - theta) < 5 * se)
    # sample covariance: entries within 5 standard errors (var of s_i s_j ~ S_ii S_jj + S_ij^2)
    C = np.cov(s, rowvar=False)
    se_c = np.sqrt((np.outer(np.diag(Sigma), np.diag(Sigma)) + Sigma**2) / xi.shape[0])
    assert np.all(np.abs(C - Sigma) < 5 * se_c)
    # Mahalanobis distances are chi-square with p degrees of freedom (KS test, seeded)
    d2 = np.einsum("bi,ij,bj->b", s - theta, np.linalg.inv(Sigma), s - theta)
    assert scipy.stats.kstest(d2[:5000], scipy.stats.chi2(p).cdf).pvalue > 1e-3


def test_posterior_sample_rejects_an_indefinite_covariance():
    with pytest.raises(NotPositiveDefiniteError, match="Sigma"):
        posterior_sample(np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]]), np.zeros(2))


def test_thompson_plans_with_the_sampled_model(paper):
    rng = _rng(6)
    x = rng.normal(size=(50, 2)) * 0.3
    xi = rng.standard_normal((50, 6))
    theta = np.broadcast_to(paper.theta0, (50, 6))
    Sigma = 0.1 * paper.Sigma0
    r = ThompsonPolicy(paper.cost).solve_sample(x, theta, Sigma, xi)
    # independent: sample by hand, condense, solve every QP by face enumeration
    C = np.linalg.cholesky(Sigma)
    Th = dm.mat(theta + xi @ C.T, 2)
    qp = condense(Th[..., :2], Th[..., 2:], x, paper.cost.stage, paper.cost.P, paper.cost.N)
    ref = solve_box_qp(qp.H, qp.f, np.full((50, 3), -10.0), np.full((50, 3), 10.0), method="enumerate")
    np.testing.assert_allclose(r.u, ref.u[:, :1], atol=1e-9)  # both certified at KKT <= 1e-10


def test_thompson_with_a_tiny_covariance_is_ce(paper):
    rng = _rng(7)
    x = rng.normal(size=(10, 2))
    xi = rng.standard_normal((10, 6))
    r = ThompsonPolicy(paper.cost).solve_sample(x, paper.theta0, 1e-24 * paper.Sigma0, xi)
    np.testing.assert_allclose(r.u, CEPolicy(paper.cost)(x, paper.belief0).u, atol=1e-9)


def test_thompson_call_form(paper):
    x = np.array([[0.4, 0.1], [0.0, 0.2], [0.1, 0.1]])
    pol = ThompsonPolicy(paper.cost)
    a = pol(x, paper.belief0, rng=np.random.default_rng(1)).u
    b = pol(x, paper.belief0, rng=np.random.default_rng(1)).u
    np.testing.assert_array_equal(a, b)
    assert a.shape == (3, 1) and len({float(v) for v in a.ravel()}) == 3  # one sample per item


@pytest.mark.parametrize("bad", [None, 3, np.random.RandomState(0)])
def test_rng_must_be_a_generator(paper, bad):
    with pytest.raises(InvalidTypeError, match="rng"):
        ThompsonPolicy(paper.cost)(paper.x0, paper.belief0, rng=bad)
    with pytest.raises(InvalidTypeError, match="rng"):
        ExcitedCEPolicy(paper.cost, variance=1.0)(paper.x0, paper.belief0, t=0, rng=bad)


def test_without_a_generator_the_randomised_policies_say_what_they_need(paper):
    for pol, name in (
        (ThompsonPolicy(paper.cost), "ThompsonPolicy"),
        (ExcitedCEPolicy(paper.cost, 1.0), "ExcitedCEPolicy"),
    ):
        assert pol.randomized
        with pytest.raises(
            InvalidTypeError,
            match=rf"rng: expected a numpy.random.Generator, e.g. numpy.random.default_rng\(numpy.random.SeedSequence\(seed\)\) \({name} draws",
        ):
            pol(paper.x0, paper.belief0)  # rng=None: randomness only from explicit seeds
        assert issubclass(InvalidTypeError, TypeError)


def test_the_excitation_variance_follows_the_step_passed_as_t(paper):
    x = np.array([0.4, 0.1])
    pol = ExcitedCEPolicy(paper.cost, variance=4.0, decay=1.0)
    u_ce = CEPolicy(paper.cost)(x, paper.belief0).u
    for t in (0, 3):
        u = pol(x, paper.belief0, t=t, rng=np.random.default_rng(8)).u
        xi = np.random.default_rng(8).standard_normal(1)
        np.testing.assert_array_equal(u, np.clip(u_ce + np.sqrt(4.0 / (t + 1.0)) * xi, -10.0, 10.0))


@pytest.mark.parametrize("kind", ["excite", "thompson"])
def test_a_batch_draws_what_its_items_draw_one_after_another(paper, kind):
    """The protocol's rule for randomised policies: a batch draws for its items in batch order."""
    pol = ExcitedCEPolicy(paper.cost, variance=0.25) if kind == "excite" else ThompsonPolicy(paper.cost)
    belief = dm.Belief(paper.theta0, 0.01 * paper.Sigma0, 2)
    x = _rng(9).normal(size=(4, 2))
    batch = pol(x, belief, t=2, rng=np.random.default_rng(10)).u
    g = np.random.default_rng(10)
    items = np.stack([pol(xi, belief, t=2, rng=g).u for xi in x])
    np.testing.assert_allclose(batch, items, rtol=1e-12, atol=1e-12)  # the same QPs, batched or not


def test_bad_arguments_name_themselves(paper):
    with pytest.raises(OutOfRangeError, match="variance"):
        ExcitedCEPolicy(paper.cost, variance=-1.0)
    with pytest.raises(OutOfRangeError, match="decay"):
        ExcitedCEPolicy(paper.cost, variance=1.0, decay=-0.5)
    with pytest.raises(InvalidTypeError, match="cost"):
        ThompsonPolicy(None)  # type: ignore[arg-type]
