"""Tests of :mod:`dualmpc.study.sensitivity`: the exact covariance sensitivity (eq:Gt as eps -> 0) and its flags.

The reference is an independent central finite difference of the dual policy,
``||u(1 + h) - u(1 - h)|| / (2 h ||Sigma||_F)`` with ``h = 1e-6``, computed by
:class:`dualmpc.DualPolicy` (its own stage matrix, condensation and QP solve). Its truncation
error is O(h^2) ~ 1e-12 relative; its rounding error is ~1e-16 |u| / (h |du/deps|), below 1e-8
relative in the cases built here, so agreement to 1e-6 relative tests the formula, not the noise.
"""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

import dualmpc as dm
from dualmpc.model.belief import mat
from dualmpc.results.schema import SENSITIVITY_VARIABLES
from dualmpc.study.config import paper_config
from dualmpc.study.run import run_study
from dualmpc.study.sensitivity import _face_derivative, add_exact_sensitivity, dual_sensitivity

S2 = 5e-4
H_FD = 1e-6
RTOL = 1e-6  # see the module docstring


@pytest.fixture(scope="module")
def model() -> tuple[np.ndarray, np.ndarray]:
    """The paper's biased prior mean of the double integrator (A_hat_0, B_hat_0)."""
    system = dm.double_integrator(0.1, sigma_w2=S2)
    return system.A + np.array([[0.5, 0.5], [0.0, 0.25]]), system.B + np.array([[0.1], [0.25]])


def _cost(bound: float) -> dm.MPCCost:
    Q = np.diag([10.0, 1.0])
    return dm.MPCCost(Q=Q, R=np.eye(1), P=Q, N=3, u_min=[-bound], u_max=[bound])


def _central(x, A, B, Sigma, cost, alpha, h=H_FD):
    """Central difference of the dual policy along Sigma -> (1 + eps) Sigma: (G, d U / d eps)."""
    pol = dm.DualPolicy(cost, alpha=alpha, sigma_w2=S2)
    rp = pol.solve_model(x, A, B, (1.0 + h) * Sigma)
    rm = pol.solve_model(x, A, B, (1.0 - h) * Sigma)
    snorm = np.linalg.norm(Sigma, axis=(-2, -1))
    G = np.linalg.norm(rp.u - rm.u, axis=-1) / (2.0 * h * snorm)
    return G, (rp.U - rm.U) / (2.0 * h)


def _assert_matches_central(r, x, A, B, Sigma, cost, alpha):
    G_c, dU_c = _central(x, A, B, Sigma, cost, alpha)
    np.testing.assert_allclose(r.G_exact, G_c, rtol=RTOL, atol=0.0)
    # the whole plan, relative to its size (components with du = 0 are exactly 0 in both)
    scale = np.max(np.abs(dU_c), axis=(-2, -1), keepdims=True)
    assert np.all(np.abs(r.dU - dU_c) <= RTOL * scale), np.max(np.abs(r.dU - dU_c) / scale)


def test_interior_solution_with_small_covariance_matches_central_difference(model):
    A, B = model
    cost, Sigma, x = _cost(10.0), 1e-4 * np.eye(6), np.array([0.4, 0.1])
    r = dual_sensitivity(x, A, B, Sigma, cost=cost, alpha=1.0, sigma_w2=S2)
    assert np.all(r.active == 0)  # premise: every input free
    assert not r.nonconvex and not r.weakly_active and not r.active_set_change and r.face_pd
    assert r.G_exact > 100.0  # a strong dependence on the covariance, not a trivially zero one
    _assert_matches_central(r, x, A, B, Sigma, cost, 1.0)
    # the formula: du_F = alpha H_FF^{-1} (H_W u + f_W)_F with every input free
    W = dm.info_weight(Sigma, sigma_w2=S2, n=2)
    ce = dm.condense(A, B, x, cost.stage, cost.P, cost.N)
    cw = dm.condense(A, B, x, W, np.zeros((2, 2)), cost.N)
    H = ce.H - cw.H
    U = r.U.reshape(-1)
    np.testing.assert_allclose(r.dU.reshape(-1), np.linalg.solve(H, cw.H @ U + cw.f), rtol=1e-12)


