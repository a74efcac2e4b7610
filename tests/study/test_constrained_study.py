"""Studies with a ``[constraints]`` section: config, closed loop, safety records, report, figures, CLI (D-SAFETY)."""

from __future__ import annotations

import dataclasses
import tomllib
import warnings

import numpy as np
import pytest
import xarray as xr

import dualmpc as dm
from dualmpc.analysis.report import compare_safety, render_markdown, safety_table
from dualmpc.analysis.stats import cvar, wilson_interval
from dualmpc.cli import main
from dualmpc.exceptions import ConfigError, InfeasibleError, OutOfRangeError
from dualmpc.model.belief import mat
from dualmpc.policies.constraints import MPCConstraints
from dualmpc.study.closed_loop import simulate_learning
from dualmpc.study.config import ConstraintsConfig, StudyConfig, paper_config, preset_config
from dualmpc.study.run import _setup, run_study
from tests.policies.test_constraints import _daqp, _rows_from_simulation, _simulated_cost

SHORT = {"steps": 8, "episodes": 2}
ALL = ["dual", "ce", "oracle", "ce_excite", "thompson"]
SAFETY_VARS = ("violation", "slack_max", "fallback", "ep_violation_steps", "ep_violation_max", "ep_failure")


def _with(cfg: StudyConfig, **cons) -> StudyConfig:
    out = dataclasses.replace(cfg, constraints=ConstraintsConfig(**cons))
    out.validate()
    return out


# ----------------------------------------------------------------------------------------------------------------------
# config


def test_constraints_section_round_trips_and_is_optional():
    cfg = preset_config("paper_constrained")
    assert cfg.constraints is not None and cfg.constraints.soft == ["x"]
    assert cfg.constraints.x_min == [-1.0, -1.5] and cfg.constraints.x_max == [1.0, 1.5]
    assert StudyConfig.from_dict(tomllib.loads(cfg.to_toml())) == cfg
    hard = preset_config("paper_constrained_hard")
    assert hard.constraints.soft == [] and hard.constraints.fallback == "soft"
    assert StudyConfig.from_dict(tomllib.loads(hard.to_toml())) == hard
    full = _with(paper_config(), x_min=[-np.inf, -2.0], x_max=[1.0, np.inf], C=[[1.0, 0.5]], D=[[0.1]], d=[2.0],
                 C_N=[[1.0, 0.0]], d_N=[1.0], du_min=[-3.0], du_max=[3.0], soft=["x", "stage"], tighten="sigma",
                 kappa=1.0, u_init=[0.5])  # fmt: skip
    assert StudyConfig.from_dict(tomllib.loads(full.to_toml())) == full
    # absent: None, and no [constraints] in the TOML (the paper's file is unchanged)
    assert paper_config().constraints is None and "[constraints]" not in paper_config().to_toml()
    assert StudyConfig.from_dict({}).constraints is None


def test_cli_config_prints_a_preset_that_round_trips(tmp_path, capsys):
    assert main(["config", "--system", "paper_constrained"]) == 0
    text = capsys.readouterr().out
    assert "[constraints]" in text
    assert StudyConfig.from_dict(tomllib.loads(text)) == preset_config("paper_constrained")


@pytest.mark.parametrize(
    ("cons", "err", "match"),
    [
        ({"x_min": [-1.0, -1.0, -1.0]}, dm.ShapeError, r"constraints\.x_min: expected 2 states"),
        (
            {"x_min": [1.0, 1.0], "x_max": [0.0, 2.0]},
            OutOfRangeError,
            r"constraints\.x_min, x_max: expected x_min <= x_max",
        ),
        ({"fallback": "maybe"}, OutOfRangeError, r"constraints\.fallback: expected 'soft' or 'raise'"),
        ({"tighten": "mu"}, OutOfRangeError, r"constraints\.tighten"),
        ({"kappa": -1.0}, OutOfRangeError, r"constraints\.kappa"),
        ({"soft": ["y"]}, OutOfRangeError, r"constraints\.soft: expected groups"),
        ({"du_min": [0.5]}, OutOfRangeError, r"constraints\.du_min: expected du_min <= 0"),
        ({"C": [[1.0, 0.0]]}, dm.ShapeError, r"constraints\.d: expected shape"),
        ({"u_init": [20.0]}, OutOfRangeError, r"constraints\.u_init: expected the input applied before step 0 inside"),
        ({"u_init": [0.0, 1.0]}, dm.ShapeError, r"constraints\.u_init"),
    ],
)
def test_bad_values_name_their_key(cons, err, match):
    with pytest.raises(err, match=match):
        _with(paper_config(), **cons)


