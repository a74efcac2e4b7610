"""Tests of :mod:`dualmpc.model.belief`: vec/mat, the regressor, the BLR update (eq:S -- eq:Sigma_update) and information gain."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import dualmpc as dm

FORMS = ("covariance", "joseph", "information")


def _relerr(a, b):
    return np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b))


# ----------------------------------------------------------------------------------------------------------------------
# vec / mat / regressor


def test_vec_is_columnwise_and_mat_inverts_it():
    rng = np.random.default_rng(100)
    Theta = rng.standard_normal((3, 4, 2, 5))  # batch (3, 4), n = 2, d = 5
    theta = dm.vec(Theta)
    assert theta.shape == (3, 4, 10)
    # column-wise: theta[j * n + i] = Theta[i, j]  (Fortran order)
    np.testing.assert_array_equal(theta[1, 2], Theta[1, 2].reshape(-1, order="F"))
    # pure reshapes, so the round trips are exact
    np.testing.assert_array_equal(dm.mat(theta, 2), Theta)
    t = rng.standard_normal((7, 12))
    np.testing.assert_array_equal(dm.vec(dm.mat(t, 3)), t)


def test_regressor_is_z_kron_identity():
    rng = np.random.default_rng(101)
    for n, d in ((1, 2), (2, 3), (3, 5)):
        z = rng.standard_normal(d)
        # a 0/1 pattern times z: exact
        np.testing.assert_array_equal(dm.regressor(z, n), np.kron(z[None, :], np.eye(n)))


def test_regressor_times_theta_is_mat_theta_times_z_batched():
    rng = np.random.default_rng(102)
    n, d = 3, 5
    theta = rng.standard_normal((4, 6, n * d))
    z = rng.standard_normal((4, 6, d))
    lhs = np.einsum("...ij,...j->...i", dm.regressor(z, n), theta)
    rhs = np.einsum("...ij,...j->...i", dm.mat(theta, n), z)
    # the same d products summed with zeros in between: a few ulps of O(1) sums
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-13)


# ----------------------------------------------------------------------------------------------------------------------
# BLR update against the batch least-squares posterior


def _trajectory(rng, T, E, *, x0=(0.4, 0.1)):
    """A stabilised, excited double-integrator run of E episodes: returns z (E, T, 3) and x_next (E, T, 2)."""
    sys_ = dm.double_integrator(0.1, sigma_w2=5e-4)
    K = np.array([1.0, 2.0])  # A - B K is stable
    x = np.broadcast_to(np.asarray(x0, dtype=float), (E, 2)).copy()
    Z = np.empty((E, T, 3))
    X = np.empty((E, T, 2))
    for t in range(T):
        u = -(x @ K)[:, None] + rng.standard_normal((E, 1))
        xn = sys_.step(x, u, sys_.sample_noise(rng, (E,)))
        Z[:, t] = np.concatenate([x, u], axis=-1)
        X[:, t] = xn
        x = xn
    return Z, X


def _batch_posterior(theta0, Sigma0, Z, X, sigma_w2):
    """Batch least squares with a Gaussian prior, from its normal equations (one episode), at every t = 1..T.

    Sigma_t^{-1} = Sigma_0^{-1} + sum_{s<t} (z_s z_s' kron I_n) / sigma_w2,
    theta_t = Sigma_t (Sigma_0^{-1} theta_0 + sum_{s<t} Phi_s' x_{s+1} / sigma_w2).
    """
    n = X.shape[-1]
    Lam0 = np.linalg.inv(Sigma0)
    Lam = Lam0.copy()
    eta = Lam0 @ theta0
    out_theta, out_Sigma = [], []
    for z, xn in zip(Z, X, strict=True):
        Phi = np.kron(z[None, :], np.eye(n))
        Lam = Lam + np.kron(np.outer(z, z), np.eye(n)) / sigma_w2
        eta = eta + Phi.T @ xn / sigma_w2
        S = np.linalg.inv(Lam)
        out_Sigma.append(S)
        out_theta.append(np.linalg.solve(Lam, eta))
    return np.array(out_theta), np.array(out_Sigma)


@pytest.mark.parametrize("prior", ["paper", "random"])
def test_blr_forms_agree_with_batch_least_squares(paper, random_spd, prior):
    rng = np.random.default_rng(200)
    E, T = 3, 100
    Z, X = _trajectory(rng, T, E)
    if prior == "paper":
        theta0, Sigma0 = paper.theta0, paper.Sigma0
    else:
        theta0 = paper.system.theta + 0.3 * rng.standard_normal(6)
        Sigma0 = random_spd(rng, 6)
    s2 = paper.sigma_w2
    refs = [_batch_posterior(theta0, Sigma0, Z[e], X[e], s2) for e in range(E)]
    for form in FORMS:
        th = np.broadcast_to(theta0, (E, 6))
        S = np.broadcast_to(Sigma0, (E, 6, 6))
        for t in range(T):
            th, S = dm.blr_update(th, S, Z[:, t], X[:, t], sigma_w2=s2, form=form)
            for e in range(E):
                ref_th, ref_S = refs[e][0][t], refs[e][1][t]
                # the bound: recursion and normal equations differ only by rounding, amplified by
                # cond(Sigma_t^{-1}) (about 1e2 here) over 100 steps; 1e-10 leaves a wide margin over ~1e-14
                assert _relerr(S[e], ref_S) <= 1e-10, (form, t, e)
                assert _relerr(th[e], ref_th) <= 1e-10, (form, t, e)


@pytest.mark.parametrize("form", FORMS)
def test_blr_long_run_stays_symmetric_positive_definite_and_shrinks(form):
    rng = np.random.default_rng(201)
    T = 10_000
    Z, X = _trajectory(rng, T, 1)
    th = np.zeros(6)
    Sig = np.empty((T + 1, 6, 6))
    Sig[0] = np.eye(6)
    for t in range(T):
        # blr_update itself re-checks that its input Sigma_t is symmetric positive definite at every step
        th, Sig[t + 1] = dm.blr_update(th, Sig[t], Z[0, t], X[0, t], sigma_w2=5e-4, form=form)
    # symmetrised as 0.5 (M + M') by construction, and a + b == b + a in floating point: exactly symmetric
    assert np.array_equal(Sig, np.swapaxes(Sig, -1, -2))
    np.linalg.cholesky(Sig)  # raises LinAlgError if any Sigma_t lost positive definiteness
    # Loewner order Sigma_{t+1} <= Sigma_t: the decrease K Phi Sigma is PSD; rounding of one update is a few
    # ulps of ||Sigma_t|| (observed ~1e-15 relative), a genuine increase would be of the size of the update
    lam_min_decrease = np.linalg.eigvalsh(Sig[:-1] - Sig[1:])[:, 0]
    lam_max = np.linalg.eigvalsh(Sig[:-1])[:, -1]
    assert np.all(lam_min_decrease >= -1e-13 * lam_max), np.argmin(lam_min_decrease / lam_max)
    S = Sig[-1]
    # 10^4 well-excited observations with sigma_w2 = 5e-4 shrink the prior I_6 by orders of magnitude
    assert np.linalg.eigvalsh(S)[-1] < 1e-4
    # and the mean is close to the truth (posterior std ~ 1e-3): 0.05 is a loose, non-flaky bound
    assert np.max(np.abs(th - dm.double_integrator(0.1).theta)) < 0.05


@pytest.mark.parametrize("form", FORMS)
def test_true_theta_in_95_percent_credible_ellipsoid_in_95_percent_of_episodes(random_spd, form):
    rng = np.random.default_rng(202)
    E, T, p = 400, 25, 6
    s2 = 5e-4
    theta0 = dm.double_integrator(0.1).theta
    Sigma0 = random_spd(rng, p, scale=0.01)
    # theta* drawn from the prior, so the posterior is exactly calibrated (Bayesian coverage)
    theta_star = theta0 + rng.standard_normal((E, p)) @ np.linalg.cholesky(Sigma0).T
    A_star = dm.mat(theta_star, 2)
    x = 0.3 * rng.standard_normal((E, 2))
    th = np.broadcast_to(theta0, (E, p))
    S = np.broadcast_to(Sigma0, (E, p, p))
    q95 = stats.chi2.ppf(0.95, p)
    # a two-sided binomial acceptance region with false-failure probability 2e-4 per check (seeded anyway);
    # it still rejects a posterior whose real coverage is below ~91% or above ~99%
    lo, hi = stats.binom.ppf(1e-4, E, 0.95), stats.binom.isf(1e-4, E, 0.95)
    for t in range(T + 1):
        if t in (0, 1, 5, T):
            inside = dm.mahalanobis2(theta_star, th, S) <= q95
            assert lo <= np.sum(inside) <= hi, (t, np.mean(inside))
        if t == T:
            break
        u = rng.standard_normal((E, 1))
        z = np.concatenate([x, u], axis=-1)
        x_next = np.einsum("eij,ej->ei", A_star, z) + np.sqrt(s2) * rng.standard_normal((E, 2))
        th, S = dm.blr_update(th, S, z, x_next, sigma_w2=s2, form=form)
        x = x_next


@pytest.mark.parametrize("form", FORMS)
def test_batched_update_equals_loop_of_single_updates(random_spd, form):
    rng = np.random.default_rng(203)
    n, m = 2, 2
    p = n * (n + m)
    theta = rng.standard_normal((3, 4, p))
    Sigma = random_spd(rng, p, batch=(3, 4))
    z = rng.standard_normal((3, 4, n + m))
    x_next = rng.standard_normal((3, 4, n))
    th_b, S_b = dm.blr_update(theta, Sigma, z, x_next, sigma_w2=0.1, form=form)
    assert th_b.shape == (3, 4, p) and S_b.shape == (3, 4, p, p)
    for i in range(3):
        for j in range(4):
            th_1, S_1 = dm.blr_update(theta[i, j], Sigma[i, j], z[i, j], x_next[i, j], sigma_w2=0.1, form=form)
            # batched LAPACK/BLAS kernels may order sums differently: a few ulps of O(1) entries
            np.testing.assert_allclose(th_b[i, j], th_1, rtol=0, atol=1e-12)
            np.testing.assert_allclose(S_b[i, j], S_1, rtol=0, atol=1e-12)
    # broadcasting: one shared prior covariance against a batch of means and data
    th_s, S_s = dm.blr_update(theta[0], Sigma[0, 0], z[0], x_next[0], sigma_w2=0.1, form=form)
    assert S_s.shape == (4, p, p)
    for j in range(4):
        th_1, S_1 = dm.blr_update(theta[0, j], Sigma[0, 0], z[0, j], x_next[0, j], sigma_w2=0.1, form=form)
        np.testing.assert_allclose(th_s[j], th_1, rtol=0, atol=1e-12)  # as above
        np.testing.assert_allclose(S_s[j], S_1, rtol=0, atol=1e-12)  # as above


def test_single_update_by_hand(paper):
    """eq:S -- eq:Sigma_update written out with explicit matrices."""
    rng = np.random.default_rng(204)
    z = np.array([0.4, 0.1, 2.0])
    x_next = rng.standard_normal(2)
    theta, Sigma, s2 = paper.theta0, paper.Sigma0, paper.sigma_w2
    Phi = np.kron(z[None, :], np.eye(2))
    Nt = s2 * np.eye(2) + Phi @ Sigma @ Phi.T
    K = Sigma @ Phi.T @ np.linalg.inv(Nt)
    th_ref = theta + K @ (x_next - Phi @ theta)
    S_ref = Sigma - K @ Phi @ Sigma
    th, S = dm.blr_update(theta, Sigma, z, x_next, sigma_w2=s2)
    # O(1) quantities computed with one 2 x 2 inverse vs a solve: 1e-12 covers the rounding
    np.testing.assert_allclose(th, th_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(S, S_ref, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------------------------------------
# Belief


def test_belief_properties_and_update(paper):
    b = paper.belief0
    assert (b.n, b.m, b.d, b.p) == (2, 1, 3, 6)
    np.testing.assert_array_equal(b.A, paper.A0)  # pure reshapes of the same numbers: exact
    np.testing.assert_array_equal(b.B, paper.B0)
    assert b.batch_shape == ()
    x, u, xn = paper.x0, np.array([1.0]), np.array([0.41, 0.2])
    b1 = b.update(x, u, xn, sigma_w2=paper.sigma_w2)
    th, S = dm.blr_update(paper.theta0, paper.Sigma0, np.r_[x, u], xn, sigma_w2=paper.sigma_w2)
    # Belief.update only assembles z and calls blr_update: identical arithmetic
    np.testing.assert_array_equal(b1.theta, th)
    np.testing.assert_array_equal(b1.Sigma, S)
    # one input broadcast against a batch of states
    xb = np.stack([x, 2 * x, 3 * x])
    bb = b.update(xb, u, np.stack([xn] * 3), sigma_w2=paper.sigma_w2)
    assert bb.batch_shape == (3,)
    b2 = b.scaled(1.05)
    np.testing.assert_array_equal(b2.Sigma, 1.05 * b.Sigma)  # the same multiplication
    np.testing.assert_array_equal(b2.theta, b.theta)


# ----------------------------------------------------------------------------------------------------------------------
# information gain


def test_information_gain_is_logdet_decrease_after_update(random_spd):
    rng = np.random.default_rng(300)
    n, m = 2, 1
    p = n * (n + m)
    Sigma = random_spd(rng, p, batch=(8,))
    z = rng.standard_normal((8, n + m))
    x_next = rng.standard_normal((8, n))
    for s2 in (5e-4, 0.1, 10.0):
        _, S1 = dm.blr_update(np.zeros(p), Sigma, z, x_next, sigma_w2=s2)
        gain = dm.information_gain(Sigma, z, sigma_w2=s2, n=n)
        ref = np.linalg.slogdet(Sigma)[1] - np.linalg.slogdet(S1)[1]
        # gains are O(1) to O(10) nats; the two sides differ by rounding in S1 relative to its smallest
        # eigenvalue (cond(Sigma_{t+1}) <= ~1e5 here): 1e-8 relative is far above that and far below any error
        np.testing.assert_allclose(gain, ref, rtol=1e-8, atol=0)
        approx = dm.information_gain_approx(Sigma, z, sigma_w2=s2, n=n)
        # log det(I + X) <= tr(X) for PSD X: the approximation is an upper bound (rounding slack 1e-12)
        assert np.all(gain <= approx * (1 + 1e-12))


def test_information_gain_approx_is_z_W_z_and_trace_form(random_spd):
    rng = np.random.default_rng(301)
    n, m = 3, 2
    p = n * (n + m)
    Sigma = random_spd(rng, p, batch=(5,))
    z = rng.standard_normal((5, n + m))
    s2 = 0.3
    approx = dm.information_gain_approx(Sigma, z, sigma_w2=s2, n=n)
    W = dm.info_weight(Sigma, sigma_w2=s2, n=n)
    zWz = np.einsum("bi,bij,bj->b", z, W, z)
    trace = np.array([np.trace(Sigma[b] @ np.kron(np.outer(z[b], z[b]), np.eye(n))) / s2 for b in range(5)])
    # the same quadratic form summed in different orders: rounding of O(10) sums
    np.testing.assert_allclose(approx, zWz, rtol=1e-12, atol=0)
    np.testing.assert_allclose(approx, trace, rtol=1e-12, atol=0)


def test_information_gain_approx_is_first_order_for_small_sigma(random_spd):
    rng = np.random.default_rng(302)
    Sigma = random_spd(rng, 6)
    z = rng.standard_normal(3)
    for scale in (1e-3, 1e-5):
        exact = dm.information_gain(scale * Sigma, z, sigma_w2=1.0, n=2)
        approx = dm.information_gain_approx(scale * Sigma, z, sigma_w2=1.0, n=2)
        # log det(I + X) = tr X - tr(X^2)/2 + ...: the relative gap is O(||X||) = O(scale * 10); factor 10 margin
        assert abs(exact - approx) <= 100 * scale * approx


def test_mahalanobis2_by_hand(random_spd):
    rng = np.random.default_rng(303)
    S = random_spd(rng, 6, batch=(4,))
    a = rng.standard_normal((4, 6))
    b = rng.standard_normal((4, 6))
    ref = np.array([(a[i] - b[i]) @ np.linalg.solve(S[i], a[i] - b[i]) for i in range(4)])
    # Cholesky vs LU solve of well-conditioned (cond <= 20) systems: a few ulps
    np.testing.assert_allclose(dm.mahalanobis2(a, b, S), ref, rtol=1e-12, atol=0)


# ----------------------------------------------------------------------------------------------------------------------
# batches that do not broadcast


def test_belief_refuses_mean_and_covariance_batches_that_do_not_broadcast():
    from dualmpc.exceptions import ShapeError

    with pytest.raises(ShapeError) as info:
        dm.Belief(np.zeros((4, 6)), np.broadcast_to(np.eye(6), (3, 6, 6)), 2)
    assert (
        str(info.value) == "theta, Sigma: expected batch shapes that broadcast together, found theta (4,), Sigma (3,)"
    )


def test_belief_update_refuses_a_state_batch_that_does_not_broadcast_with_the_belief():
    from dualmpc.exceptions import ShapeError

    b = dm.Belief(np.zeros((4, 6)), np.eye(6), 2)
    with pytest.raises(
        ShapeError, match=r"^x, u, x_next, belief: .* found x \(5,\), u \(5,\), x_next \(5,\), belief \(4,\)$"
    ):
        b.update(np.zeros((5, 2)), np.zeros((5, 1)), np.zeros((5, 2)), sigma_w2=1e-3)
    with pytest.raises(ShapeError, match=r"^x_next: expected shape \(\.\.\., 2,\), found \(4, 3\)$"):
        b.update(np.zeros((4, 2)), np.zeros((4, 1)), np.zeros((4, 3)), sigma_w2=1e-3)
    assert b.update(np.zeros(2), np.zeros(1), np.zeros((4, 2)), sigma_w2=1e-3).theta.shape == (4, 6)  # broadcasts
