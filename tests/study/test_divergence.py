"""Diverging episodes (decision D-DIVERGENCE): stopped, flagged, left out; the other episodes untouched."""

from __future__ import annotations

import numpy as np
import pytest

from dualmpc._codes import DIVERGED_NOT_RUN
from dualmpc.analysis.report import divergence_counts, evaluate_claims, render_markdown
from dualmpc.cli import main
from dualmpc.exceptions import OutOfRangeError, UncertifiedSolutionError
from dualmpc.study.config import CostConfig, RunConfig, StudyConfig, SystemConfig, load_config, paper_config
from dualmpc.study.post_learning import simulate_post_learning
from dualmpc.study.run import run_study

INF = float("inf")
BOUND = 0.5
"""A bound inside the paper's states: some episodes of every method cross it, others do not (T = 40, E = 8)."""

# what is kept up to and including the step of divergence, and what is per step (blanked from it on)
STATE_VARS = ("x", "tr_Sigma", "theta_hat", "Sigma")
STEP_FLOAT_VARS = ("u", "u_ce", "u_dual", "u_dual_eps", "u_oracle", "S", "G", "M_orc", "stage_cost", "J_reg")
STEP_INT_VARS = ("qp_path_dual", "qp_path_dual_eps")


def _unstable(steps: int = 300, **study: object) -> StudyConfig:
    """An open-loop unstable system that inputs within +-0.1 cannot hold: every episode diverges."""
    return StudyConfig(
        system=SystemConfig(name="custom", A=[[1.3, 0.1], [0.0, 1.1]], B=[[0.0], [0.1]]),
        cost=CostConfig(u_min=[-0.1], u_max=[0.1]),
        study=RunConfig(steps=steps, episodes=4, **study),  # type: ignore[arg-type]
    )


@pytest.fixture(scope="module")
def pair() -> dict[str, object]:
    """The paper's study (T = 40, E = 8) with and without the tight bound, on both backends."""
    base = paper_config().replace(steps=40, episodes=8)
    out: dict[str, object] = {}
    for backend in ("numpy", "numba"):
        out[backend] = run_study(base.replace(divergence_bound=BOUND), backend=backend)
        out[backend + "_free"] = run_study(base.replace(divergence_bound=INF), backend=backend)
    return out


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_stopped_episodes_keep_their_past_and_blank_their_future(pair, backend):
    ds, free = pair[backend], pair[backend + "_free"]
    div = ds["diverged_step"].values
    assert div.dtype == np.int32 and (free["diverged_step"].values == -1).all()
    # a mix: some episodes of every method stop, others do not
    assert 0 < (div >= 0).sum() < div.size and (div[1] >= 0).any() and (div[1] < 0).any()
    xmax = np.abs(free["x"].values).max(axis=-1)  # (M, E, T + 1)
    for i, e in np.ndindex(div.shape):
        t = div[i, e]
        crossed = np.flatnonzero(xmax[i, e] > BOUND)
        assert t == (crossed[0] if crossed.size else -1), (i, e)
        keep_state = slice(None) if t < 0 else slice(0, t + 1)
        keep_step = slice(None) if t < 0 else slice(0, t)
        for name in STATE_VARS:
            a, b = ds[name].values[i, e], free[name].values[i, e]
            assert np.array_equal(a[keep_state], b[keep_state], equal_nan=True), name  # bit for bit
            if t >= 0:
                assert np.isnan(a[t + 1 :]).all(), name
        for name in STEP_FLOAT_VARS:
            a, b = ds[name].values[i, e], free[name].values[i, e]
            assert np.array_equal(a[keep_step], b[keep_step], equal_nan=True), name
            if t >= 0:
                assert np.isnan(a[t:]).all(), name
        for name in STEP_INT_VARS:
            a, b = ds[name].values[i, e], free[name].values[i, e]
            assert np.array_equal(a[keep_step], b[keep_step]), name
            if t >= 0:
                assert (a[t:] == -1).all(), name
        # the per-episode statistics: NaN for a stopped episode, those of the free run otherwise
        for name in ("ep_J_final", "ep_E_par_T", "ep_trSigma_T", "ep_M_orc_mean"):
            a, b = float(ds[name].values[i, e]), float(free[name].values[i, e])
            assert np.isnan(a) if t >= 0 else a == b, name


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_post_learning_of_stopped_models_is_not_run_and_its_own_divergence_is_flagged(pair, backend):
    ds, free = pair[backend], pair[backend + "_free"]
    div, pdiv = ds["diverged_step"].values, ds["post_diverged_step"].values
    K = pdiv.shape[0]
    assert ((pdiv[: K - 1] == DIVERGED_NOT_RUN) == (div >= 0)).all()  # every learned model of a stopped episode
    assert np.isnan(ds["post_x"].values[: K - 1][div >= 0]).all()
    assert (pdiv >= 0).any(), "a post-learning episode that crosses the bound by itself"
    pxmax = np.abs(free["post_x"].values).max(axis=-1)
    for k, e in np.ndindex(pdiv.shape):
        t = pdiv[k, e]
        if t == DIVERGED_NOT_RUN:
            continue
        crossed = np.flatnonzero(pxmax[k, e] > BOUND)
        assert t == (crossed[0] if crossed.size else -1)
        keep = slice(None) if t < 0 else slice(0, t + 1)
        assert np.array_equal(ds["post_x"].values[k, e][keep], free["post_x"].values[k, e][keep])
        if t >= 0:
            assert np.isnan(ds["post_stage_cost"].values[k, e][t:]).all()
            assert np.isnan(ds["ep_post_J_final"].values[k, e])


