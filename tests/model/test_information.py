"""Tests of :mod:`dualmpc.model.information`: W(Sigma) (eq:W, eq:W_definition), L(Sigma) (eq:L) and the alpha limits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import dualmpc as dm


def _is_pd(M):
    try:
        np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return False
    return True


@st.composite
def _sigma_and_z(draw):
    """n in 1..3, m in 1..2, an SPD Sigma = G G' + delta I and a vector z, all drawn by hypothesis."""
    n = draw(st.integers(1, 3))
    m = draw(st.integers(1, 2))
    p = n * (n + m)
    elems = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
    G = draw(hnp.arrays(np.float64, (p, p), elements=elems))
    delta = draw(st.floats(1e-3, 2.0))
    z = draw(hnp.arrays(np.float64, (n + m,), elements=elems))
    s2 = draw(st.floats(1e-4, 10.0))
    Sigma = G @ G.T + delta * np.eye(p)
    return n, Sigma, z, s2


@settings(max_examples=150, deadline=None, derandomize=True)
@given(_sigma_and_z())
def test_z_W_z_equals_trace_identity(case):
    """eq:W_definition: z' W(Sigma) z = tr(Sigma (z z' kron I_n)) / sigma_w2 for random SPD Sigma."""
    n, Sigma, z, s2 = case
    W = dm.info_weight(Sigma, sigma_w2=s2, n=n)
    lhs = z @ W @ z
    rhs = np.trace(Sigma @ np.kron(np.outer(z, z), np.eye(n))) / s2
    # both are sums of the same p^2 products of O(|Sigma| |z|^2) terms in different order: rounding is at most
    # ~p^2 ulps of the largest |term| sum, hence the scale sum|Sigma| |z|^2 / s2
    scale = np.sum(np.abs(Sigma)) * np.dot(z, z) / s2
    assert abs(lhs - rhs) <= 1e-12 * (scale + 1e-300)
    # W is symmetric PSD for an SPD Sigma (it is a Gram matrix of the block traces)
    assert np.array_equal(W, W.T) or np.max(np.abs(W - W.T)) <= 1e-14 * np.max(np.abs(W))
    assert np.linalg.eigvalsh(0.5 * (W + W.T))[0] >= -1e-12 * np.max(np.abs(W))


def test_W_is_block_traces_by_hand():
    rng = np.random.default_rng(400)
    n, d = 3, 5
    G = rng.standard_normal((n * d, n * d))
    Sigma = G @ G.T
    W = dm.info_weight(Sigma, sigma_w2=0.5, n=n)
    ref = np.empty((d, d))
    for i in range(d):
        for j in range(d):
            ref[i, j] = np.trace(Sigma[i * n : (i + 1) * n, j * n : (j + 1) * n]) / 0.5
    # sums of n = 3 numbers in possibly another order
    np.testing.assert_allclose(W, ref, rtol=1e-13, atol=0)
    # batched: each W equals the unbatched one
    Sb = np.stack([Sigma, 2 * Sigma])
    Wb = dm.info_weight(Sb, sigma_w2=0.5, n=n)
    np.testing.assert_allclose(Wb[1], 2 * W, rtol=1e-13, atol=0)  # as above


def test_paper_W_and_L_eigenvalues(paper):
    W = dm.info_weight(paper.Sigma0, sigma_w2=paper.sigma_w2, n=2)
    # tr(I_2) / 5e-4 = 4000 on the diagonal, 0 off it; 2 / 5e-4 is 4000 up to one rounding
    np.testing.assert_allclose(W, 4000.0 * np.eye(3), rtol=1e-14, atol=0)
    L = dm.stage_matrix(paper.Q, paper.R, W, paper.alpha)
    lam = np.linalg.eigvalsh(L)
    # diag(10, 1, 1) - 4000 I: the paper's numbers, exact up to rounding of 4000
    np.testing.assert_allclose(lam, [-3999.0, -3999.0, -3990.0], rtol=1e-13, atol=0)


def test_stage_matrix_ce_and_alpha_zero(paper):
    M = dm.stage_matrix(paper.Q, paper.R)
    np.testing.assert_array_equal(M, np.diag([10.0, 1.0, 1.0]))  # assembled from exact numbers
    W = np.stack([np.eye(3), 2 * np.eye(3)])
    M0 = dm.stage_matrix(paper.Q, paper.R, W, 0.0)
    assert M0.shape == (2, 3, 3)
    np.testing.assert_array_equal(M0[1], M)
    L = dm.stage_matrix(paper.Q, paper.R, W, 0.5)
    np.testing.assert_array_equal(L[1], M - np.eye(3))  # 0.5 * 2 = 1 exactly


