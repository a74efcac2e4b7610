"""``study.true_model = "prior"`` (decision D-TRUE-MODEL): each episode's true model drawn from the prior."""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.exceptions import OutOfRangeError
from dualmpc.model.belief import mat
from dualmpc.study.config import PriorConfig, StudyConfig, paper_config
from dualmpc.study.noise import TRUE_MODEL_STREAM, true_model_draws
from dualmpc.study.run import run_study


def _cfg(**study: object) -> StudyConfig:
    return paper_config().replace(steps=25, episodes=5, true_model="prior", **study)


@pytest.fixture(scope="module")
def prior_ds():
    return run_study(_cfg(), backend="numpy")


def test_each_episode_draws_its_own_truth_from_its_own_stream(prior_ds):
    cfg = _cfg()
    system = cfg.system.build()
    theta0, Sigma0 = cfg.prior.build(system)
    want = true_model_draws(0, np.arange(5), theta0, Sigma0)
    np.testing.assert_array_equal(prior_ds["theta_true"].values, want)
    rng = np.random.default_rng(np.random.SeedSequence(0, spawn_key=(TRUE_MODEL_STREAM, 3)))
    np.testing.assert_allclose(want[3], theta0 + np.linalg.cholesky(Sigma0) @ rng.standard_normal(6), rtol=1e-15)
    # the same episode, computed in another range or chunk, has the same truth and the same numbers
    part = run_study(cfg, episode_range=(3, 5), backend="numpy")
    np.testing.assert_array_equal(part["theta_true"].values, want[3:])
    np.testing.assert_array_equal(part["ep_J_final"].values, prior_ds["ep_J_final"].values[:, 3:])
    summ = run_study(cfg, summary=True, chunk_episodes=2, backend="numpy")
    np.testing.assert_array_equal(summ["ep_J_final"].values, prior_ds["ep_J_final"].values)
    assert prior_ds.attrs["true_model"] == "prior" and "6 the episode's true model" in prior_ds.attrs["noise_streams"]


def test_the_oracle_and_the_true_post_learning_model_are_each_episodes_truth(prior_ds):
    cfg = _cfg()
    cost = cfg.cost.build()
    Th = mat(prior_ds["theta_true"].values, 2)
    x = prior_ds["x"].sel({"method": "oracle"}).isel(time=4).values  # (E, n)
    div = prior_ds["diverged_step"].sel({"method": "oracle"}).values
    for e in np.flatnonzero((div < 0) | (div > 4)):
        sysm = dm.LinearSystem(A=Th[e, :, :2], B=Th[e, :, 2:], sigma_w2=5e-4)
        u = dm.OraclePolicy(cost, sysm)(x[e]).u
        np.testing.assert_allclose(prior_ds["u_oracle"].sel({"method": "oracle"}).isel(time=4).values[e], u, atol=1e-9)
        # the state follows the episode's own truth
        x_next = Th[e, :, :2] @ x[e] + Th[e, :, 2:] @ prior_ds["u"].sel({"method": "oracle"}).isel(time=4).values[e]
        x_next = x_next + prior_ds["w"].isel(time=4).values[e]
        np.testing.assert_allclose(prior_ds["x"].sel({"method": "oracle"}).isel(time=5).values[e], x_next, atol=1e-12)
    # E_par is measured against the episode's truth; the "true" post-learning model is it
    theta0 = cfg.prior.build(cfg.system.build())[0]
    np.testing.assert_allclose(
        prior_ds["E_par"].isel(time=0).values[0], np.linalg.norm(theta0 - prior_ds["theta_true"].values, axis=-1)
    )
    assert np.all(prior_ds["post_E_par"].sel(model="true").values == 0.0)


def test_a_point_mass_prior_at_the_system_gives_the_fixed_studys_numbers():
    """Prior mean = the true system, Sigma_0 tiny: every draw is the system up to 1e-9, so the two modes agree."""
    base = paper_config().replace(steps=25, episodes=4)
    tight = StudyConfig(
        system=base.system,
        cost=base.cost,
        prior=PriorConfig(A_offset=None, B_offset=None, Sigma0_scale=1e-20),
        study=base.study,
    )
    fixed = run_study(tight, backend="numpy")
    prior = run_study(tight.replace(true_model="prior"), backend="numpy")
    np.testing.assert_allclose(prior["theta_true"].values, fixed.attrs["theta_star"] * np.ones((4, 1)), atol=1e-9)
    for name in ("x", "u", "u_oracle", "J_reg", "post_J_reg"):
        np.testing.assert_allclose(prior[name].values, fixed[name].values, rtol=1e-7, atol=1e-8, err_msg=name)


def test_bad_true_model_is_refused_naming_the_key():
    with pytest.raises(OutOfRangeError, match=r"^study\.true_model: expected 'fixed' or 'prior', found 'drawn'"):
        paper_config().replace(true_model="drawn")


def test_evaluate_policy_runs_each_episode_on_its_drawn_truth():
    """The study's CE method and evaluate_policy with CE MPC see the same truths and give the same states."""
    cfg = _cfg(methods=["ce"], post_learning=False)
    cost = cfg.cost.build()
    ce = dm.CEPolicy(cost)
    ev = dm.evaluate_policy(lambda x, b: ce(x, b).u, config=cfg)
    st = run_study(cfg, backend="numpy")
    np.testing.assert_array_equal(ev["theta_true"].values, st["theta_true"].values)
    div = st["diverged_step"].values[0]
    for e in range(5):
        t = div[e] + 1 if div[e] >= 0 else 26
        np.testing.assert_allclose(ev["x"].values[e, :t], st["x"].values[0, e, :t], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ev["u_oracle"].values[e, : t - 1], st["u_oracle"].values[0, e, : t - 1], atol=1e-9)


def test_every_stream_prefix_names_one_stream():
    from dualmpc.model.systems import RANDOM_SYSTEM_STREAM
    from dualmpc.study import noise

    prefixes = [noise.LEARN_PHASE, noise.EVAL_PHASE, noise.EXCITE_STREAM, noise.THOMPSON_STREAM]
    prefixes += [noise.POLICY_STREAM, RANDOM_SYSTEM_STREAM, TRUE_MODEL_STREAM]
    assert len(set(prefixes)) == len(prefixes)