def test_both_backends_stop_at_the_same_steps(pair):
    a, b = pair["numpy"], pair["numba"]
    for name in ("diverged_step", "post_diverged_step"):
        assert np.array_equal(a[name].values, b[name].values), name
    for name in (*STATE_VARS, *STEP_FLOAT_VARS, "post_x", "post_J_reg"):
        x, y = a[name].values, b[name].values
        assert np.array_equal(np.isnan(x), np.isnan(y)), name
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12, equal_nan=True, err_msg=name)


def test_summary_form_counts_only_the_episodes_still_running(pair):
    full = pair["numpy"]
    cfg = paper_config().replace(steps=40, episodes=8, divergence_bound=BOUND)
    summ = run_study(cfg, backend="numpy", summary=True, chunk_episodes=3)
    assert np.array_equal(summ["diverged_step"].values, full["diverged_step"].values)
    assert np.array_equal(summ["post_diverged_step"].values, full["post_diverged_step"].values)
    # the mean over episodes at each time is over those that have not stopped (NaN-free means of the full form)
    want = full["J_reg"].mean("episode", skipna=True).values
    got = summ["J_reg"].sel(stat="mean").values
    np.testing.assert_allclose(got, want, rtol=1e-12, equal_nan=True)
    assert summ.attrs["divergence_bound"] == BOUND


def test_report_lists_stopped_episodes_and_leaves_them_out(pair):
    ds = pair["numpy"]
    div = ds["diverged_step"].values
    counts = divergence_counts(ds)
    methods = [str(m) for m in ds["method"].values]
    assert counts["diverged"] == {m: int((div[i] >= 0).sum()) for i, m in enumerate(methods)}
    assert counts["first_diverged"]["ce"] == int(div[1][div[1] >= 0].min())
    text = render_markdown(ds)
    assert "## Diverged episodes" in text and f"ce: {counts['diverged']['ce']} of 8" in text
    assert "max |x_t[i]| > 0.5" in text
    # a claim comparing dual with CE is paired over the episodes where neither stopped (here only dual ones stop)
    mixed = run_study(paper_config().replace(steps=40, episodes=8, divergence_bound=2.1), backend="numpy")
    d = mixed["diverged_step"].values
    both = int(((d[0] < 0) & (d[1] < 0)).sum())
    assert 0 < both < 8
    claim = next(c for c in evaluate_claims(mixed) if c.key == "dual_lower_J")
    assert claim.episodes == both
    # and a study in which nothing diverged says so
    assert "episodes stopped as diverged (max |x_t[i]| > 1e+06 or not finite; D-DIVERGENCE): none" in render_markdown(
        run_study(paper_config().replace(steps=10, episodes=2), backend="numpy")
    )


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_an_unstable_system_finishes_with_every_episode_flagged(backend):
    ds = run_study(_unstable(), backend=backend)
    div = ds["diverged_step"].values
    assert (div > 0).all()
    x = ds["x"].values
    for i, e in np.ndindex(div.shape):
        t = div[i, e]
        assert np.abs(x[i, e, t]).max() > 1e6 >= np.abs(x[i, e, t - 1]).max()
    assert (ds["post_diverged_step"].values[:-1] == DIVERGED_NOT_RUN).all()
    assert (ds["post_diverged_step"].values[-1] > 0).all()  # the true model cannot hold it either


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_without_a_bound_the_breakdown_names_the_state_and_the_key(backend):
    with pytest.raises(UncertifiedSolutionError, match=r"max \|x_t\[i\]\| = .*study\.divergence_bound stops them"):
        run_study(_unstable(steps=3000, divergence_bound=INF), backend=backend)