def test_bad_toml_values_name_their_key():
    with pytest.raises(dm.InvalidTypeError, match=r"constraints\.x_min: expected a list of numbers"):
        StudyConfig.from_dict({"constraints": {"x_min": "low"}})
    with pytest.raises(dm.UnknownKeywordError, match=r"\[constraints\]: expected keys among"):
        StudyConfig.from_dict({"constraints": {"x_low": [1.0, 1.0]}})
    with pytest.raises(OutOfRangeError, match=r"constraints\.kappa: expected a finite number"):
        StudyConfig.from_dict({"constraints": {"kappa": float("inf")}})
    ok = StudyConfig.from_dict({"constraints": {"x_max": [float("inf"), 1.5]}})  # inf: no bound
    assert ok.constraints.x_max == [float("inf"), 1.5]


def test_refusals_name_their_keys():
    base = preset_config("paper_constrained")
    with pytest.raises(ConfigError, match=r"constraints, study\.methods: .* found \['dual_horizon'\]"):
        base.replace(methods=["dual", "dual_horizon"])
    gain = dataclasses.replace(preset_config("scalar_gain"), constraints=ConstraintsConfig(x_max=[5.0]))
    with pytest.raises(ConfigError, match=r"constraints, study\.methods: .* found .*'bayes_optimal'\]"):
        gain.validate()
    with pytest.raises(ConfigError, match=r"constraints, study\.sensitivity"):
        base.replace(sensitivity=True)
    short = base.replace(**SHORT)
    with pytest.raises(OutOfRangeError, match=r"backend, constraints: expected backend 'auto' or 'numpy'"):
        run_study(short, backend="numba")
    _, _, spec = _setup(short)
    noise = np.zeros((1, 2, 2))
    with pytest.raises(OutOfRangeError, match=r"backend, constraints"):
        simulate_learning(spec, noise, backend="numba")
    with pytest.raises(ConfigError, match=r"constraints, study\.methods"):
        simulate_learning(dataclasses.replace(spec, methods=("dual", "dual_horizon")), noise, backend="numpy")


# ----------------------------------------------------------------------------------------------------------------------
# the closed loop


def test_no_constraints_section_adds_nothing():
    ds = run_study(paper_config().replace(**SHORT), backend="numpy")
    for name in (*SAFETY_VARS, "ep_fallback_steps", "ep_slack_mean"):
        assert name not in ds
    assert "constraint" not in ds.coords
    assert "Safety of exploration" not in render_markdown(ds)


def test_constraints_that_never_bind_change_nothing():
    cfg = paper_config().replace(methods=ALL, **SHORT)
    big = 1e6
    cons = _with(cfg, x_min=[-big, -big], x_max=[big, big], C=[[1.0, 0.0]], D=[[0.0]], d=[big], du_min=[-big],
                 du_max=[big], soft=["x"])  # fmt: skip
    free = run_study(cfg, backend="numpy")
    con = run_study(cons, backend="auto")  # auto takes the numpy path with constraints
    assert con.attrs["backend"] == "numpy"
    for name in ("x", "u", "u_ce", "u_dual", "u_dual_eps", "u_oracle", "theta_hat", "S", "G", "M_orc", "J_reg",
                 "lambda_min_H", "lambda_min_H_eps"):  # fmt: skip
        np.testing.assert_allclose(con[name].values, free[name].values, rtol=0, atol=1e-9, err_msg=name)
    np.testing.assert_array_equal(con["qp_status_dual"].values, free["qp_status_dual"].values)
    assert np.all(con["violation"].values[np.isfinite(con["violation"].values)] == 0.0)
    assert np.all(con["slack_max"].isel(time=slice(0, -1)).values == 0.0)
    assert np.all(con["fallback"].isel(time=slice(0, -1)).values == 0)
    assert list(con["constraint"].values) == ["x_max[0]", "x_min[0]", "x_max[1]", "x_min[1]", "stage[0]"]
    # the presets' bounds |x1| <= 1, |x2| <= 1.5 bind: the unconstrained dual's velocity passes 2 in its first steps
    x_dual = free["x"].sel({"method": "dual"}).values
    assert np.max(x_dual[..., 1]) > 2.0 and np.max(np.abs(free["x"].sel({"method": "oracle"}).values)) < 1.0


