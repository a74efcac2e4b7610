"""evaluate_policy with a [constraints] section: constrained blind counterpart and oracle, u_prev, safety (D-SAFETY)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.model.safety import constraint_labels, episode_safety, violations
from dualmpc.policies.adapt import as_policy, takes_u_prev
from dualmpc.study.config import ConstraintsConfig, paper_config, preset_config
from dualmpc.study.evaluate import evaluate_policy
from dualmpc.study.run import run_study

T = 10
SAFETY = ("violation", "ep_violation_steps", "ep_violation_max", "ep_failure")
COMPARED = ("x", "u", "u_blind", "u_eps", "u_oracle", "S", "G", "M_orc", "stage_cost", "J_reg", "E_par", "tr_Sigma")


@pytest.fixture(scope="module")
def cfg():
    """The ``paper_constrained`` preset (soft state bounds) with the velocity bounded below by -0.4.

    The unconstrained CE MPC drives the velocity from 0.1 to about -0.67 in its first steps, so the bound binds.
    """
    base = preset_config("paper_constrained").replace(steps=T, episodes=3, methods=["ce"], post_learning=False)
    out = dataclasses.replace(base, constraints=dataclasses.replace(base.constraints, x_min=[-1.0, -0.4]))
    out.validate()
    return out


@pytest.fixture(scope="module")
def ce_run(cfg):
    """evaluate_policy of the constrained CE MPC, the policy built by the user with the config's constraints."""
    cost = cfg.cost.build()
    cons = cfg.constraints.build(cost)
    return evaluate_policy(dm.CEPolicy(cost, constraints=cons), config=cfg)


def _unconstrained(cfg):
    return dataclasses.replace(cfg, constraints=None)


def test_never_binding_bounds_equal_the_unconstrained_evaluation(cfg):
    free = _unconstrained(cfg)
    cost = free.cost.build()
    dual = dm.DualPolicy(cost, alpha=free.study.alpha, sigma_w2=free.system.build().sigma_w2)
    loose = dataclasses.replace(free, constraints=ConstraintsConfig(x_min=[-1e6, -1e6], x_max=[1e6, 1e6]))
    a = evaluate_policy(lambda x, b: dual(x, b).u, config=free)
    b = evaluate_policy(lambda x, b: dual(x, b).u, config=loose)
    for name in COMPARED:
        np.testing.assert_allclose(b[name].values, a[name].values, rtol=1e-9, atol=1e-9, err_msg=name)
    # the loose bounds are recorded, never violated; the unconstrained result has no safety records
    assert list(b["constraint"].values) == ["x_max[0]", "x_min[0]", "x_max[1]", "x_min[1]"]
    assert np.all(b["ep_failure"].values == 0.0) and np.all(b["ep_violation_max"].values == 0.0)
    assert not any(name in a for name in SAFETY) and "constraint" not in a.coords


def test_without_constraints_u_prev_changes_nothing(cfg):
    """A built-in policy now gets u_prev; without constraints that leaves every number bit-identical."""
    free = _unconstrained(cfg)
    cost = free.cost.build()
    ce = dm.CEPolicy(cost)
    assert takes_u_prev(as_policy(ce, m=1)) and not takes_u_prev(as_policy(lambda x, b: ce(x, b).u, m=1))
    a = evaluate_policy(ce, config=free)  # given u_prev (ignored without constraints)
    b = evaluate_policy(lambda x, b: ce(x, b).u, config=free)  # never given u_prev
    for name in COMPARED:
        assert np.array_equal(a[name].values, b[name].values, equal_nan=True), name
    assert set(a.data_vars) == set(b.data_vars) and not any(name in a for name in SAFETY)


