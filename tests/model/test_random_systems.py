"""Tests of the random-system distribution (:func:`dualmpc.model.systems.random_system`; docs/sweeps.md, "The many_systems preset")."""

from __future__ import annotations

import numpy as np
import pytest

from dualmpc.exceptions import ConfigError, InvalidTypeError, OutOfRangeError
from dualmpc.model.systems import (
    RANDOM_SYSTEM_STREAM,
    SystemDistribution,
    controllability_ratio,
    random_system,
)

SIZES = [(2, 1), (3, 2)]


@pytest.mark.parametrize(("n", "m"), SIZES)
def test_same_seed_and_index_give_the_same_system_whatever_else_was_drawn(n, m):
    a = random_system(7, 4, n=n, m=m)
    for i in range(6):  # draws of other indices in between change nothing
        random_system(7, i, n=n, m=m)
    b = random_system(7, 4, n=n, m=m)
    for name in ("A", "B"):
        np.testing.assert_array_equal(getattr(a.system, name), getattr(b.system, name))
    for name in ("A_offset", "B_offset", "x0", "u_min", "u_max", "Q", "R"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert (a.rho, a.attempt) == (b.rho, b.attempt)


def test_other_index_or_seed_gives_another_system():
    a = random_system(0, 0, n=2, m=1)
    assert not np.array_equal(a.system.A, random_system(0, 1, n=2, m=1).system.A)
    assert not np.array_equal(a.system.A, random_system(1, 0, n=2, m=1).system.A)


def test_draw_comes_from_the_documented_stream():
    # attempt 0 of system 3, seed 11: the first draw of its generator is rho ~ U[0.8, 1.1]
    rs = random_system(11, 3, n=2, m=1)
    rng = np.random.default_rng(np.random.SeedSequence(11, spawn_key=(RANDOM_SYSTEM_STREAM, 3, rs.attempt)))
    assert rs.rho == rng.uniform(0.8, 1.1)


@pytest.mark.parametrize(("n", "m"), SIZES)
def test_systems_have_the_documented_properties(n, m):
    dist = SystemDistribution()
    rhos = []
    for i in range(40):
        rs = random_system(0, i, n=n, m=m)
        A, B = rs.system.A, rs.system.B
        assert A.shape == (n, n) and B.shape == (n, m)
        eig = np.linalg.eigvals(A)
        rho = float(np.max(np.abs(eig)))
        # the spectral radius is the drawn one (a normal matrix: eigenvalues to rounding of O(1) numbers)
        assert abs(rho - rs.rho) <= 1e-12
        assert dist.rho_low <= rs.rho <= dist.rho_high
        # A = U D U' with U orthogonal: A is normal, ||A||_2 = rho
        np.testing.assert_allclose(A @ A.T, A.T @ A, rtol=0, atol=1e-12)  # rounding of O(1) products
        assert abs(np.linalg.norm(A, 2) - rho) <= 1e-12
        np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(rs.eigenvalues), rtol=0, atol=1e-12)
        # controllable with the documented margin
        assert controllability_ratio(A, B) >= dist.ctrb_tol
        assert (
            np.linalg.matrix_rank(np.concatenate([B] + [np.linalg.matrix_power(A, k) @ B for k in range(1, n)], 1)) == n
        )
        # offsets: Frobenius norm exactly offset_scale times that of A and B (rounding only)
        assert abs(np.linalg.norm(rs.A_offset) - dist.offset_scale * np.linalg.norm(A)) <= 1e-12
        assert abs(np.linalg.norm(rs.B_offset) - dist.offset_scale * np.linalg.norm(B)) <= 1e-12
        assert abs(np.linalg.norm(rs.x0) - dist.x0_norm) <= 1e-12
        np.testing.assert_array_equal(rs.Q, np.eye(n))
        np.testing.assert_array_equal(rs.R, dist.r * np.eye(m))
        np.testing.assert_array_equal(rs.u_max, dist.u_bound * np.ones(m))
        np.testing.assert_array_equal(rs.u_min, -rs.u_max)
        assert rs.system.sigma_w2 == dist.sigma_w2 and rs.N == dist.N and rs.Sigma0_scale == dist.Sigma0_scale
        rhos.append(rs.rho)
    # stable and unstable ones: with rho ~ U[0.8, 1.1] the chance that 40 draws all fall on one side is < 1e-6
    assert min(rhos) < 1.0 < max(rhos)


def test_the_box_stabilises_the_clipped_lqr_loop():
    from scipy.linalg import solve_discrete_are

    for i in range(10):
        rs = random_system(2, i, n=3, m=2)
        A, B = rs.system.A, rs.system.B
        P = solve_discrete_are(A, B, rs.Q, rs.R)
        K = np.linalg.solve(rs.R + B.T @ P @ B, B.T @ P @ A)
        x = rs.x0.copy()
        for _ in range(200):
            x = A @ x + B @ np.clip(-K @ x, rs.u_min, rs.u_max)
        assert np.linalg.norm(x) <= 1e-3 * np.linalg.norm(rs.x0)


def test_rejected_draws_are_redrawn_and_an_impossible_distribution_raises():
    # a box far too narrow for any unstable system (rho >= 1.05) from |x0| = 1: no draw is accepted
    dist = SystemDistribution(rho_low=1.05, rho_high=1.1, u_bound=1e-6, max_attempts=3)
    with pytest.raises(ConfigError, match="max_attempts = 3"):
        random_system(0, 0, n=2, m=1, distribution=dist)
    # a tight controllability margin: the accepted draw is a later attempt, still with the margin
    strict = SystemDistribution(ctrb_tol=0.3)
    attempts = [random_system(0, i, n=2, m=1, distribution=strict) for i in range(10)]
    assert any(a.attempt > 0 for a in attempts)
    assert all(controllability_ratio(a.system.A, a.system.B) >= 0.3 for a in attempts)


def test_controllability_ratio_of_an_uncontrollable_pair_is_zero():
    A = np.diag([0.9, 0.5])
    B = np.array([[1.0], [0.0]])  # the second state is not reached
    assert controllability_ratio(A, B) == 0.0


def test_bad_arguments_name_themselves():
    with pytest.raises(OutOfRangeError, match="index"):
        random_system(0, -1, n=2, m=1)
    with pytest.raises(OutOfRangeError, match="seed"):
        random_system(-3, 0, n=2, m=1)
    with pytest.raises(InvalidTypeError, match=r"^n:"):
        random_system(0, 0, n=2.0, m=1)  # type: ignore[arg-type]
    with pytest.raises(InvalidTypeError, match="distribution"):
        random_system(0, 0, n=2, m=1, distribution={"rho_low": 0.5})  # type: ignore[arg-type]
    with pytest.raises(OutOfRangeError, match="rho_high"):
        SystemDistribution(rho_low=1.0, rho_high=0.9)
    with pytest.raises(OutOfRangeError, match="u_bound"):
        SystemDistribution(u_bound=0.0)