@pytest.fixture(scope="module")
def soft_study() -> xr.Dataset:
    cfg = preset_config("paper_constrained").replace(methods=ALL, steps=10, episodes=2)
    cfg = dataclasses.replace(
        cfg, constraints=dataclasses.replace(cfg.constraints, C=[[1.0, 0.0]], D=[[0.05]], d=[0.9])
    )
    return run_study(cfg, backend="numpy")


def test_violations_recomputed_from_the_logged_trajectories(soft_study):
    ds = soft_study
    x = ds["x"].values  # (M, E, T+1, n)
    u = ds["u"].values[..., 0]  # (M, E, T+1), NaN at T
    lo, hi = (-1.0, -1.5), (1.0, 1.5)
    want = {}
    for i in range(2):
        want[f"x_max[{i}]"] = np.maximum(x[..., i] - hi[i], 0.0)
        want[f"x_min[{i}]"] = np.maximum(lo[i] - x[..., i], 0.0)
        for key in (f"x_max[{i}]", f"x_min[{i}]"):
            want[key][..., 0] = np.nan
    want["stage[0]"] = np.maximum(x[..., 0] + 0.05 * u - 0.9, 0.0)
    assert list(ds["constraint"].values) == list(want)
    for key, ref in want.items():
        got = ds["violation"].sel(constraint=key).values
        np.testing.assert_array_equal(got, ref, err_msg=key)
    per_time = np.nanmax(np.stack(list(want.values()), axis=-1), axis=-1)
    per_time = np.where(np.isnan(per_time), 0.0, per_time)
    np.testing.assert_array_equal(ds["ep_violation_steps"].values, np.sum(per_time > 0, axis=-1))
    np.testing.assert_array_equal(ds["ep_violation_max"].values, np.max(per_time, axis=-1))
    np.testing.assert_array_equal(ds["ep_failure"].values, (np.max(per_time, axis=-1) > 0).astype(float))
    # the unconstrained paper dual crosses these bounds; with soft bounds it still does (its information reward)
    assert ds["ep_failure"].sel({"method": "dual"}).values.sum() >= 1
    assert float(ds["ep_violation_max"].max()) > 0.01
    assert int(np.sum(ds["violation"].values > 0)) >= 2  # the test compares violated entries, not only zeros
    # the slacks: positive where the applied QP used them, never negative
    s = ds["slack_max"].isel(time=slice(0, -1)).values
    assert np.all(s >= 0.0) and np.any(s > 0.0)


def test_safety_table_and_comparisons(soft_study):
    rows = {r.method: r for r in safety_table(soft_study)}
    for mth, r in rows.items():
        fail = soft_study["ep_failure"].sel({"method": mth}).values
        assert r.failures == int(fail.sum()) and r.episodes == 2
        assert (r.failure_low, r.failure_high) == wilson_interval(r.failures, 2)
        assert r.cvar_violation == cvar(soft_study["ep_violation_max"].sel({"method": mth}).values, 0.9)
    cmps = compare_safety(soft_study)
    assert {c.against for c in cmps} == set(ALL) - {"dual"}
    assert {c.statistic for c in cmps} >= {"largest violation", "J_reg at t = T-1", "E_par at t = T"}
    text = render_markdown(soft_study)
    assert "## Safety of exploration" in text and "| dual | " in text


def test_cvar_is_the_rockafellar_uryasev_minimum():
    rng = np.random.default_rng(3)
    for K in (1, 7, 20, 33):
        x = rng.exponential(size=K)
        grid = np.concatenate([x, np.linspace(x.min() - 1, x.max() + 1, 2001)])
        ru = np.min(grid + np.mean(np.maximum(x[:, None] - grid, 0.0), axis=0) / 0.1)
        assert cvar(x, 0.9) == pytest.approx(ru, rel=1e-12, abs=1e-12)
    assert cvar(np.arange(20.0), 0.9) == pytest.approx(18.5)
    assert np.isnan(cvar([np.nan]))