def test_strongly_active_bounds_match_central_difference(model):
    A, B = model
    cost, Sigma = _cost(1.0), 1e-4 * np.eye(6)
    x = np.array([[-0.84, 0.92], [0.92, -0.78], [0.63, 2.48], [0.4, 0.1]])
    r = dual_sensitivity(x, A, B, Sigma, cost=cost, alpha=1.0, sigma_w2=S2)
    # premise: u_0 free with u_1 on its lower bound; u_0 on its bound with the rest free; every bound active
    np.testing.assert_array_equal(r.active[:3], [[0, -1, 0], [-1, 0, 0], [-1, -1, -1]])
    assert not np.any(r.nonconvex | r.weakly_active | r.active_set_change) and np.all(r.face_pd)
    assert np.all(r.margin > 1e-3)  # bounds strongly active: multipliers well away from zero
    assert r.G_exact[0] > 100.0 and r.G_exact[1] == 0.0 and r.G_exact[2] == 0.0
    assert np.all(r.dU[2] == 0.0) and np.any(r.dU[1] != 0.0)  # active inputs do not move, free ones do
    _assert_matches_central(r, x, A, B, Sigma, cost, 1.0)


def test_batched_over_leading_dimensions(model):
    A, B = model
    cost = _cost(1.0)
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.0, 1.0, (2, 3, 2))
    Sigma = np.stack([s * np.eye(6) for s in (1e-4, 2e-4, 5e-4)])  # (3, 6, 6), broadcast against x
    r = dual_sensitivity(x, A, B, Sigma, cost=cost, alpha=1.0, sigma_w2=S2)
    assert r.u.shape == (2, 3, 1) and r.dU.shape == (2, 3, 3, 1) and r.G_exact.shape == (2, 3)
    assert r.active.shape == (2, 3, 3) and r.nonconvex.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            one = dual_sensitivity(x[i, j], A, B, Sigma[j], cost=cost, alpha=1.0, sigma_w2=S2)
            # the same problem solved alone: identical up to rounding of the batched linear algebra
            np.testing.assert_allclose(r.dU[i, j], one.dU, rtol=1e-12, atol=1e-12 * np.max(np.abs(one.dU)))
            assert r.nonconvex[i, j] == one.nonconvex and r.active_set_change[i, j] == one.active_set_change


def _touching_scale(A, B, Sigma, alpha, eps=0.0):
    """Scale s at which the unconstrained first input of x = s [1, 0.25] reaches -1 (bounds +-1)."""
    r = dual_sensitivity(np.array([1.0, 0.25]), A, B, (1.0 + eps) * Sigma, cost=_cost(1e3), alpha=alpha, sigma_w2=S2)
    assert np.all(r.active == 0)
    return -1.0 / float(r.u[0])


def test_active_set_change_flag(model):
    """At Sigma every input is free; at 1.05 Sigma the exploration pushes u_0 onto its bound."""
    A, B = model
    Sigma = 1e-4 * np.eye(6)
    s0, s_eps = _touching_scale(A, B, Sigma, 1.0), _touching_scale(A, B, Sigma, 1.0, eps=0.05)
    assert s_eps < s0  # premise: exploration enlarges |u_0|
    x = 0.5 * (s0 + s_eps) * np.array([1.0, 0.25])
    r = dual_sensitivity(x, A, B, Sigma, cost=_cost(1.0), alpha=1.0, sigma_w2=S2, eps=0.05)
    np.testing.assert_array_equal(r.active, [0, 0, 0])
    assert r.active_eps[0] == -1 and r.active_set_change
    assert not r.weakly_active and not r.nonconvex
    # the derivative is still that of the free face; the finite difference of eq:Gt spans the kink and is smaller
    _assert_matches_central(r, x, A, B, Sigma, _cost(1.0), 1.0)
    assert r.G_fd < 0.9 * r.G_exact
    # a small eps stays on the face: no change
    r_small = dual_sensitivity(x, A, B, Sigma, cost=_cost(1.0), alpha=1.0, sigma_w2=S2, eps=1e-4)
    assert not r_small.active_set_change


def test_weakly_active_flag(model):
    """u_0 exactly on its bound with a zero multiplier (the unconstrained minimiser touches the box)."""
    A, B = model
    Sigma = 1e-4 * np.eye(6)
    x = _touching_scale(A, B, Sigma, 1.0) * np.array([1.0, 0.25])
    r = dual_sensitivity(x, A, B, Sigma, cost=_cost(1.0), alpha=1.0, sigma_w2=S2)
    np.testing.assert_allclose(r.u, [-1.0], rtol=0, atol=1e-12)
    assert r.weakly_active and r.margin <= 1e-12 and not r.nonconvex
    # a looser tolerance flags a nearby state too; a state well inside is not flagged
    near = dual_sensitivity(0.999 * x, A, B, Sigma, cost=_cost(1.0), alpha=1.0, sigma_w2=S2, weak_tol=1e-2)
    assert near.weakly_active
    inside = dual_sensitivity(0.5 * x, A, B, Sigma, cost=_cost(1.0), alpha=1.0, sigma_w2=S2)
    assert not inside.weakly_active


