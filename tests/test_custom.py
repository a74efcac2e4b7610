"""Separation metrics for a user's controller in closed loop."""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.study.config import paper_config
from dualmpc.study.evaluate import evaluate_policy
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