def test_constrained_ce_has_no_separation_gap_and_logs_its_violations(cfg, ce_run):
    ds = ce_run
    S = ds["S"].values[:, :T]
    assert np.all(np.isfinite(S)) and np.max(S) <= 1e-12  # the default blind counterpart is the constrained CE
    # the bounds bind: the constrained CE differs from the unconstrained one, and the oracle is constrained too
    free = evaluate_policy(dm.CEPolicy(cfg.cost.build()), config=_unconstrained(cfg))
    assert np.max(np.abs(ds["u"].values[:, :T] - free["u"].values[:, :T])) > 1e-2
    # it holds the velocity closer to its bound, yet the model errors of the first steps make it violate it
    v_free, v_cons = np.min(free["x"].values[:, :, 1], axis=1), np.min(ds["x"].values[:, :, 1], axis=1)
    assert np.median(v_cons) > np.median(v_free) + 0.05
    assert np.any(ds["ep_failure"].values == 1.0) and np.all(ds["ep_violation_max"].values < 0.5)
    assert np.max(np.abs(ds["u_oracle"].values[:, :T] - free["u_oracle"].values[:, :T])) > 1e-2
    # the logged violations are those of the true states and inputs, by the one definition
    c = cfg.constraints.build()
    again = violations(ds["x"].values, ds["u"].values, x_min=c.x_min, x_max=c.x_max, C=c.C, D=c.D, d=c.d)
    assert np.array_equal(ds["violation"].values, again, equal_nan=True)
    assert ds["violation"].dims == ("episode", "time", "constraint")
    assert list(ds["constraint"].values) == constraint_labels(2, x_min=c.x_min, x_max=c.x_max, d=c.d)
    ep = episode_safety(again)
    assert np.array_equal(ds["ep_violation_max"].values, ep["max"])
    assert np.array_equal(ds["ep_violation_steps"].values, ep["steps"])
    assert np.array_equal(ds["ep_failure"].values, ep["failure"])


def test_constrained_ce_equals_the_study_of_method_ce(cfg, ce_run):
    """Same config and seed: the same noise (LEARN_PHASE streams), the same constrained QPs, the same u_init."""
    ref = run_study(cfg, backend="numpy").sel({"method": "ce"})
    ds = ce_run
    np.testing.assert_allclose(ds["u"].values[:, :T], ref["u"].values[:, :T], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(ds["x"].values, ref["x"].values, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(ds["u_oracle"].values[:, :T], ref["u_oracle"].values[:, :T], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(ds["violation"].values, ref["violation"].values, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(ds["ep_violation_max"].values, ref["ep_violation_max"].values, rtol=1e-9, atol=1e-10)
    assert list(ds["constraint"].values) == list(ref["constraint"].values)


def test_rate_limits_get_the_policys_own_previous_input(cfg):
    """u_prev is the policy's applied input (u_init at t = 0): the applied inputs respect the rate limits."""
    rated = dataclasses.replace(
        cfg, constraints=dataclasses.replace(cfg.constraints, du_min=[-0.5], du_max=[0.5], u_init=[1.0])
    )
    rated.validate()
    cost = rated.cost.build()
    ds = evaluate_policy(dm.CEPolicy(cost, constraints=rated.constraints.build(cost)), config=rated)
    u = ds["u"].values[:, :T, 0]
    du = np.diff(np.concatenate([np.full((u.shape[0], 1), 1.0), u], axis=1), axis=1)
    assert np.max(np.abs(du)) <= 0.5 + 1e-9
    assert np.max(ds["S"].values[:, :T]) <= 1e-12  # the blind CE gets the same u_prev


def test_a_user_policy_that_ignores_the_constraints_gets_its_violations_recorded(cfg):
    cost = cfg.cost.build()
    ds = evaluate_policy(lambda x, b: np.full((*x.shape[:-1], 1), cost.u_max[0]), config=cfg)  # full throttle
    c = cfg.constraints.build()
    again = violations(ds["x"].values, ds["u"].values, x_min=c.x_min, x_max=c.x_max)
    assert np.array_equal(ds["violation"].values, again, equal_nan=True)
    assert np.all(ds["ep_failure"].values == 1.0) and np.all(ds["ep_violation_steps"].values > 0)
    assert np.all(ds["ep_violation_max"].values > 0.1)


def test_a_user_function_naming_u_prev_is_given_it(cfg):
    seen = []

    def hold(x, belief, u_prev=None):
        seen.append(None if u_prev is None else np.array(u_prev))
        return np.zeros((*x.shape[:-1], 1)) if u_prev is None else 0.5 * np.asarray(u_prev) + 0.1

    ds = evaluate_policy(hold, config=cfg)
    assert seen[0] is not None and np.all(seen[0] == 0.0)  # u_init (zeros) at t = 0
    u = ds["u"].values[:, :T, 0]
    np.testing.assert_allclose(u[:, 1:], 0.5 * u[:, :-1] + 0.1, rtol=0, atol=1e-15)


def test_a_bad_constraints_section_names_the_key():
    bad = dataclasses.replace(paper_config().replace(steps=3, episodes=1), constraints=ConstraintsConfig(kappa=-1.0))
    with pytest.raises(dm.OutOfRangeError, match=r"constraints\.kappa"):
        evaluate_policy(lambda x, b: np.zeros(1), config=bad)
