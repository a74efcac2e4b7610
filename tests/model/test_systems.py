"""Tests of :mod:`dualmpc.model.systems` (eq:true_sys, the paper's double integrator)."""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm


def test_double_integrator_matches_paper_numbers():
    sys_ = dm.double_integrator(0.1)
    # the paper prints x_{t+1} = [[1, 0.1], [0, 1]] x + [0.005; 0.1] u + w; exact up to the rounding of 0.1**2 / 2
    np.testing.assert_allclose(sys_.A, [[1.0, 0.1], [0.0, 1.0]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(sys_.B, [[0.005], [0.1]], rtol=0, atol=1e-15)
    assert sys_.sigma_w2 == 5e-4
    assert (sys_.n, sys_.m, sys_.d, sys_.p) == (2, 1, 3, 6)


def test_double_integrator_other_sampling_time():
    sys_ = dm.double_integrator(0.5, sigma_w2=1e-2)
    # A = [[1, Ts], [0, 1]], B = [Ts^2 / 2; Ts]: exact in binary for Ts = 0.5
    np.testing.assert_array_equal(sys_.A, [[1.0, 0.5], [0.0, 1.0]])
    np.testing.assert_array_equal(sys_.B, [[0.125], [0.5]])
    assert sys_.sigma_w2 == 1e-2


def test_theta_is_columnwise_vec_of_A_B():
    A = np.array([[1.0, 2.0], [3.0, 4.0]])
    B = np.array([[5.0], [6.0]])
    sys_ = dm.LinearSystem(A=A, B=B, sigma_w2=1.0)
    np.testing.assert_array_equal(sys_.Theta, [[1.0, 2.0, 5.0], [3.0, 4.0, 6.0]])
    # column-wise: theta[j * n + i] = Theta[i, j]
    np.testing.assert_array_equal(sys_.theta, [1.0, 3.0, 2.0, 4.0, 5.0, 6.0])
    np.testing.assert_array_equal(dm.mat(sys_.theta, 2), sys_.Theta)


def test_step_is_A_x_plus_B_u_plus_w_batched():
    rng = np.random.default_rng(11)
    A = rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 2))
    sys_ = dm.LinearSystem(A=A, B=B, sigma_w2=0.1)
    x = rng.standard_normal((4, 5, 3))
    u = rng.standard_normal((4, 5, 2))
    w = rng.standard_normal((4, 5, 3))
    out = sys_.step(x, u, w)
    assert out.shape == (4, 5, 3)
    ref = np.einsum("ij,abj->abi", A, x) + np.einsum("ij,abj->abi", B, u) + w
    # same products, possibly in another summation order: a few ulps of O(1) numbers
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-13)
    # without noise; broadcasting one input against a batch of states
    out0 = sys_.step(x, u[0, 0])
    ref0 = np.einsum("ij,abj->abi", A, x) + B @ u[0, 0]
    np.testing.assert_allclose(out0, ref0, rtol=0, atol=1e-13)  # as above
    # eq:regression: x_{t+1} = Phi(z) theta + w
    z = np.concatenate([x, u], axis=-1)
    via_phi = np.einsum("abij,j->abi", dm.regressor(z, 3), sys_.theta) + w
    np.testing.assert_allclose(out, via_phi, rtol=0, atol=1e-13)  # as above


def test_sample_noise_is_seeded_and_has_variance_sigma_w2():
    sys_ = dm.double_integrator(0.1, sigma_w2=5e-4)
    w1 = sys_.sample_noise(np.random.default_rng(5), (20000,))
    w2 = sys_.sample_noise(np.random.default_rng(5), (20000,))
    assert w1.shape == (20000, 2)
    np.testing.assert_array_equal(w1, w2)  # same seed, same draws
    # sample variance of 40000 N(0, s2) draws: relative standard error sqrt(2/40000) = 0.7%; 5 sigma = 3.5%
    assert abs(np.var(w1) / 5e-4 - 1.0) < 0.035
    # sample mean: standard error sqrt(s2 / 40000) = 1.1e-4; 5 sigma
    assert abs(np.mean(w1)) < 5 * np.sqrt(5e-4 / 40000)


def test_system_arrays_are_read_only_and_converted():
    sys_ = dm.LinearSystem(A=[[1, 0], [0, 1]], B=[[0], [1]], sigma_w2=1)
    assert sys_.A.dtype == np.float64
    assert isinstance(sys_.sigma_w2, float)
    with pytest.raises(ValueError, match="read-only"):
        sys_.A[0, 0] = 2.0
