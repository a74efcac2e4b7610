"""Separation metrics for a user's controller in closed loop (dualmpc.study.evaluate, D-CUSTOM-METRICS)."""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.study.config import paper_config
from dualmpc.study.evaluate import evaluate_policy
from dualmpc.study.noise import EVAL_PHASE, EXCITE_STREAM, LEARN_PHASE, POLICY_STREAM, THOMPSON_STREAM
from dualmpc.study.run import run_study


@pytest.fixture(scope="module")
def cfg():
    return paper_config().replace(steps=25, episodes=3, methods=["dual"], post_learning=False)


def test_a_policy_that_ignores_sigma_has_no_separation_gap(cfg):
    cost = cfg.cost.build()
    ce = dm.CEPolicy(cost)
    ds = evaluate_policy(lambda x, b: ce(x, b).u, config=cfg)  # ignores Sigma: it is CE itself
    S, G = ds["S"].values[:, :25], ds["G"].values[:, :25]
    assert np.all(S == 0.0) and np.all(G == 0.0)
    assert np.all(np.isnan(ds["S"].values[:, 25]))


def test_the_builtin_dual_as_a_user_function_matches_the_study(cfg):
    system, cost = cfg.system.build(), cfg.cost.build()
    dual = dm.DualPolicy(cost, alpha=cfg.study.alpha, sigma_w2=system.sigma_w2)
    mine = evaluate_policy(lambda x, b: dual(x, b).u, config=cfg)
    ref = run_study(cfg, backend="numpy").sel({"method": "dual"})
    T = 25
    # same arithmetic on the same noise: rounding only (the study evaluates the same QPs in a larger batch)
    for name in ("S", "G", "M_orc", "stage_cost", "J_reg"):
        np.testing.assert_allclose(mine[name].values[:, :T], ref[name].values[:, :T], rtol=1e-9, atol=1e-12)
    for name in ("x", "E_par", "tr_Sigma"):
        np.testing.assert_allclose(mine[name].values, ref[name].values, rtol=1e-9, atol=1e-12)


def test_per_episode_calls_equal_batched_calls(cfg):
    cost = cfg.cost.build()

    def saturated_gain(x, belief):  # a user's controller: u = sat(-K x) with K from the posterior mean's B
        B = belief.B
        k = 1.0 + 10.0 * np.abs(B[..., 1, 0])
        return np.clip(-(k * x[..., 0] + x[..., 1])[..., None], cost.u_min, cost.u_max)

    a = evaluate_policy(saturated_gain, config=cfg)
    b = evaluate_policy(saturated_gain, config=cfg, batched=False)
    for name in ("x", "u", "S", "G", "M_orc"):
        np.testing.assert_allclose(a[name].values, b[name].values, rtol=1e-13, atol=1e-15)
    # this controller reads theta_hat but never Sigma: G (the Sigma-dependence) is exactly 0, while it
    # differs from the covariance-blind CE counterpart, so S > 0
    assert np.all(a["G"].values[:, :25] == 0.0)
    assert np.all(a["S"].values[:, :25] > 0.0)


def test_bad_policies(cfg):
    with pytest.raises(dm.InvalidTypeError, match="policy: expected a callable"):
        evaluate_policy(3, config=cfg)  # type: ignore[arg-type]
    with pytest.raises(dm.ShapeError, match="policy output u: expected shape"):
        evaluate_policy(lambda x, b: np.zeros((7, 1)), config=cfg)


# ----------------------------------------------------------------------------------------------------------------------
# the protocol's keywords: t and a per-episode generator


def test_the_policy_is_told_the_step(cfg):
    steps = []

    def timed(x, belief, *, t):
        steps.append(t)
        return np.zeros((*x.shape[:-1], 1))

    evaluate_policy(timed, config=cfg.replace(steps=4))
    assert steps == [0, 0, 1, 1, 2, 2, 3, 3]  # the policy at Sigma and at (1 + eps) Sigma, every step


