"""End-to-end checks of a real study run against independent recomputation (issue: `dualmpc paper`)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import xarray as xr

import dualmpc as dm
from dualmpc.study.config import StudyConfig, paper_config
from dualmpc.study.run import run_study
from tests.helpers import daqp_box_qp, three_state_two_input_config

STEPS = 40
EPISODES = 3


@pytest.fixture(scope="module")
def run() -> tuple[StudyConfig, xr.Dataset]:
    cfg = paper_config().replace(steps=STEPS, episodes=EPISODES)
    return cfg, run_study(cfg)


def _models(cfg: StudyConfig) -> tuple[dm.LinearSystem, dm.MPCCost]:
    return cfg.system.build(), cfg.cost.build()


def _qp_by_simulation(A, B, x0, L, P, N, m):
    """Condensed (H, f) of the MPC cost obtained only from direct simulation (dm.mpc_cost).

    The cost is quadratic in U, so second differences with unit steps are exact up to rounding:
    H_ij = J(e_i + e_j) - J(e_i) - J(e_j) + J(0), f_i = (J(e_i) - J(-e_i)) / 2.
    """
    k = N * m

    def J(U):
        return float(dm.mpc_cost(A, B, x0, U.reshape(N, m), L, P))

    E = np.eye(k)
    J0 = J(np.zeros(k))
    Je = np.array([J(E[i]) for i in range(k)])
    H = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            H[i, j] = J(E[i] + E[j]) - Je[i] - Je[j] + J0
    f = np.array([(J(E[i]) - J(-E[i])) / 2 for i in range(k)])
    return H, f


def _global_box_min(H, f, lb, ub):
    """Reference global minimiser: the convex case by DAQP, otherwise every face of the box by numpy."""
    k = f.size
    if np.linalg.eigvalsh(H)[0] > 1e-9 * max(1.0, np.abs(H).max()):
        return daqp_box_qp(H, f, lb, ub)
    best, best_u = np.inf, None
    for state in itertools.product((-1, 0, 1), repeat=k):
        s = np.array(state)
        free = s == 0
        u = np.where(s < 0, lb, ub).astype(float)
        if free.any():
            HFF = H[np.ix_(free, free)]
            if np.linalg.eigvalsh(HFF)[0] <= 0:
                continue
            u[free] = np.linalg.solve(HFF, -(f[free] + H[np.ix_(free, ~free)] @ u[~free]))
            if np.any(u[free] < lb[free] - 1e-12) or np.any(u[free] > ub[free] + 1e-12):
                continue
        val = 0.5 * u @ H @ u + f @ u
        if val < best:
            best, best_u = val, u
    return best_u


def test_logged_beliefs_follow_from_logged_data(run):
    """theta_{t+1}, Sigma_{t+1} follow from (x_t, u_t, x_{t+1}, theta_t, Sigma_t) by the information form."""
    cfg, ds = run
    s2 = cfg.system.sigma_w2
    n = 2
    for mth in ds["method"].values:
        d = ds.sel({"method": mth})
        for e in range(EPISODES):
            for t in range(0, STEPS, 7):
                x = d["x"].values[e, t]
                u = d["u"].values[e, t]
                xn = d["x"].values[e, t + 1]
                th = d["theta_hat"].values[e, t]
                S = d["Sigma"].values[e, t]
                z = np.concatenate([x, u])
                Phi = np.kron(z[None, :], np.eye(n))
                Lam = np.linalg.inv(S) + Phi.T @ Phi / s2  # eq:information_update
                S_next = np.linalg.inv(Lam)
                th_next = S_next @ (np.linalg.solve(S, th) + Phi.T @ xn / s2)
                # Sigma shrinks by orders of magnitude: compare relative to its size; 1e-7 allows the
                # conditioning of two explicit inverses of Sigma_t (up to ~1e5 here)
                scale = np.abs(S_next).max()
                np.testing.assert_allclose(d["Sigma"].values[e, t + 1], S_next, rtol=0, atol=1e-7 * scale)
                np.testing.assert_allclose(d["theta_hat"].values[e, t + 1], th_next, rtol=0, atol=1e-7)


def test_logged_inputs_match_independent_solver(run):
    """u_ce, u_dual, u_dual_eps, u_oracle recomputed at the logged beliefs with DAQP / face search."""
    cfg, ds = run
    system, cost = _models(cfg)
    s2 = system.sigma_w2
    n, m, N = system.n, system.m, cost.N
    lb, ub = np.tile(cost.u_min, N), np.tile(cost.u_max, N)
    alpha, eps = cfg.study.alpha, cfg.study.eps
    checked_nonconvex = 0
    for mi, mth in enumerate(ds["method"].values):
        for e in range(EPISODES):
            for t in (0, 1, 2, 5, 11, 23, STEPS - 1):
                x = ds["x"].values[mi, e, t]
                th = ds["theta_hat"].values[mi, e, t]
                S = ds["Sigma"].values[mi, e, t]
                Theta = dm.mat(th, n)
                A, B = Theta[:, :n], Theta[:, n:]
                M = np.zeros((n + m, n + m))
                M[:n, :n], M[n:, n:] = cost.Q, cost.R
                for name, AA, BB, L in (
                    ("u_ce", A, B, M),
                    ("u_dual", A, B, M - alpha * dm.info_weight(S, sigma_w2=s2, n=n)),
                    ("u_dual_eps", A, B, M - alpha * dm.info_weight((1 + eps) * S, sigma_w2=s2, n=n)),
                    ("u_oracle", system.A, system.B, M),
                ):
                    H, f = _qp_by_simulation(AA, BB, x, L, cost.P, N, m)
                    if np.linalg.eigvalsh(H)[0] <= 0:
                        checked_nonconvex += 1
                    ref = _global_box_min(0.5 * (H + H.T), f, lb, ub)
                    # 1e-8: the agreement target; both solvers certify to ~1e-12
                    np.testing.assert_allclose(
                        ds[name].values[mi, e, t], ref[:m], rtol=0, atol=1e-8, err_msg=f"{mth} {name} e={e} t={t}"
                    )
    assert checked_nonconvex > 0  # the paper's first steps are non-convex and were checked too


def test_metrics_follow_from_logged_values(run):
    cfg, ds = run
    system, cost = _models(cfg)
    T = STEPS
    sl = slice(0, T)
    S = np.linalg.norm(ds["u_dual"].values[:, :, sl] - ds["u_ce"].values[:, :, sl], axis=-1)
    np.testing.assert_allclose(ds["S"].values[:, :, sl], S, rtol=1e-14, atol=0)  # same arithmetic, rounding only
    Sig = ds["Sigma"].values[:, :, sl]
    G = np.linalg.norm(ds["u_dual_eps"].values[:, :, sl] - ds["u_dual"].values[:, :, sl], axis=-1) / (
        cfg.study.eps * np.sqrt((Sig**2).sum((-1, -2)))
    )
    np.testing.assert_allclose(ds["G"].values[:, :, sl], G, rtol=1e-12, atol=0)
    Epar = np.sqrt(((ds["theta_hat"].values - system.theta) ** 2).sum(-1))
    np.testing.assert_allclose(ds["E_par"].values, Epar, rtol=1e-12, atol=0)
    M = np.linalg.norm(ds["u"].values[:, :, sl] - ds["u_oracle"].values[:, :, sl], axis=-1)
    np.testing.assert_allclose(ds["M_orc"].values[:, :, sl], M, rtol=1e-14, atol=0)
    x, u = ds["x"].values[:, :, sl], ds["u"].values[:, :, sl]
    stage = np.einsum("...i,ij,...j->...", x, cost.Q, x) + np.einsum("...i,ij,...j->...", u, cost.R, u)
    J = np.cumsum(stage, axis=-1)
    np.testing.assert_allclose(ds["J_reg"].values[:, :, sl], J, rtol=1e-12, atol=0)
    np.testing.assert_allclose(ds["tr_Sigma"].values, np.trace(ds["Sigma"].values, axis1=-2, axis2=-1), rtol=1e-14)
    # the oracle-applied run applies the oracle input
    assert np.all(ds["M_orc"].sel({"method": "oracle"}).values[:, sl] == 0.0)
    # per-step quantities are NaN at t = T
    assert np.all(np.isnan(ds["S"].values[:, :, T])) and np.all(ds["qp_path_dual"].values[:, :, T] == -1)


def test_noise_is_shared_across_methods(run):
    cfg, ds = run
    system, _ = _models(cfg)
    x, u = ds["x"].values, ds["u"].values
    w = x[:, :, 1:] - x[:, :, :-1] @ system.A.T - u[:, :, :-1] @ system.B.T
    for mi in range(ds.sizes["method"]):
        # propagation arithmetic only: 1e-13 absolute on states of order 1
        np.testing.assert_allclose(w[mi], ds["w"].values[:, :STEPS], rtol=0, atol=1e-13)
    # and it is the documented stream
    rng = np.random.default_rng(np.random.SeedSequence(cfg.study.seed, spawn_key=(0, 1)))
    np.testing.assert_array_equal(ds["w"].values[1, :STEPS], np.sqrt(system.sigma_w2) * rng.standard_normal((STEPS, 2)))


def test_post_learning_uses_frozen_final_models(run):
    cfg, ds = run
    system, cost = _models(cfg)
    assert list(ds["model"].values) == ["dual", "ce", "oracle", "true"]
    ce = dm.CEPolicy(cost)
    for mi, mdl in enumerate(ds["model"].values):
        theta = system.theta if mdl == "true" else ds["theta_hat"].sel({"method": mdl}).values[:, STEPS]
        Theta = dm.mat(theta, 2)
        x = ds["post_x"].values[mi, :, 0]
        for t in range(3):
            u = ce.solve_model(x, Theta[..., :2], Theta[..., 2:]).u
            np.testing.assert_allclose(ds["post_u"].values[mi, :, t], u, rtol=0, atol=1e-12)
            x = ds["post_x"].values[mi, :, t + 1]
    # the post-learning noise is shared by all models of an episode and differs from the learning noise
    px, pu = ds["post_x"].values, ds["post_u"].values
    w = px[:, :, 1:] - px[:, :, :-1] @ system.A.T - pu[:, :, :-1] @ system.B.T
    np.testing.assert_allclose(w - w[:1], 0.0, atol=1e-13)
    assert not np.allclose(w[0], ds["w"].values[:, :STEPS])


def test_same_seed_same_numbers_and_prefix_episodes():
    cfg20 = paper_config().replace(steps=25, episodes=20)
    cfg5 = paper_config().replace(steps=25, episodes=5)
    a = run_study(cfg20)
    b = run_study(cfg20)
    c = run_study(cfg5)
    for name in ("x", "u", "theta_hat", "Sigma", "S", "G", "post_J_reg"):
        np.testing.assert_array_equal(a[name].values, b[name].values)
        np.testing.assert_array_equal(a[name].isel(episode=slice(0, 5)).values, c[name].values)
    d = run_study(paper_config().replace(steps=25, episodes=5, seed=1))
    assert not np.array_equal(d["x"].values, c["x"].values)


def test_three_state_two_input_system_and_prior():
    cfg = three_state_two_input_config(steps=15, episodes=2, alpha=1e-3)
    ds = run_study(cfg)
    assert ds["x"].shape == (3, 2, 16, 3) and ds["u"].shape == (3, 2, 16, 2)
    assert ds["Sigma"].shape[-1] == 15
    u = ds["u"].values[:, :, :15]
    assert np.all(u >= np.array([-1, -2]) - 1e-12) and np.all(u <= np.array([1, 2]) + 1e-12)
    assert np.nanmax(ds["kkt_max"].values) <= 1e-10
    # the posterior contracts
    assert np.all(ds["tr_Sigma"].values[:, :, -1] < ds["tr_Sigma"].values[:, :, 0])


def test_alpha_zero_gives_no_separation_gap():
    ds = run_study(paper_config().replace(steps=15, episodes=2, alpha=0.0))
    assert np.all(ds["S"].values[:, :, :15] == 0.0)
    np.testing.assert_array_equal(ds["x"].sel({"method": "dual"}).values, ds["x"].sel({"method": "ce"}).values)


def test_methods_subset_and_no_post_learning():
    cfg = StudyConfig.from_dict({"study": {"steps": 8, "episodes": 2, "methods": ["ce"], "post_learning": False}})
    ds = run_study(cfg)
    assert list(ds["method"].values) == ["ce"] and "post_x" not in ds


def test_run_study_rejects_non_config():
    with pytest.raises(dm.InvalidTypeError, match="config: expected a StudyConfig"):
        run_study({"study": {}})  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------------------------
# refused before any work: threads, a full form too large for memory


@pytest.mark.parametrize("threads", [0, -2])
def test_run_study_refuses_threads_below_one(threads):
    from dualmpc.exceptions import OutOfRangeError

    cfg = paper_config().replace(episodes=1, steps=2)
    with pytest.raises(OutOfRangeError, match=rf"^threads: expected an integer >= 1, found {threads}$"):
        run_study(cfg, threads=threads)


def test_a_full_form_far_too_large_for_memory_is_refused_before_it_runs():
    from dualmpc.exceptions import OutOfRangeError
    from dualmpc.study.run import full_form_bytes

    cfg = paper_config().replace(episodes=10**9)
    assert full_form_bytes(cfg) > 10**14  # about 170 TB: more than any machine this runs on
    with pytest.raises(OutOfRangeError) as info:
        run_study(cfg)
    msg = str(info.value)
    assert msg.startswith("study.episodes: expected a full-form study that fits in memory, found about ")
    assert "dualmpc paper --summary" in msg


# ----------------------------------------------------------------------------------------------------------------------
# what the results file cannot store fails before the first step


def test_a_seed_beyond_64_bits_is_refused_before_the_study_runs():
    from dualmpc.exceptions import OutOfRangeError

    with pytest.raises(OutOfRangeError) as info:
        run_study(paper_config().replace(seed=2**70, episodes=1, steps=2))
    assert str(info.value) == f"study.seed: expected an integer <= {2**63 - 1}, found {2**70}"
    assert run_study(paper_config().replace(seed=2**63 - 1, episodes=1, steps=2)).attrs["seed"] == 2**63 - 1


def test_attributes_the_results_file_cannot_hold_are_named_by_the_dry_write():
    from dualmpc.exceptions import ConfigError
    from dualmpc.results.io import check_attrs_writable

    check_attrs_writable({"seed": 2**63, "command": "dualmpc paper", "theta_star": [1.0, 2.0]})
    with pytest.raises(ConfigError, match=r"^study\.seed: expected a value a netCDF attribute can hold"):
        check_attrs_writable({"title": "ok", "seed": 2**70}, names={"seed": "study.seed"})
    with pytest.raises(
        ConfigError, match=r"^command: expected a value a netCDF attribute can hold .* found 'a\\udcff'"
    ):
        check_attrs_writable({"command": "a\udcff"})