def test_the_safety_records_follow_the_contract(soft_study):
    from dualmpc.results.schema import CONSTRAINED_ONLY, VARIABLES

    for name in CONSTRAINED_ONLY:
        assert soft_study[name].dims == VARIABLES[name].dims, name
        assert soft_study[name].attrs == VARIABLES[name].attrs(), name
    assert set(soft_study.data_vars) <= set(VARIABLES)
    assert soft_study["fallback"].dtype == np.int8


def test_an_infeasible_hard_constraint_falls_back_and_the_run_goes_on():
    # x2 must drop from 0.1 to 0.05 in one step, but the rate limits keep |u_0| <= 0.1 around u_init = 0
    cfg = _with(paper_config().replace(steps=6, episodes=2), x_max=[np.inf, 0.05], du_min=[-0.1], du_max=[0.1])
    ds = run_study(cfg, backend="numpy")
    fb = ds["fallback"].isel(time=slice(0, -1)).values
    assert np.all(fb[:, :, 0] == 1)  # every method's own QP at t = 0
    assert np.all((fb == 0) | (fb == 1))
    assert np.all(ds["ep_fallback_steps"].values >= 1)
    assert np.all(np.isfinite(ds["u"].isel(time=slice(0, -1)).values))
    du = np.diff(np.concatenate([np.zeros((3, 2, 1)), ds["u"].values[:, :, :-1, 0]], axis=-1), axis=-1)
    assert np.max(np.abs(du)) <= 0.1 + 1e-9  # the rate limits stay hard through the fallback
    assert np.all(ds["slack_max"].isel(time=0).values > 0)
    raising = _with(cfg, x_max=[np.inf, 0.05], du_min=[-0.1], du_max=[0.1], fallback="raise")
    with pytest.raises(InfeasibleError, match=r"constraints\.fallback"):
        run_study(raising, backend="numpy")


def test_shadow_ce_inputs_against_daqp_at_the_logged_beliefs():
    cons_kw = {"x_min": [-1.0, -0.6], "x_max": [1.0, 0.6], "C": [[1.0, 0.5]], "D": [[0.05]], "d": [0.8],
               "du_min": [-2.0], "du_max": [2.0], "u_init": [0.5]}  # fmt: skip
    cfg = _with(paper_config().replace(methods=["dual", "ce"], steps=12, episodes=2), **cons_kw)
    ds = run_study(cfg, backend="numpy")
    cons = MPCConstraints(**{k: np.asarray(v) for k, v in cons_kw.items() if k != "u_init"})
    cost = cfg.cost.build()
    worst, solved, binding, infeasible = 0.0, 0, 0, 0
    for mth in ("dual", "ce"):  # the CE shadow of the dual run uses the dual run's own u_prev
        d = ds.sel({"method": mth})
        for e in range(2):
            for t in range(12):
                Theta = mat(d["theta_hat"].values[e, t], 2)
                A, B = Theta[:, :2], Theta[:, 2:]
                x = d["x"].values[e, t]
                u_prev = np.array([0.5]) if t == 0 else d["u"].values[e, t - 1]
                H, f = _simulated_cost(A, B, x, cost.stage, cost.P, cost.N, 1)
                G, h = _rows_from_simulation(cons, A, B, x, u_prev, cost.N)
                U, flag = _daqp(H, f, cost.lb, cost.ub, G, h)
                if flag != 1:
                    infeasible += 1
                    continue
                solved += 1
                worst = max(worst, abs(float(U[0]) - float(d["u_ce"].values[e, t, 0])))
                binding += int(np.any(np.abs(G @ U - h) <= 1e-8))
    assert worst <= 1e-7, worst
    assert solved >= 30 and binding >= 5, (solved, binding, infeasible)


