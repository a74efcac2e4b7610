"""Tests of :mod:`dualmpc.model.metrics` against hand computations (eq:St, eq:Gt, eq:Ecr, eq:Morc, eq:ell_reg)."""

from __future__ import annotations

import numpy as np

import dualmpc as dm


def test_separation_gap_is_euclidean_norm():
    u_dual = np.array([[3.0, 4.0], [1.0, 1.0], [0.0, 0.0]])
    u_ce = np.array([[0.0, 0.0], [1.0, 1.0], [-1.0, 0.0]])
    # sqrt(9 + 16) = 5, 0, 1: exact in floating point
    np.testing.assert_array_equal(dm.separation_gap(u_dual, u_ce), [5.0, 0.0, 1.0])
    # scalar inputs (m = 1) and broadcasting of one CE input against a batch
    np.testing.assert_array_equal(dm.separation_gap(np.array([[2.0], [-3.0]]), np.array([1.0])), [1.0, 4.0])


def test_covariance_sensitivity_by_hand():
    # ||u_eps - u|| = sqrt(2), ||Sigma||_F = ||2 I_2||_F = 2 sqrt(2), eps = 0.5: G = sqrt(2) / (0.5 * 2 sqrt(2)) = 1
    G = dm.covariance_sensitivity(np.array([1.0, 1.0]), np.zeros(2), 2.0 * np.eye(2), eps=0.5)
    assert G == 1.0 or abs(G - 1.0) <= 4e-16  # a few roundings of sqrt(2)
    # batched, with the Frobenius norm of the whole Sigma (D-G-SCALING), not of a block
    Sigma = np.stack([np.eye(3), np.diag([3.0, 4.0, 0.0])])  # ||.||_F = sqrt(3), 5
    u_eps = np.array([[0.3], [1.0]])
    u = np.array([[0.0], [0.5]])
    G = dm.covariance_sensitivity(u_eps, u, Sigma, eps=0.05)
    np.testing.assert_allclose(G, [0.3 / (0.05 * np.sqrt(3.0)), 0.5 / (0.05 * 5.0)], rtol=1e-15)  # few roundings


def test_model_error_is_frobenius_norm_of_Theta_difference():
    Theta_true = np.array([[1.0, 0.1, 0.005], [0.0, 1.0, 0.1]])
    delta = np.array([[0.0, 3.0, 0.0], [0.0, 0.0, 4.0]])
    E = dm.model_error(dm.vec(Theta_true + delta), dm.vec(Theta_true), n=2)
    # ||delta||_F = 5, up to rounding of Theta + delta - Theta
    np.testing.assert_allclose(E, 5.0, rtol=1e-15)
    # batched and zero at the truth
    thetas = np.stack([dm.vec(Theta_true), dm.vec(Theta_true + delta), dm.vec(Theta_true - 2 * delta)])
    np.testing.assert_allclose(dm.model_error(thetas, dm.vec(Theta_true), n=2), [0.0, 5.0, 10.0], rtol=1e-15)


def test_model_error_paper_prior():
    """The paper's biased prior: ||[[.5, .5, .1], [0, .25, .25]]||_F = sqrt(0.25 + 0.25 + 0.01 + 0.0625 + 0.0625)."""
    sys_ = dm.double_integrator(0.1)
    A0 = sys_.A + np.array([[0.5, 0.5], [0.0, 0.25]])
    B0 = sys_.B + np.array([[0.1], [0.25]])
    E = dm.model_error(dm.vec(np.concatenate([A0, B0], axis=1)), sys_.theta, n=2)
    np.testing.assert_allclose(E, np.sqrt(0.635), rtol=1e-14)  # rounding of the paper's offsets added to A*, B*


def test_oracle_mismatch_is_euclidean_norm():
    u = np.array([[1.0, 2.0], [0.0, 0.0]])
    u_orc = np.array([[1.0, 2.0], [6.0, 8.0]])
    np.testing.assert_array_equal(dm.oracle_mismatch(u, u_orc), [0.0, 10.0])  # exact small integers


def test_stage_and_cumulative_cost():
    Q = np.diag([10.0, 1.0])
    R = np.array([[2.0]])
    x = np.array([[1.0, 2.0], [0.0, 1.0], [-1.0, 0.0]])
    u = np.array([[3.0], [0.0], [1.0]])
    # x'Qx + u'Ru: 10 + 4 + 18 = 32; 1; 10 + 2 = 12 (exact integers)
    ell = dm.stage_cost(x, u, Q=Q, R=R)
    np.testing.assert_array_equal(ell, [32.0, 1.0, 12.0])
    np.testing.assert_array_equal(dm.cumulative_cost(ell), [32.0, 33.0, 45.0])  # J_reg,t = sum_{i<=t}
    # along another axis of an (episode, time) array
    ell2 = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    np.testing.assert_array_equal(dm.cumulative_cost(ell2, axis=0), [[1.0, 2.0, 3.0], [5.0, 7.0, 9.0]])
    np.testing.assert_array_equal(dm.cumulative_cost(ell2), [[1.0, 3.0, 6.0], [4.0, 9.0, 15.0]])


def test_trace_cov_batched():
    Sigma = np.stack([np.eye(6), np.diag(np.arange(6.0))])
    np.testing.assert_array_equal(dm.trace_cov(Sigma), [6.0, 15.0])  # exact integer sums
    np.testing.assert_array_equal(dm.trace_cov(np.eye(6)), 6.0)


def test_the_study_logs_exactly_these_metrics():
    """The numpy closed loop computes every metric with these functions: recomputing them from the logged traces
    gives the logged values bit for bit (the compiled kernels are held to the numpy path in tests/_numba)."""
    from dualmpc.study.config import paper_config
    from dualmpc.study.run import run_study

    cfg = paper_config().replace(steps=15, episodes=3)
    ds = run_study(cfg, backend="numpy")
    T = cfg.study.steps
    s = {
        k: ds[k].isel(time=slice(0, T)).values
        for k in ("u", "u_ce", "u_dual", "u_dual_eps", "u_oracle", "x", "Sigma", "theta_hat")
    }
    system, cost = cfg.system.build(), cfg.cost.build()
    z = np.concatenate([s["x"], s["u"]], axis=-1)
    want = {
        "S": dm.separation_gap(s["u_dual"], s["u_ce"]),
        "G": dm.covariance_sensitivity(s["u_dual_eps"], s["u_dual"], s["Sigma"], eps=cfg.study.eps),
        "E_par": dm.model_error(s["theta_hat"], system.theta, n=system.n),
        "M_orc": dm.oracle_mismatch(s["u"], s["u_oracle"]),
        "stage_cost": dm.stage_cost(s["x"], s["u"], Q=cost.Q, R=cost.R),
        "info_gain": dm.information_gain(s["Sigma"], z, sigma_w2=system.sigma_w2, n=system.n),
        "info_gain_approx": dm.information_gain_approx(s["Sigma"], z, sigma_w2=system.sigma_w2, n=system.n),
        "tr_Sigma": dm.trace_cov(s["Sigma"]),
    }
    for name, value in want.items():
        np.testing.assert_array_equal(ds[name].isel(time=slice(0, T)).values, value, err_msg=name)
    np.testing.assert_array_equal(
        ds["J_reg"].isel(time=slice(0, T)).values, dm.cumulative_cost(want["stage_cost"], axis=-1)
    )
