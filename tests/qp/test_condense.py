"""Tests of :mod:`dualmpc.qp.condense`: the condensed cost 1/2 U'HU + f'U + c equals the MPC cost by direct simulation."""

from __future__ import annotations

import numpy as np
import pytest

import dualmpc as dm


def _sym(M):
    return 0.5 * (M + np.swapaxes(M, -1, -2))


def _quad(H, f, c, U):
    """1/2 U'HU + f'U + c with U (..., N m)."""
    return 0.5 * np.einsum("...i,...ij,...j->...", U, H, U) + np.einsum("...i,...i->...", f, U) + c


def _stage(rng, n, m, kind, batch=()):
    d = n + m
    if kind == "pd":
        G = rng.standard_normal((*batch, d, d))
        return G @ np.swapaxes(G, -1, -2) + 0.1 * np.eye(d)
    if kind == "blockdiag":
        L = np.zeros((*batch, d, d))
        G = rng.standard_normal((*batch, n, n))
        L[..., :n, :n] = G @ np.swapaxes(G, -1, -2) + np.eye(n)
        L[..., n:, n:] = np.eye(m)
        return L
    # indefinite with cross terms x-u
    return _sym(rng.standard_normal((*batch, d, d)) * 3.0)


@pytest.mark.parametrize("kind", ["pd", "blockdiag", "indefinite"])
@pytest.mark.parametrize(("n", "m", "N"), [(1, 1, 1), (2, 1, 3), (3, 2, 4), (4, 3, 2)])
def test_condensed_cost_equals_direct_simulation(kind, n, m, N):
    rng = np.random.default_rng(500 + 10 * n + m + 100 * N)
    B_ = 7  # batch of models, states, stage matrices and input sequences
    A = rng.standard_normal((B_, n, n)) * 0.6
    B = rng.standard_normal((B_, n, m))
    x0 = rng.standard_normal((B_, n))
    L = _stage(rng, n, m, kind, batch=(B_,))
    P = _stage(rng, n, 0, "pd", batch=(B_,)) if kind != "indefinite" else _sym(rng.standard_normal((B_, n, n)))
    qp = dm.condense(A, B, x0, L, P, N)
    assert qp.H.shape == (B_, N * m, N * m) and qp.f.shape == (B_, N * m) and qp.c.shape == (B_,)
    assert np.array_equal(qp.H, np.swapaxes(qp.H, -1, -2))  # symmetrised by construction
    # many input sequences per problem: a quadratic that matches at > (Nm+1)(Nm+2)/2 generic points is identical
    U = rng.standard_normal((40, B_, N, m)) * 2.0
    J_direct = dm.mpc_cost(A, B, x0, U, L, P)
    J_cond = _quad(qp.H, qp.f, qp.c, U.reshape(40, B_, N * m))
    # the costs are sums of O(10 - 1e3) terms evaluated in different orders: relative 1e-10 of the sum of
    # absolute stage terms covers the rounding (cancellation happens with indefinite L)
    scale = 1.0 + np.abs(J_direct) + np.abs(J_cond)
    np.testing.assert_array_less(np.abs(J_direct - J_cond), 1e-10 * scale)


