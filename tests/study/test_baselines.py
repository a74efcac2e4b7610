"""The baselines beyond the paper as applied methods: studies, backends, seeds, report, figures, CLI, sweeps."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from dualmpc.analysis.report import BASELINES, compare_methods, render_markdown
from dualmpc.exceptions import OutOfRangeError
from dualmpc.model.belief import mat
from dualmpc.model.systems import SYSTEMS
from dualmpc.policies.exploration import ExcitedCEPolicy, ThompsonPolicy
from dualmpc.policies.horizon import SQP_CONVERGED, HorizonDualPolicy, horizon_objective
from dualmpc.policies.mpc import DualPolicy
from dualmpc.study.config import StudyConfig, load_config, paper_config, preset_config
from dualmpc.study.methods import GENERAL_METHODS as ALL_METHODS
from dualmpc.study.methods import PAPER_METHODS
from dualmpc.study.noise import method_draws
from dualmpc.study.run import run_study

SHORT = {"steps": 12, "episodes": 3}
EXTRA = [m for m in ALL_METHODS if m not in PAPER_METHODS]


def _cfg(methods=ALL_METHODS, **kw) -> StudyConfig:
    return paper_config().replace(methods=list(methods), **{**SHORT, **kw})


@pytest.fixture(scope="module")
def ds_all() -> xr.Dataset:
    return run_study(_cfg(), backend="numpy")


@pytest.mark.parametrize("system", sorted(SYSTEMS))
def test_every_method_runs_on_every_system(system):
    cfg = preset_config(system).replace(methods=list(ALL_METHODS), steps=6, episodes=2)
    ds = run_study(cfg, backend="numpy")
    compiled = run_study(cfg, backend="numba")  # every method but dual_horizon compiled
    for name in ("u", "x", "S", "G", "M_orc", "theta_hat"):
        np.testing.assert_allclose(compiled[name].values, ds[name].values, rtol=1e-8, atol=1e-10, err_msg=name)
    cost = cfg.cost.build()
    assert [str(m) for m in ds["method"].values] == list(ALL_METHODS)
    u = ds["u"].isel(time=slice(0, -1)).values
    assert np.all(np.isfinite(u))
    assert np.all(u >= cost.u_min - 1e-12) and np.all(u <= cost.u_max + 1e-12)
    for name in ("S", "G", "M_orc", "J_reg", "E_par", "tr_Sigma"):
        assert np.all(np.isfinite(ds[name].isel(time=slice(0, -1)).values)), name
    st = ds["sqp_status"].sel({"method": "dual_horizon"}).isel(time=slice(0, -1)).values
    assert np.all(st == SQP_CONVERGED)
    other = ds["sqp_status"].sel({"method": [m for m in ALL_METHODS if m != "dual_horizon"]}).values
    assert np.all(other == -1)
    report = render_markdown(ds)
    for mth in ALL_METHODS:
        assert f"| {mth} |" in report


def test_adding_methods_changes_no_other_methods_numbers():
    few = run_study(_cfg(["dual", "ce"]), backend="numpy")
    many = run_study(_cfg(["thompson", "dual", "ce_excite", "ce", "dual_horizon"]), backend="numpy")
    for mth in ("dual", "ce"):
        for name in ("u", "x", "S", "G", "theta_hat", "Sigma", "post_J_reg"):
            sel = "model" if name.startswith("post") else "method"
            a, b = few[name].sel({sel: mth}).values, many[name].sel({sel: mth}).values
            np.testing.assert_array_equal(a, b, err_msg=f"{name} of {mth}")


def test_episodes_have_the_same_numbers_whatever_the_number_of_episodes():
    a = run_study(_cfg(EXTRA, episodes=2), backend="numpy")
    b = run_study(_cfg(EXTRA, episodes=4), backend="numpy")
    for name in ("u", "x", "theta_hat"):
        # the numpy path batches over episodes: rounding may differ in the last bits (README, Backends)
        np.testing.assert_allclose(a[name].values, b[name].isel(episode=slice(0, 2)).values, rtol=1e-12, atol=1e-13)
    c = run_study(_cfg(EXTRA, episodes=4), backend="numpy", episode_range=(2, 4))
    np.testing.assert_allclose(c["u"].values, b["u"].isel(episode=slice(2, 4)).values, rtol=1e-12, atol=1e-13)


def test_draw_streams_are_per_episode_and_seeded():
    d = method_draws(5, [0, 3], 4, 1, 6, ["ce_excite", "thompson"])
    e = method_draws(5, [3], 4, 1, 6, ["ce_excite", "thompson"])
    np.testing.assert_array_equal(d["excite"][1], e["excite"][0])
    np.testing.assert_array_equal(d["thompson"][1], e["thompson"][0])
    assert not np.array_equal(d["excite"][0], d["excite"][1])
    assert set(method_draws(5, [0], 4, 1, 6, ["dual", "ce"])) == set()


def test_compiled_and_numpy_paths_agree_with_methods_in_any_order():
    cfg = _cfg(["thompson", "dual", "ce_excite", "oracle", "dual_horizon"])
    a = run_study(cfg, backend="numpy")
    b = run_study(cfg, backend="numba")
    assert list(b["method"].values) == list(cfg.study.methods)
    for name in ("u", "x", "S", "G", "M_orc", "theta_hat", "Sigma", "J_reg", "post_J_reg"):
        np.testing.assert_allclose(b[name].values, a[name].values, rtol=1e-9, atol=1e-11, err_msg=name)
    np.testing.assert_array_equal(b["sqp_status"].values, a["sqp_status"].values)


def test_applied_inputs_are_recomputed_from_the_logged_beliefs(ds_all):
    cfg = _cfg()
    cost = cfg.cost.build()
    s2 = cfg.system.sigma_w2
    T, E = SHORT["steps"], SHORT["episodes"]
    draws = method_draws(cfg.study.seed, np.arange(E), T, 1, 6, ALL_METHODS)

    def logged(mth: str, name: str) -> np.ndarray:
        return ds_all[name].sel({"method": mth}).isel(time=slice(0, T)).values

    # ce_excite: CE shadow input plus the episode's excitation, clipped
    exc = ExcitedCEPolicy(cost, variance=cfg.study.excitation_var)
    u_exp = exc.excite(logged("ce_excite", "u_ce"), draws["excite"], np.arange(T)[None, :])
    np.testing.assert_array_equal(logged("ce_excite", "u"), u_exp)
    # thompson: CE MPC with the logged posterior sampled with the episode's draws
    th, Sg, x = logged("thompson", "theta_hat"), logged("thompson", "Sigma"), logged("thompson", "x")
    r = ThompsonPolicy(cost).solve_sample(x, th, Sg, draws["thompson"])
    np.testing.assert_allclose(logged("thompson", "u"), r.u, atol=1e-10)
    # dual_horizon: the SQP at the logged belief; never worse in J than the fixed-covariance dual plan
    th, Sg, x = logged("dual_horizon", "theta_hat"), logged("dual_horizon", "Sigma"), logged("dual_horizon", "x")
    Th = mat(th, 2)
    A, B = Th[..., :2], Th[..., 2:]
    hz = HorizonDualPolicy(cost, alpha=cfg.study.alpha, sigma_w2=s2).solve_model(x, A, B, Sg)
    np.testing.assert_allclose(logged("dual_horizon", "u"), hz.u, atol=1e-9)
    U_dual = DualPolicy(cost, alpha=cfg.study.alpha, sigma_w2=s2).solve_model(x, A, B, Sg).U
    J_dual = horizon_objective(A, B, x, Sg, U_dual, cost, alpha=cfg.study.alpha, sigma_w2=s2, grad=False)[0]
    assert np.all(hz.J <= J_dual + 1e-12 * np.abs(J_dual))
    np.testing.assert_array_equal(logged("dual_horizon", "sqp_iterations"), hz.iterations)
    assert np.all(logged("dual_horizon", "sqp_residual") <= cfg.study.horizon_tol)


def test_shadow_metrics_of_a_baseline_are_those_of_its_own_belief(ds_all):
    d = ds_all.sel({"method": "thompson"}).isel(time=slice(0, -1))
    np.testing.assert_allclose(d["S"].values, np.linalg.norm(d["u_dual"] - d["u_ce"], axis=-1), rtol=1e-12)
    np.testing.assert_allclose(d["M_orc"].values, np.linalg.norm(d["u"] - d["u_oracle"], axis=-1), rtol=1e-12)


def test_report_compares_every_baseline_with_dual_and_ce(ds_all):
    rows = compare_methods(ds_all)
    pairs = {(r.method, r.against) for r in rows}
    assert pairs == {(b, ref) for b in BASELINES for ref in ("dual", "ce")}
    one = next(
        r for r in rows if r.method == "dual_horizon" and r.against == "dual" and r.statistic.startswith("J_reg")
    )
    d = (ds_all["ep_J_final"].sel({"method": "dual_horizon"}) - ds_all["ep_J_final"].sel({"method": "dual"})).values
    assert one.mean == pytest.approx(float(d.mean()), rel=1e-12)
    assert one.lower == int((d < 0).sum()) and one.episodes == d.size
    text = render_markdown(ds_all)
    assert "## Baselines beyond the paper" in text and "dual_horizon SQP" in text


def test_summary_form_with_the_baselines_gives_the_same_report_statistics(ds_all):
    summ = run_study(_cfg(), backend="numpy", summary=True, chunk_episodes=2)
    for name in ("ep_J_final", "ep_E_par_T", "ep_sqp_iter_mean", "ep_sqp_residual_max"):
        np.testing.assert_allclose(summ[name].values, ds_all[name].values, rtol=1e-12, equal_nan=True)
    a = [r.as_dict() for r in compare_methods(summ)]
    b = [r.as_dict() for r in compare_methods(ds_all)]
    assert [r["verdict"] for r in a] == [r["verdict"] for r in b]


def test_figures_show_every_method(ds_all):
    import matplotlib

    matplotlib.use("Agg")
    from dualmpc.plots.paper import fig_mc, fig_sep_time

    for fn in (fig_mc, fig_sep_time):
        fig = fn(ds_all)
        texts = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
        for label in ("CE + excitation", "Thompson-sampling MPC", r"dual MPC, $\Sigma$ propagated"):
            assert any(label in t for t in texts), (fn.__name__, label, texts)
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_config_keys_validate_and_round_trip(tmp_path):
    cfg = _cfg(excitation_var=0.5, excitation_decay=0.5, horizon_max_iter=20, horizon_tol=1e-9)
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    assert load_config(path) == cfg
    with pytest.raises(OutOfRangeError, match=r"study.methods.*dual_horizon"):
        paper_config().replace(methods=["dual", "bandit"])
    with pytest.raises(OutOfRangeError, match=r"study.nonconvex.*dual_horizon"):
        paper_config().replace(methods=["dual_horizon"], nonconvex="clip")
    with pytest.raises(OutOfRangeError, match=r"study.excitation_var"):
        paper_config().replace(excitation_var=-1.0)
    with pytest.raises(OutOfRangeError, match=r"study.horizon_max_iter"):
        paper_config().replace(horizon_max_iter=0)
    with pytest.raises(OutOfRangeError, match=r"study.horizon_tol"):
        paper_config().replace(horizon_tol=0.0)


def test_excitation_variance_changes_only_ce_excite():
    a = run_study(_cfg(["ce", "ce_excite"], excitation_var=0.01), backend="numpy")
    b = run_study(_cfg(["ce", "ce_excite"], excitation_var=1.0), backend="numpy")
    np.testing.assert_array_equal(a["u"].sel({"method": "ce"}).values, b["u"].sel({"method": "ce"}).values)
    d_a = np.abs(a["u"] - a["u_ce"]).sel({"method": "ce_excite"}).isel(time=slice(0, -1)).values
    d_b = np.abs(b["u"] - b["u_ce"]).sel({"method": "ce_excite"}).isel(time=slice(0, -1)).values
    assert d_b.mean() > 5 * d_a.mean()  # excitation std 1 against 0.1


def test_cli_methods_flag(tmp_path, capsys):
    from dualmpc.cli import main

    out = tmp_path / "run"
    rc = main(["paper", "--methods", "all", "--episodes", "2", "--steps", "5", "--no-figures", "--out", str(out)])
    assert rc == 0
    ds = xr.open_dataset(out / "results.nc", engine="h5netcdf")
    assert [str(m) for m in ds["method"].values] == list(ALL_METHODS)
    ds.close()
    printed = capsys.readouterr().out
    assert "dual_horizon - dual" in printed
    assert main(["paper", "--methods", "dual,bandit", "--out", str(tmp_path / "bad")]) == 2
    assert "study.methods" in capsys.readouterr().err
    assert not (tmp_path / "bad" / "results.nc").exists()


def test_sweep_over_the_excitation_variance(tmp_path):
    from dualmpc.sweep import SweepConfig, run_sweep

    base = _cfg(["ce", "ce_excite"], episodes=2, steps=6)
    sweep = SweepConfig.create(base, grid={"study.excitation_var": [0.0, 1.0]}, chunk_episodes=2)
    ds = run_sweep(sweep, out=tmp_path, scheduler="serial")
    assert "ce_excite" in [str(m) for m in ds["method"].values]
    j = ds["ep_J_final"].sel({"method": "ce_excite"})
    j_ce = ds["ep_J_final"].sel({"method": "ce"})
    # variance 0: ce_excite is CE (sweeps run ce compiled and ce_excite on numpy: equal to rounding);
    # variance 1: it is not
    np.testing.assert_allclose(j.isel(excitation_var=0).values, j_ce.isel(excitation_var=0).values, rtol=1e-12)
    gap = np.abs(j.isel(excitation_var=1).values - j_ce.isel(excitation_var=1).values)
    assert np.all(gap > 1e-3 * np.abs(j_ce.isel(excitation_var=1).values))