def test_x0_beyond_the_bound_is_refused_naming_it(tmp_path, capsys):
    with pytest.raises(OutOfRangeError, match=r"study\.x0: expected a state within study\.divergence_bound = 1e\+06"):
        paper_config().replace(x0=[1e9, 0.0])
    with pytest.raises(OutOfRangeError, match=r"study\.divergence_bound: expected a value > 0"):
        paper_config().replace(divergence_bound=0.0)
    with pytest.raises(OutOfRangeError, match=r"study\.divergence_bound: expected a finite number"):
        paper_config().replace(divergence_bound=float("nan"))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[study]\nx0 = [1e12, 0.0]\n")
    assert main(["paper", "--config", str(cfg), "--out", str(tmp_path / "o"), "--no-figures"]) == 2
    assert "study.x0" in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.nc").exists()
    # inf is a valid bound in TOML, and round-trips
    cfg.write_text("[study]\ndivergence_bound = inf\n")
    loaded = load_config(cfg)
    assert loaded.study.divergence_bound == INF
    assert load_config_text(tmp_path, loaded.to_toml()).study.divergence_bound == INF


def load_config_text(tmp_path, text: str) -> StudyConfig:
    p = tmp_path / "again.toml"
    p.write_text(text)
    return load_config(p)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_simulate_post_learning_flags_models_that_are_not_finite(backend):
    cfg = _unstable(steps=60)
    system, cost = cfg.system.build(), cfg.cost.build()
    A = np.broadcast_to(system.A, (2, 3, 2, 2)).copy()
    B = np.broadcast_to(system.B, (2, 3, 2, 1)).copy()
    A[0, 1, 0, 0] = np.nan
    noise = np.random.default_rng(0).standard_normal((3, 60, 2)) * 0.02
    out = simulate_post_learning(
        system, cost, A, B, np.array([0.4, 0.1]), noise, backend=backend, divergence_bound=10.0
    )
    div = out["diverged_step"]
    assert div[0, 1] == DIVERGED_NOT_RUN and np.isnan(out["x"][0, 1]).all() and np.isnan(out["u"][0, 1]).all()
    others = np.ones(div.shape, dtype=bool)
    others[0, 1] = False
    assert (div[others] > 0).all()
    for k, e in zip(*np.nonzero(others), strict=True):
        t = div[k, e]
        assert np.abs(out["x"][k, e, t]).max() > 10.0 and np.isnan(out["x"][k, e, t + 1 :]).all()
        assert np.isfinite(out["stage_cost"][k, e, :t]).all() and np.isnan(out["stage_cost"][k, e, t:]).all()


def test_the_command_finishes_an_unstable_study_and_says_what_it_stopped(tmp_path, capsys):
    import xarray as xr

    cfg = tmp_path / "unstable.toml"
    cfg.write_text(
        '[system]\nname = "custom"\nA = [[1.3, 0.1], [0.0, 1.1]]\nB = [[0.0], [0.1]]\n'
        "[cost]\nu_min = [-0.1]\nu_max = [0.1]\n[study]\nsteps = 120\nepisodes = 3\n"
    )
    out = tmp_path / "o"
    assert main(["paper", "--config", str(cfg), "--out", str(out), "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "9 learning episode(s) (dual 3, ce 3, oracle 3) and 3 post-learning episode(s) stopped as diverged" in err
    with xr.open_dataset(out / "results.nc", engine="h5netcdf") as ds:
        assert (ds["diverged_step"].values > 0).all() and ds.attrs["divergence_bound"] == 1e6
    report = (out / "report.md").read_text()
    assert "dual: 3 of 3 (earliest t = " in report and "not run because the learning episode diverged: 9" in report
    assert main(["report", str(out / "results.nc")]) == 0  # and the file reads back