def test_nonconvex_flag_and_derivative_on_the_face(model):
    A, B = model
    # the paper's prior (Sigma_0 = I, alpha = 1): a vertex of the box, no free input, derivative 0
    r = dual_sensitivity(np.array([0.4, 0.1]), A, B, np.eye(6), cost=_cost(10.0), alpha=1.0, sigma_w2=S2)
    assert r.nonconvex and r.lambda_min_H < -1000.0 and np.all(r.active != 0)
    assert r.G_exact == 0.0 and r.G_fd == 0.0 and r.face_pd and r.lambda_min_HFF == np.inf
    # mildly indefinite: the global minimiser has u_0 free on a face with H_FF > 0; derivative of that face
    x, Sigma = np.array([0.02, 0.0]), 5e-4 * np.eye(6)
    r = dual_sensitivity(x, A, B, Sigma, cost=_cost(1.0), alpha=1.0, sigma_w2=S2)
    assert r.nonconvex and r.lambda_min_H < 0.0
    np.testing.assert_array_equal(r.active, [0, 1, 1])
    assert r.face_pd and r.lambda_min_HFF > 0.0 and not r.active_set_change
    assert np.isfinite(r.G_exact) and r.G_exact > 0.0
    _assert_matches_central(r, x, A, B, Sigma, _cost(1.0), 1.0)


def test_face_derivative_is_nan_where_the_free_block_is_not_positive_definite():
    H = np.array([[[2.0, 0.0], [0.0, -1.0]], [[2.0, 0.0], [0.0, -1.0]]])
    rhs = np.ones((2, 2))
    active = np.array([[0, 0], [0, 1]], dtype=np.int8)  # both free (H_FF indefinite); only the first free
    dU, face_pd, lam = _face_derivative(H, rhs, active, pd_tol=1e-12)
    assert np.all(np.isnan(dU[0])) and not face_pd[0] and lam[0] == -1.0
    np.testing.assert_allclose(dU[1], [0.5, 0.0], rtol=1e-15)  # H_FF = 2: 1 / 2, the active input fixed
    assert face_pd[1] and lam[1] == 2.0


def test_alpha_zero_has_no_covariance_dependence(model):
    A, B = model
    r = dual_sensitivity(np.array([0.4, 0.1]), A, B, np.eye(6), cost=_cost(10.0), alpha=0.0, sigma_w2=S2)
    assert r.G_exact == 0.0 and r.G_fd == 0.0 and not r.nonconvex and not r.active_set_change


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"cost": "Q"}, dm.InvalidTypeError, r"cost: expected an MPCCost, found str"),
        ({"Sigma": np.eye(5)}, dm.ShapeError, r"Sigma: expected shape \(\.\.\., 6, 6\), found \(5, 5\)"),
        ({"Sigma": -np.eye(6)}, dm.NotPositiveDefiniteError, r"Sigma: expected a positive semidefinite matrix"),
        ({"x": [1.0, 2.0, 3.0]}, dm.ShapeError, r"x: expected shape \(\.\.\., 2,\), found \(3,\)"),
        ({"alpha": -1.0}, dm.OutOfRangeError, r"alpha: expected a value >= 0, found -1"),
        ({"eps": 0.0}, dm.OutOfRangeError, r"eps: expected a value > 0, found 0"),
        ({"sigma_w2": 0.0}, dm.OutOfRangeError, r"sigma_w2: expected a value > 0, found 0"),
        ({"clip_fraction": 1.0}, dm.OutOfRangeError, r"clip_fraction: expected a value < 1, found 1"),
        ({"backend": "gpu"}, dm.OutOfRangeError, r"backend: expected 'auto', 'numba' or 'numpy', found 'gpu'"),
    ],
)
def test_bad_arguments(model, kwargs, exc, match):
    A, B = model
    args = {"x": np.array([0.4, 0.1]), "Sigma": np.eye(6), "cost": _cost(10.0), "alpha": 1.0, "sigma_w2": S2}
    args.update(kwargs)
    x, Sigma = args.pop("x"), args.pop("Sigma")
    with pytest.raises(exc, match=match):
        dual_sensitivity(x, A, B, Sigma, **args)