def test_the_policy_stream_is_a_stream_of_its_own():
    assert POLICY_STREAM == 4
    assert len({LEARN_PHASE, EVAL_PHASE, EXCITE_STREAM, THOMPSON_STREAM, POLICY_STREAM}) == 5


NAMES = ("x", "u", "u_blind", "u_eps", "S", "G", "M_orc", "J_reg", "tr_Sigma")


def _same(a, b, rtol=0.0, atol=0.0):
    for name in NAMES:
        np.testing.assert_allclose(a[name].values, b[name].values, rtol=rtol, atol=atol, err_msg=name)


@pytest.mark.parametrize("kind", ["excite", "thompson"])
def test_randomised_policies_run_deterministically_whatever_the_batch(cfg, kind):
    cost = cfg.cost.build()
    pol = dm.ExcitedCEPolicy(cost, variance=0.25) if kind == "excite" else dm.ThompsonPolicy(cost)
    a = evaluate_policy(pol, config=cfg)
    _same(a, evaluate_policy(pol, config=cfg))  # the same seed, the same numbers
    _same(a, evaluate_policy(pol, config=cfg, batched=False))  # batched or per episode
    # episode 0 alone: the same draws; the belief updates of a batch of 3 and of 1 round differently (1e-15)
    _same(a.isel(episode=[0]), evaluate_policy(pol, config=cfg.replace(episodes=1)), rtol=1e-10, atol=1e-12)
    other = evaluate_policy(pol, config=cfg.replace(seed=cfg.study.seed + 1))
    assert not np.array_equal(a["u"].values[:, :25], other["u"].values[:, :25])
    # the policy, its blind counterpart and the policy at (1 + eps) Sigma share a step's draws: with itself
    # as the blind counterpart S is exactly 0 (the same arithmetic on the same draws)
    assert np.all(evaluate_policy(pol, config=cfg, blind=pol)["S"].values[:, :25] == 0.0)
    G = a["G"].values[:, :25]
    if kind == "excite":
        assert np.all(G == 0.0)  # the excitation never reads Sigma, and the draws are common
    else:
        assert np.all(np.isfinite(G)) and np.all(G >= 0.0) and np.any(G > 0.0)


def test_an_episode_draws_from_its_step_streams(cfg):
    """Step t of episode e draws from SeedSequence(seed, spawn_key=(POLICY_STREAM, e, t)) (dualmpc.study.noise)."""
    cost = cfg.cost.build()
    pol = dm.ExcitedCEPolicy(cost, variance=0.25, decay=0.5)
    ds = evaluate_policy(pol, config=cfg.replace(steps=3))
    ce = dm.CEPolicy(cost)
    theta0, Sigma0 = cfg.prior.build(cfg.system.build())
    x0 = np.asarray(cfg.study.x0, dtype=float)
    for e in range(cfg.study.episodes):
        xi = np.random.default_rng(np.random.SeedSequence(cfg.study.seed, spawn_key=(POLICY_STREAM, e, 0)))
        expect = pol.excite(ce(x0, dm.Belief(theta0, Sigma0, 2)).u, xi.standard_normal(1), 0)
        np.testing.assert_allclose(ds["u"].values[e, 0], expect, rtol=1e-13, atol=1e-14)  # one QP, batched or not


def test_a_users_randomised_function_gets_the_episode_generator(cfg):
    cost = cfg.cost.build()
    ce = dm.CEPolicy(cost)

    def jittered(x, belief, *, rng):
        return np.clip(ce(x, belief).u + 0.1 * rng.standard_normal(1), cost.u_min, cost.u_max)

    a = evaluate_policy(jittered, config=cfg)
    _same(a, evaluate_policy(jittered, config=cfg, batched=False))  # called per episode either way
    assert np.all(a["S"].values[:, :25] > 0.0)  # it differs from CE by its jitter
    np.testing.assert_allclose(a["G"].values[:, :25], 0.0, atol=1e-9)  # a common draw: Sigma enters only via CE