def _check_threshold(alpha_max, is_pd_at):
    """PD just below alpha_max, not PD just above (relative step 1e-6: far above eigenvalue rounding)."""
    assert np.isfinite(alpha_max) and alpha_max > 0
    assert is_pd_at(alpha_max * (1 - 1e-6))
    assert not is_pd_at(alpha_max * (1 + 1e-6))


def test_max_alpha_stage_paper_value_and_threshold(paper):
    a = dm.max_alpha_stage(paper.Sigma0, Q=paper.Q, R=paper.R, sigma_w2=paper.sigma_w2)
    # L = diag(10, 1, 1) - 4000 alpha I is PD iff alpha < 1 / 4000
    np.testing.assert_allclose(a, 1 / 4000, rtol=1e-12, atol=0)
    W = dm.info_weight(paper.Sigma0, sigma_w2=paper.sigma_w2, n=2)
    _check_threshold(float(a), lambda al: _is_pd(dm.stage_matrix(paper.Q, paper.R, W, al)))
    # the paper's alpha = 1 is 4000 times too large for L > 0 (D-NONCONVEX)
    assert paper.alpha > a


def test_max_alpha_stage_random_batched(random_spd):
    rng = np.random.default_rng(401)
    Q = random_spd(rng, 2)
    R = random_spd(rng, 2)
    Sigma = random_spd(rng, 8, batch=(6,))
    a = dm.max_alpha_stage(Sigma, Q=Q, R=R, sigma_w2=0.7)
    assert a.shape == (6,)
    W = dm.info_weight(Sigma, sigma_w2=0.7, n=2)
    for b in range(6):
        _check_threshold(float(a[b]), lambda al, b=b: _is_pd(dm.stage_matrix(Q, R, W[b], al)))
    # W = 0 (no uncertainty): any alpha keeps L = blkdiag(Q, R) positive definite
    assert dm.max_alpha_stage(np.zeros((8, 8)), Q=Q, R=R, sigma_w2=0.7) == np.inf


def test_max_alpha_hessian_threshold_and_ordering(paper, random_spd):
    rng = np.random.default_rng(402)
    Sigmas = np.concatenate([paper.Sigma0[None], random_spd(rng, 6, batch=(4,), scale=0.5)])
    a_h = dm.max_alpha_hessian(
        paper.A0, paper.B0, Sigmas, Q=paper.Q, R=paper.R, P=paper.P, N=paper.N, sigma_w2=paper.sigma_w2
    )
    a_s = dm.max_alpha_stage(Sigmas, Q=paper.Q, R=paper.R, sigma_w2=paper.sigma_w2)
    # L > 0 implies H > 0 (H is a congruence of blkdiag(L, ..., P)), so the Hessian bound is never smaller;
    # 1e-12 relative slack for the two eigenvalue computations
    assert np.all(a_h >= a_s * (1 - 1e-12))
    W = dm.info_weight(Sigmas, sigma_w2=paper.sigma_w2, n=2)
    for b in range(Sigmas.shape[0]):

        def hess_pd(al, b=b):
            L = dm.stage_matrix(paper.Q, paper.R, W[b], al)
            H = dm.condense(paper.A0, paper.B0, paper.x0, L, paper.P, paper.N).H
            return _is_pd(H)

        _check_threshold(float(a_h[b]), hess_pd)


@pytest.mark.parametrize("N", [1, 2, 5])
def test_max_alpha_hessian_matches_bisection(paper, N):
    """An independent computation of the threshold: bisection on lambda_min(H(alpha))."""
    W = dm.info_weight(0.3 * paper.Sigma0, sigma_w2=paper.sigma_w2, n=2)

    def lam_min(al):
        L = dm.stage_matrix(paper.Q, paper.R, W, al)
        return np.linalg.eigvalsh(dm.condense(paper.A0, paper.B0, paper.x0, L, paper.P, N).H)[0]

    lo, hi = 0.0, 1.0
    assert lam_min(lo) > 0 > lam_min(hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if lam_min(mid) > 0 else (lo, mid)
    a = dm.max_alpha_hessian(
        paper.A0, paper.B0, 0.3 * paper.Sigma0, Q=paper.Q, R=paper.R, P=paper.P, N=N, sigma_w2=paper.sigma_w2
    )
    # 60 bisection steps pin the root to 2^-60; the eigenvalue rounding near the root limits both to ~1e-10 relative
    np.testing.assert_allclose(a, lo, rtol=1e-9, atol=0)