# ---------------------------------------------------------------------------------------------
# post hoc on a results Dataset
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def study():
    cfg = paper_config().replace(steps=30, episodes=2)
    ds = run_study(cfg)
    return cfg, ds, add_exact_sensitivity(ds, cfg)


def test_add_exact_sensitivity_variables_and_attributes(study):
    cfg, ds, out = study
    assert "G_exact" not in ds  # the input is not modified
    for name, var in SENSITIVITY_VARIABLES.items():
        assert out[name].dims == var.dims and out[name].attrs == var.attrs()
    assert np.all(np.isnan(out["G_exact"].values[:, :, -1]))
    for name in ("active_set_change", "weakly_active", "nonconvex", "sensitivity_regular"):
        assert out[name].dtype == np.int8 and np.all(out[name].values[:, :, -1] == -1)
        assert set(np.unique(out[name].values[:, :, :-1])) <= {0, 1}
    # the recomputed QPs reproduce the logged ones: inputs to rounding, the logged forward difference G to
    # rounding amplified by 1 / (eps ||Sigma||_F) (||Sigma||_F down to ~1e-3 here)
    assert out.attrs["sensitivity_check_u_dual"] <= 1e-12
    assert out.attrs["sensitivity_check_G"] <= 1e-9
    assert out.attrs["sensitivity_eps"] == cfg.study.eps
    # the logged nonconvexity verdict of the study (solver path 2 = face enumeration) is the same
    np.testing.assert_array_equal(out["nonconvex"].values[:, :, :-1], (ds["qp_path_dual"].values[:, :, :-1] == 2))
    # without a config: read from the Dataset's config_toml
    again = add_exact_sensitivity(ds)
    np.testing.assert_array_equal(again["G_exact"].values, out["G_exact"].values)


def test_real_study_exact_vs_finite_differences(study):
    cfg, _, out = study
    sl = (slice(None), slice(None), slice(0, -1))
    Ge, G = out["G_exact"].values[sl], out["G"].values[sl]
    reg = out["sensitivity_regular"].values[sl] == 1
    nonconvex = out["nonconvex"].values[sl] == 1
    assert reg.sum() >= 50 and nonconvex.sum() >= 50  # both regimes occur (early non-convex steps of dual, oracle)
    assert np.all(np.isfinite(Ge[reg]))
    # against the central difference at h = 1e-6 at the logged beliefs (measured: <= ~2e-9 relative)
    Theta = mat(out["theta_hat"].values[sl], 2)
    Gc, _ = _central(
        out["x"].values[sl], Theta[..., :2], Theta[..., 2:], out["Sigma"].values[sl], cfg.cost.build(), cfg.study.alpha
    )
    np.testing.assert_allclose(Ge[reg], Gc[reg], rtol=RTOL, atol=0.0)
    # against the logged forward difference at eps = 0.05 (eq:Gt): first-order close (measured median ~1e-3,
    # the worst ~0.26 relative at steps near the loss of convexity, where u(eps) curves strongly)
    positive = reg & (G > 0)
    rel = np.abs(Ge[positive] - G[positive]) / G[positive]
    assert np.median(rel) <= 1e-2 and np.max(rel) <= 0.5
    np.testing.assert_array_equal(Ge[reg & (G == 0)], 0.0)  # every input on a bound at both covariances
    # non-convex steps of this study sit on vertices: no free input, derivative 0, as the logged G
    assert np.all(Ge[nonconvex & (G == 0)] == 0.0)


def test_forward_difference_converges_to_the_exact_value(study):
    cfg, _, out = study
    reg = out["sensitivity_regular"].values[:, :, :-1] == 1
    idx = np.argwhere(reg)[::7]
    sel = tuple(idx.T)
    Theta = mat(out["theta_hat"].values[:, :, :-1][sel], 2)
    args = (out["x"].values[:, :, :-1][sel], Theta[..., :2], Theta[..., 2:], out["Sigma"].values[:, :, :-1][sel])
    kw = {"cost": cfg.cost.build(), "alpha": cfg.study.alpha, "sigma_w2": S2}
    errs = []
    for eps in (0.05, 5e-3, 5e-4):
        r = dual_sensitivity(*args, eps=eps, **kw)
        ok = r.G_exact > 0
        errs.append(np.max(np.abs(r.G_fd[ok] - r.G_exact[ok]) / r.G_exact[ok]))
    # a first-order error: ten times smaller eps, about ten times smaller error (allow 5x)
    assert errs[1] <= errs[0] / 5.0 and errs[2] <= errs[1] / 5.0