# ----------------------------------------------------------------------------------------------------------------------
# inputs outside the box


def _kick(x, belief, *, t):
    """A policy that leaves the box (|u| <= 10) at step 2, episode 1 only."""
    u = np.clip(-(2.0 * x[..., 0] + x[..., 1])[..., None], -10.0, 10.0)
    if t == 2:
        u = u.copy()
        u[1] = 1e6
    return u


def test_an_input_outside_the_box_is_refused_naming_step_episode_and_value(cfg):
    with pytest.raises(dm.OutOfRangeError) as info:
        evaluate_policy(_kick, config=cfg)
    assert str(info.value) == (
        "policy output u: expected inputs within the box cost.u_min <= u <= cost.u_max ([-10, 10] for input 0), "
        "found u[0] = 1e+06 at step t = 2, episode 1; pass out_of_box='clip' to clip such inputs to the box and "
        "count them"
    )


def test_out_of_box_clip_clips_and_flags_the_input(cfg):
    ds = evaluate_policy(_kick, config=cfg, out_of_box="clip")
    flags = ds["u_clipped"].values
    assert flags.dtype == np.int8 and flags.sum() == 1 and flags[1, 2] == 1
    assert ds.attrs["u_clipped_count"] == 1 and ds.attrs["out_of_box"] == "clip"
    assert float(ds["u"].values[1, 2, 0]) == 10.0  # applied as the box's bound
    assert np.nanmax(np.abs(ds["u"].values)) <= 10.0
    with pytest.raises(dm.OutOfRangeError, match=r"^out_of_box: expected 'raise' or 'clip', found 'ignore'$"):
        evaluate_policy(_kick, config=cfg, out_of_box="ignore")


def test_a_policy_inside_the_box_is_unchanged_by_out_of_box(cfg):
    inside = evaluate_policy(lambda x, b: np.clip(-x[..., :1], -10, 10), config=cfg)
    clipped = evaluate_policy(lambda x, b: np.clip(-x[..., :1], -10, 10), config=cfg, out_of_box="clip")
    np.testing.assert_array_equal(inside["u"].values, clipped["u"].values)  # exact: nothing was clipped
    assert clipped.attrs["u_clipped_count"] == 0 and "u_clipped" not in inside


def test_a_policy_that_drives_the_state_away_is_stopped_and_flagged():
    """D-DIVERGENCE: the episodes of a destabilising policy stop at the bound; the others run as without one."""
    cfg = paper_config().replace(steps=40, episodes=4, methods=["ce"], post_learning=False)
    push = lambda x, b: np.full((*np.shape(x)[:-1], 1), 10.0) * np.sign(x[..., :1] + 1e-3)  # noqa: E731
    free = evaluate_policy(push, config=cfg.replace(divergence_bound=float("inf")))
    bound = 0.5 * float(np.abs(free["x"]).max())
    ds = evaluate_policy(push, config=cfg.replace(divergence_bound=bound))
    div = ds["diverged_step"].values
    xmax = np.abs(free["x"].values).max(axis=-1)
    want = np.array([np.flatnonzero(row > bound)[0] if (row > bound).any() else -1 for row in xmax])
    np.testing.assert_array_equal(div, want)
    assert (div >= 0).any() and (free["diverged_step"].values == -1).all()
    for e, t in enumerate(div):
        if t < 0:
            for name in ("x", "u", "S", "J_reg", "E_par"):
                np.testing.assert_array_equal(ds[name].values[e], free[name].values[e])
            continue
        np.testing.assert_array_equal(ds["x"].values[e, : t + 1], free["x"].values[e, : t + 1])
        np.testing.assert_array_equal(ds["J_reg"].values[e, :t], free["J_reg"].values[e, :t])
        assert np.isnan(ds["x"].values[e, t + 1 :]).all() and np.isnan(ds["u"].values[e, t:]).all()
        assert np.isnan(ds["J_reg"].values[e, t:]).all() and np.isnan(ds["stage_cost"].values[e, t:]).all()