def test_ce_excite_stays_in_the_box_and_the_rate_limits():
    cfg = _with(preset_config("paper_constrained").replace(methods=["ce", "ce_excite"], **SHORT),
                x_min=[-1.0, -1.5], x_max=[1.0, 1.5], soft=["x"], du_min=[-0.3], du_max=[0.3])  # fmt: skip
    ds = run_study(cfg, backend="numpy")
    u = ds["u"].sel({"method": "ce_excite"}).values[:, :-1, 0]
    du = np.diff(np.concatenate([np.zeros((2, 1)), u], axis=-1), axis=-1)
    assert np.max(np.abs(du)) <= 0.3 + 1e-12
    assert np.max(np.abs(u)) <= 10.0


# ----------------------------------------------------------------------------------------------------------------------
# the command line


def test_cli_writes_the_safety_figures_and_section(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["paper", "--system", "paper_constrained", "--episodes", "2", "--steps", "10", "--out", str(out)])
    assert rc == 0
    for stem in ("fig_safety_states", "fig_violations"):
        assert (out / f"{stem}.png").is_file() and (out / f"{stem}.pdf").is_file()
    report = (out / "report.md").read_text()
    assert "## Safety of exploration" in report
    written = tomllib.loads((out / "config.toml").read_text())
    assert written["constraints"]["x_max"] == [1.0, 1.5]
    ds = dm.read_results(out / "results.nc")
    assert "violation" in ds and ds["violation"].dims == ("method", "episode", "time", "constraint")


# ----------------------------------------------------------------------------------------------------------------------
# the summary form