def test_clip_mode_recomputes_the_clipped_policy():
    cfg = paper_config().replace(steps=15, episodes=1, nonconvex="clip")
    out = add_exact_sensitivity(run_study(cfg), cfg)
    assert out.attrs["sensitivity_check_u_dual"] <= 1e-10 and out.attrs["sensitivity_check_G"] <= 1e-8
    assert np.all(out["nonconvex"].values[:, :, :-1] == 0)  # clipping keeps every dual QP convex
    # where alpha is clipped the QP does not move along the ray (logged G = 0): the exact derivative is 0 too
    G, Ge = out["G"].values[:, :, :-1], out["G_exact"].values[:, :, :-1]
    clipped = G <= 1e-8
    assert np.any(clipped) and np.all(Ge[clipped] == 0.0)


def test_add_exact_sensitivity_rejects_other_input(study):
    cfg, ds, _ = study
    with pytest.raises(dm.InvalidTypeError, match=r"ds: expected an xarray.Dataset"):
        add_exact_sensitivity({"x": 1}, cfg)  # type: ignore[arg-type]
    with pytest.raises(dm.InvalidTypeError, match=r"config: expected a StudyConfig, found dict"):
        add_exact_sensitivity(ds, {})  # type: ignore[arg-type]
    summary = xr.Dataset({"S": (("stat", "method", "time"), np.zeros((1, 1, 2)))})
    from dualmpc.exceptions import ResultsError

    with pytest.raises(ResultsError, match=r"expected the full results form"):
        add_exact_sensitivity(summary, cfg)
    with pytest.raises(ResultsError, match=r"\['theta_hat', 'Sigma'\] missing"):
        add_exact_sensitivity(ds.drop_vars(["theta_hat", "Sigma"]), cfg)


def test_the_study_adds_the_exact_sensitivity_itself(tmp_path, capsys):
    """``study.sensitivity`` (and ``dualmpc paper --sensitivity``): the post-hoc variables, in the results file."""
    from dualmpc.cli import main
    from dualmpc.exceptions import OutOfRangeError
    from dualmpc.results.io import read_results

    cfg = paper_config().replace(steps=12, episodes=3)
    post_hoc = add_exact_sensitivity(run_study(cfg), cfg)
    direct = run_study(cfg.replace(sensitivity=True))
    for name in SENSITIVITY_VARIABLES:
        np.testing.assert_array_equal(direct[name].values, post_hoc[name].values, err_msg=name)
    with pytest.raises(OutOfRangeError, match=r"^study\.sensitivity: expected the full form"):
        run_study(cfg.replace(sensitivity=True), summary=True)
    out = tmp_path / "o"
    assert main(["paper", "--steps", "12", "--episodes", "3", "--sensitivity", "--out", str(out), "--no-figures"]) == 0
    ds = read_results(out / "results.nc")
    assert set(SENSITIVITY_VARIABLES) <= set(ds.data_vars) and "study.sensitivity" not in capsys.readouterr().err
    np.testing.assert_array_equal(ds["G_exact"].values, post_hoc["G_exact"].values)
    assert main(["paper", "--steps", "12", "--episodes", "3", "--sensitivity", "--summary", "--out", str(out)]) == 2
    assert "study.sensitivity: expected the full form" in capsys.readouterr().err


def test_stopped_episodes_get_no_sensitivity():
    """D-DIVERGENCE: the steps after an episode stopped hold NaN (flags -1); the others are computed as always."""
    cfg = paper_config().replace(steps=30, episodes=4, divergence_bound=0.5, sensitivity=True)
    ds = run_study(cfg)
    free = run_study(cfg.replace(divergence_bound=float("inf")))
    div = ds["diverged_step"].values
    assert (div >= 0).any() and (div < 0).any()
    for i, e in np.ndindex(div.shape):
        t = div[i, e] if div[i, e] >= 0 else 30
        np.testing.assert_array_equal(ds["G_exact"].values[i, e, :t], free["G_exact"].values[i, e, :t])
        assert np.isnan(ds["G_exact"].values[i, e, t:]).all() and (ds["nonconvex"].values[i, e, t:] == -1).all()