def test_condense_shared_model_batch_of_states_and_stage_matrices():
    """A shared model with a batch of states (the oracle's case) and a batch of stage matrices (dual's case)."""
    rng = np.random.default_rng(510)
    n, m, N = 2, 1, 3
    A = rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    x0 = rng.standard_normal((5, n))
    L = _stage(rng, n, m, "indefinite")
    P = np.eye(n)
    qp = dm.condense(A, B, x0, L, P, N)
    assert qp.f.shape == (5, N * m)
    for i in range(5):
        one = dm.condense(A, B, x0[i], L, P, N)
        # the same formulas on a batch: identical up to summation order
        np.testing.assert_allclose(qp.f[i], one.f, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(qp.c[i], one.c, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.broadcast_to(qp.H, (5, N, N))[i], one.H, rtol=1e-12, atol=1e-12)
    Lb = np.stack([_stage(rng, n, m, "indefinite") for _ in range(4)])
    qpb = dm.condense(A, B, x0[0], Lb, P, N)
    assert qpb.H.shape == (4, N * m, N * m)
    U = rng.standard_normal((4, N, m))
    np.testing.assert_allclose(  # as above
        _quad(qpb.H, qpb.f, qpb.c, U.reshape(4, N * m)),
        dm.mpc_cost(A, B, x0[0], U, Lb, P),
        rtol=1e-10,
        atol=1e-10,
    )


def test_prediction_matrices_match_simulation():
    rng = np.random.default_rng(520)
    n, m, N = 3, 2, 5
    A = rng.standard_normal((4, n, n)) * 0.7
    B = rng.standard_normal((4, n, m))
    x0 = rng.standard_normal((4, n))
    U = rng.standard_normal((4, N, m))
    Omega, Gamma = dm.prediction_matrices(A, B, N)
    assert Omega.shape == (4, (N + 1) * n, n) and Gamma.shape == (4, (N + 1) * n, N * m)
    X = np.einsum("bij,bj->bi", Omega, x0) + np.einsum("bij,bj->bi", Gamma, U.reshape(4, N * m))
    X_sim = dm.predict_states(A, B, x0, U)
    # products of up to N = 5 O(1) matrices: rounding of O(10) numbers
    np.testing.assert_allclose(X.reshape(4, N + 1, n), X_sim, rtol=1e-12, atol=1e-12)
    # the first block row is x0 itself, and Gamma is block lower triangular (causality)
    np.testing.assert_array_equal(X_sim[:, 0], x0)
    G = Gamma.reshape(4, N + 1, n, N, m)
    for k in range(N + 1):
        for j in range(k, N):
            assert np.all(G[:, k, :, j, :] == 0.0)


def test_ce_condensed_hessian_is_positive_definite_and_paper_dual_is_not(paper):
    M = dm.stage_matrix(paper.Q, paper.R)
    H_ce = dm.condense(paper.A0, paper.B0, paper.x0, M, paper.P, paper.N).H
    assert np.linalg.eigvalsh(H_ce)[0] > 0  # R > 0 makes the CE Hessian PD
    W = dm.info_weight(paper.Sigma0, sigma_w2=paper.sigma_w2, n=2)
    H_d = dm.condense(paper.A0, paper.B0, paper.x0, dm.stage_matrix(paper.Q, paper.R, W, 1.0), paper.P, paper.N).H
    assert np.linalg.eigvalsh(H_d)[-1] < 0  # D-NONCONVEX: negative definite at the paper's numbers


def test_k0_term_is_included(paper):
    """Decision 2: the stage sum starts at k = 0, so x0' Lxx x0 is in c and the x0-u0 cross terms are in f."""
    L = np.zeros((3, 3))
    L[0, 2] = L[2, 0] = 1.0  # only the cross term x_1 u
    qp = dm.condense(paper.A0, paper.B0, paper.x0, L, np.zeros((2, 2)), 1)
    # N = 1: J(u0) = 2 x0[0] u0 exactly, so H = 0, f = 2 x0[0], c = 0
    np.testing.assert_allclose(qp.H, 0.0, atol=1e-15)
    np.testing.assert_allclose(qp.f, [2 * paper.x0[0]], rtol=1e-15)
    L2 = np.diag([3.0, 0.0, 0.0])
    qp2 = dm.condense(paper.A0, paper.B0, paper.x0, L2, np.zeros((2, 2)), 1)
    np.testing.assert_allclose(qp2.c, 3 * paper.x0[0] ** 2, rtol=1e-15)  # x0' Lxx x0, one rounding


def test_condense_names_the_arguments_whose_batches_do_not_broadcast():
    from dualmpc.exceptions import ShapeError
    from dualmpc.qp.condense import condense

    A, B = np.zeros((4, 2, 2)), np.zeros((4, 2, 1))
    with pytest.raises(ShapeError, match=r"^A, B, x0, L, P: .* found A \(4,\), B \(4,\), x0 \(5,\), L \(\), P \(\)$"):
        condense(A, B, np.zeros((5, 2)), np.eye(3), np.eye(2), 3)
    with pytest.raises(ShapeError, match=r"^x0: expected shape \(\.\.\., 2\), found \(4, 3\)$"):
        condense(A, B, np.zeros((4, 3)), np.eye(3), np.eye(2), 3)
    with pytest.raises(ShapeError, match=r"^A, B: expected shapes .* with n, m >= 1"):
        condense(np.eye(2), np.zeros((2, 0)), np.zeros(2), np.eye(2), np.eye(2), 3)