def test_the_summary_form_keeps_the_safety_of_the_full_form(tmp_path):
    """Chunked summary statistics of a constrained study against the full form of the same episodes."""
    from dualmpc.model.safety import worst_violation
    from dualmpc.plots.paper import save_figures
    from dualmpc.results.schema import CONSTRAINED_SUMMARY, SUMMARY_VARIABLES

    cfg = _with(paper_config().replace(steps=10, episodes=5), x_min=[-1.0, -0.3], x_max=[1.0, 0.3], soft=["x"],
                du_min=[-3.0], du_max=[3.0])  # fmt: skip
    full = run_study(cfg, backend="numpy")
    summ = run_study(cfg, backend="numpy", summary=True, chunk_episodes=2)
    assert summ.attrs["form"] == "summary"
    for name in ("ep_violation_steps", "ep_violation_max", "ep_failure", "ep_fallback_steps", "ep_slack_mean"):
        np.testing.assert_array_equal(summ[name].values, full[name].values, err_msg=name)
    assert float(full["ep_failure"].sum()) >= 1  # the bounds are crossed: the test compares something
    for name in CONSTRAINED_SUMMARY:
        assert summ[name].dims == SUMMARY_VARIABLES[name].dims, name
    worst = worst_violation(full["violation"].transpose("method", "episode", "time", "constraint").values)
    stat = summ["violation_worst"].transpose("stat", "method", "time")
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # t = 0: no state bound applies
        want_mean, want_max = np.nanmean(worst, axis=1), np.nanmax(worst, axis=1)
        share = np.nanmean(np.where(np.isnan(worst), np.nan, worst > 0), axis=1)
        slack = np.nanmean(full["slack_max"].transpose("method", "episode", "time").values, axis=1)
    np.testing.assert_allclose(stat.sel({"stat": "mean"}).values, want_mean, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(stat.sel({"stat": "max"}).values, want_max)
    got_share = summ["violating"].transpose("stat", "method", "time").sel({"stat": "mean"}).values
    np.testing.assert_allclose(got_share, share, rtol=1e-12, atol=1e-15)
    assert np.nanmax(share) > 0
    got_slack = summ["slack_max"].transpose("stat", "method", "time").sel({"stat": "mean"}).values
    np.testing.assert_allclose(got_slack, slack, rtol=1e-12, atol=1e-15)
    assert safety_table(summ) == safety_table(full)
    assert "## Safety of exploration" in render_markdown(summ) and "study (D-SAFETY)" in render_markdown(summ)
    written = {p.name for p in save_figures(summ, tmp_path, formats=("png",))}
    assert {"fig_safety_states.png", "fig_violations.png"} <= written


def _kkt_polish(H, f, lb, ub, G, h, u, tol=1e-6):
    """The stationary point on the face of ``u`` (bounds and rows active to ``tol``): the reference's own polish
    of SCIP's point, which meets the rows only to SCIP's feasibility tolerance (least squares on the KKT system)."""
    k = f.size
    A = np.concatenate([-np.eye(k), np.eye(k), G])
    b = np.concatenate([-lb, ub, h])
    act = np.abs(A @ u - b) <= tol * np.maximum(1.0, np.abs(b))
    na = int(act.sum())
    K = np.zeros((k + na, k + na))
    K[:k, :k] = H
    K[:k, k:] = A[act].T
    K[k:, :k] = A[act]
    sol = np.linalg.lstsq(K, np.concatenate([-f, b[act]]), rcond=None)[0]
    lam = np.zeros(b.size)
    lam[act] = sol[k:]
    return sol[:k], lam, A, b


@pytest.mark.parametrize("soft", [False, True])
def test_nonconvex_dual_shadows_against_scip_at_the_logged_beliefs(soft):
    """The non-convex constrained dual QPs of a study, rebuilt from the logged beliefs by simulation, re-solved
    globally by SCIP (polished on its face): the logged dual inputs agree to 1e-7."""
    from dualmpc.model.information import info_weight_unchecked
    from tests.qp.reference import scip_global

    cons_kw = {"x_min": [-1.0, -1.5], "x_max": [1.0, 1.5], "soft": ["x"] if soft else []}
    cfg = _with(paper_config().replace(methods=["dual"], steps=10, episodes=2), **cons_kw)
    ds = run_study(cfg, backend="numpy")
    cons = MPCConstraints(x_min=np.array([-1.0, -1.5]), x_max=np.array([1.0, 1.5]))
    cost, s2, alpha = cfg.cost.build(), cfg.system.sigma_w2, cfg.study.alpha
    d = ds.sel({"method": "dual"})
    nonconvex = np.argwhere(d["lambda_min_H"].values[:, :-1] < 0.0)
    assert len(nonconvex) >= 4  # the dual QP is non-convex in the first steps at the paper's prior
    checked = 0
    for e, t in nonconvex[:6]:
        if d["fallback"].values[e, t] == 1:
            continue
        Theta = mat(d["theta_hat"].values[e, t], 2)
        A, B, x = Theta[:, :2], Theta[:, 2:], d["x"].values[e, t]
        Sigma = d["Sigma"].values[e, t]
        L = cost.stage - alpha * info_weight_unchecked(Sigma, s2, 2)
        H, f = _simulated_cost(A, B, x, L, cost.P, cost.N, 1)
        G, h = _rows_from_simulation(cons, A, B, x, np.zeros(1), cost.N)
        lb, ub = cost.lb, cost.ub
        if soft:  # one slack per state row, L1 + L2 priced, s >= 0 (the bound 1e3 is never reached)
            r, k = h.size, f.size
            l1, l2 = cfg.constraints.slack_l1, cfg.constraints.slack_l2
            H = np.block([[H, np.zeros((k, r))], [np.zeros((r, k)), l2 * np.eye(r)]])
            f = np.concatenate([f, np.full(r, l1)])
            G = np.concatenate([G, -np.eye(r)], axis=1)
            lb, ub = np.concatenate([lb, np.zeros(r)]), np.concatenate([ub, np.full(r, 1e3)])
        ref = scip_global(H, f, lb, ub, G, h, time_limit=30.0, gap=1e-12)
        if not ref.proved_optimal:
            continue
        u_ref, lam, Aall, ball = _kkt_polish(H, f, lb, ub, G, h, ref.u)
        assert np.max(Aall @ u_ref - ball) <= 1e-9 * max(1.0, float(np.max(np.abs(ball[np.isfinite(ball)]))))
        # the polish loses nothing: SCIP's value lies below the true minimum by at most about y' (A u - b)_+ (its
        # point meets the rows to its feasibility tolerance; y the face's multipliers, up to slack_l1 = 1e4)
        q = 0.5 * u_ref @ H @ u_ref + f @ u_ref
        allowed = 1e-9 * max(1.0, abs(ref.objective)) + float(np.abs(lam) @ np.maximum(Aall @ ref.u - ball, 0.0))
        assert q <= ref.objective + allowed, (q, ref.objective, allowed)
        assert abs(float(d["u_dual"].values[e, t, 0]) - u_ref[0]) <= 1e-7 * max(1.0, abs(u_ref[0])), (e, t)
        checked += 1
    assert checked >= 3, checked
