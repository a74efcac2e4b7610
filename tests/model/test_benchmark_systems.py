"""The benchmark library (:data:`dualmpc.model.systems.SYSTEMS`), :func:`dualmpc.study.config.preset_config` and ``--system``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import xarray as xr
from scipy.signal import cont2discrete

import dualmpc as dm
from dualmpc.cli import main
from dualmpc.model.systems import SYSTEMS, Benchmark, mass_spring_damper, scalar_unstable, two_input
from dualmpc.results.io import read_results
from dualmpc.study.bayes import BayesGridConfig
from dualmpc.study.config import StudyConfig, SystemConfig, load_config, paper_config, preset_config
from dualmpc.study.run import run_study

NAMES = sorted(SYSTEMS)


def test_registry_holds_the_five_benchmarks():
    assert NAMES == ["double_integrator", "mass_spring_damper", "scalar_gain", "scalar_unstable", "two_input"]
    for name, b in SYSTEMS.items():
        assert isinstance(b, Benchmark) and b.name == name and b.description
        system = b.system()
        assert system.name == name
        n, m = system.n, system.m
        assert np.shape(b.Q) == (n, n) and np.shape(b.R) == (m, m)
        assert len(b.u_min) == len(b.u_max) == m and len(b.x0) == n
        assert np.shape(b.A_offset) == (n, n) and np.shape(b.B_offset) == (n, m)
        assert b.Sigma0_scale > 0 and b.alpha >= 0 and b.N >= 1


def test_scalar_unstable_and_two_input():
    s = scalar_unstable()
    assert (s.n, s.m, s.p) == (1, 1, 2)
    np.testing.assert_array_equal(s.A, [[1.2]])
    np.testing.assert_array_equal(s.B, [[1.0]])
    s = scalar_unstable(0.5, 2.0, sigma_w2=1.0)
    assert s.A[0, 0] == 0.5 and s.B[0, 0] == 2.0 and s.sigma_w2 == 1.0
    t = two_input()
    assert (t.n, t.m, t.p) == (2, 2, 8)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(t.A).real), [0.9, 1.05], rtol=1e-14)
    assert np.linalg.matrix_rank(np.hstack([t.B, t.A @ t.B])) == 2  # controllable


def test_mass_spring_damper_matches_an_independent_zero_order_hold():
    Ts, (m1, m2), (k1, k2), (c1, c2) = 0.2, (1.0, 2.0), (1.5, 0.5), (0.1, 0.3)
    s = mass_spring_damper(Ts, masses=(m1, m2), springs=(k1, k2), dampers=(c1, c2))
    assert (s.n, s.m, s.p) == (4, 1, 20)
    Ac = np.array(
        [
            [0, 1, 0, 0],
            [-(k1 + k2) / m1, -(c1 + c2) / m1, k2 / m1, c2 / m1],
            [0, 0, 0, 1],
            [k2 / m2, c2 / m2, -k2 / m2, -c2 / m2],
        ]
    )
    Bc = np.array([[0.0], [1.0 / m1], [0.0], [0.0]])
    Ad, Bd, *_ = cont2discrete((Ac, Bc, np.eye(4), np.zeros((4, 1))), Ts, method="zoh")
    # both are the exact ZOH discretisation, by expm of the same augmented matrix: rounding only
    np.testing.assert_allclose(s.A, Ad, rtol=0, atol=1e-13)
    np.testing.assert_allclose(s.B, Bd, rtol=0, atol=1e-13)
    # damped: every discrete pole inside the unit circle; undamped it would be on the circle
    assert np.max(np.abs(np.linalg.eigvals(s.A))) < 1.0
    lossless = mass_spring_damper(Ts, dampers=(0.0, 0.0))
    np.testing.assert_allclose(np.abs(np.linalg.eigvals(lossless.A)), 1.0, rtol=0, atol=1e-12)
    with pytest.raises(dm.OutOfRangeError, match=r"masses\[1\]: expected a value > 0, found 0"):
        mass_spring_damper(masses=(1.0, 0.0))


def test_preset_configs():
    assert preset_config("double_integrator") == paper_config()
    for name in NAMES:
        cfg = preset_config(name)
        b = SYSTEMS[name]
        assert cfg.system.name == name and cfg.study.alpha == b.alpha and cfg.study.x0 == list(b.x0)
        # every other setting is the paper's, unless the benchmark sets it (scalar_gain: D-BAYES-OPTIMAL)
        assert cfg.study.steps == (b.steps or paper_config().study.steps)
        assert cfg.study.methods == list(b.methods or paper_config().study.methods)
        assert cfg.study.true_model == (b.true_model or "fixed")
        # the TOML text round-trips (a file naming the system takes the rest from the same preset)
        path_cfg = StudyConfig.from_dict(__import__("tomllib").loads(cfg.to_toml()))
        assert path_cfg == cfg
        if name == "double_integrator":
            continue
        # documented: alpha is at most half the largest weight keeping L(Sigma_0) positive definite
        system, cost = cfg.system.build(), cfg.cost.build()
        _, Sigma0 = cfg.prior.build(system)
        a_max = float(dm.max_alpha_stage(Sigma0, Q=cost.Q, R=cost.R, sigma_w2=system.sigma_w2))
        assert cfg.study.alpha <= 0.5 * a_max * (1 + 1e-12)


def test_config_file_naming_a_preset_takes_its_defaults(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[system]\nname = "two_input"\n\n[study]\nsteps = 7\n')
    cfg = load_config(path)
    assert cfg == preset_config("two_input").replace(steps=7)
    # a file without a system name applied to a preset (as `dualmpc paper --system NAME --config FILE` does)
    path.write_text("[study]\nsteps = 9\n[cost]\nN = 2\n")
    cfg = load_config(path, base=preset_config("scalar_unstable"))
    assert cfg.system.name == "scalar_unstable" and cfg.study.steps == 9 and cfg.cost.N == 2
    assert cfg.cost.R == preset_config("scalar_unstable").cost.R
    # a file naming another system than the base
    path.write_text('[system]\nname = "two_input"\n')
    with pytest.raises(dm.ConfigError, match=r"system.name: expected 'scalar_unstable' .* found 'two_input'"):
        load_config(path, base=preset_config("scalar_unstable"))
    # matrices with a registered name
    with pytest.raises(dm.ConfigError, match=r"system.A, system.B: expected none for name = 'two_input'"):
        SystemConfig(name="two_input", A=[[1.0]], B=[[1.0]]).build()


def test_unknown_names_list_the_registered_ones(tmp_path, capsys):
    listed = r"\['double_integrator', 'mass_spring_damper', 'scalar_gain', 'scalar_unstable', 'two_input'\], found 'pendulum'"
    with pytest.raises(dm.ConfigError, match=listed):
        preset_config("pendulum")
    with pytest.raises(dm.ConfigError, match=r"system.name: expected 'double_integrator' or 'custom' or a registered"):
        SystemConfig(name="pendulum").build()
    out = tmp_path / "out"
    assert main(["paper", "--system", "pendulum", "--steps", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "dualmpc: error: system: expected a registered system name among" in err
    for name in NAMES:
        assert name in err
    assert not (out / "results.nc").exists()


def _assert_agree(ref: xr.Dataset, fast: xr.Dataset) -> None:
    """numpy vs numba: the same decisions, floats to 1e-9 of each variable's scale (as tests/_numba/test_kernels.py)."""
    assert set(ref.data_vars) == set(fast.data_vars)
    for name in ref.data_vars:
        a, b = ref[name].values, fast[name].values
        if a.dtype.kind in "iub":
            np.testing.assert_array_equal(b, a, err_msg=name)
            continue
        np.testing.assert_array_equal(np.isnan(b), np.isnan(a), err_msg=name)
        if name == "kkt_max" or np.all(np.isnan(a)):
            continue  # residuals are rounding on both sides, not comparable to each other
        scale = np.nanmax(np.abs(a))
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9 * scale, err_msg=name)


@pytest.mark.parametrize("name", NAMES)
def test_every_system_runs_on_both_backends(name):
    cfg = preset_config(name).replace(steps=10, episodes=2)
    if name == "scalar_gain":  # a coarse DP grid (the default takes about 25 s)
        cfg = dataclasses.replace(cfg, bayes=BayesGridConfig(n_x=9, n_mu=11, n_s2=4, n_quad=6, n_u=21))
    ref = run_study(cfg, backend="numpy")
    fast = run_study(cfg, backend="numba")  # named: "auto" may pick numpy for so small a study
    # a study whose truth is drawn per episode runs on numpy whatever is asked (D-TRUE-MODEL), and says so
    want = "numpy" if cfg.study.true_model == "prior" else "numba"
    assert ref.attrs["backend"] == "numpy" and fast.attrs["backend"] == want
    assert ref.attrs["system_name"] == name
    _assert_agree(ref, fast)
    assert np.nanmax(fast["kkt_max"].values) <= 1e-10  # every QP certified
    if name != "double_integrator":
        # alpha keeps L(Sigma_t) > 0 (Sigma_t only shrinks): every dual QP strictly convex, and the dual
        # policy does differ from CE (S_t > 0)
        assert np.all(fast["lambda_min_L"].values[:, :, :-1] > 0.0)
        assert np.all(fast["qp_path_dual"].values[:, :, :-1] != dm.PATH_ENUMERATION)
        assert np.nanmax(fast["S"].values) > 0.0


@pytest.mark.parametrize("name", NAMES)
def test_cli_paper_with_system(name, tmp_path, capsys):
    out = tmp_path / name
    args = ["paper", "--system", name, "--steps", "5", "--episodes", "1", "--no-figures", "--out", str(out)]
    assert main(args) == 0
    capsys.readouterr()
    ds = read_results(out / "results.nc")
    assert ds.attrs["system_name"] == name and ds.sizes["time"] == 6 and ds.sizes["episode"] == 1
    assert load_config(out / "config.toml") == preset_config(name).replace(steps=5, episodes=1)
    assert (out / "report.md").is_file()


def test_cli_system_with_config_file(tmp_path, capsys):
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text("[study]\nsteps = 4\nseed = 3\n")
    out = tmp_path / "o"
    args = ["paper", "--system", "two_input", "--config", str(cfg_path), "--episodes", "1", "--no-figures"]
    assert main([*args, "--out", str(out)]) == 0
    capsys.readouterr()
    cfg = load_config(out / "config.toml")
    assert cfg == preset_config("two_input").replace(steps=4, seed=3, episodes=1)
    cfg_path.write_text('[system]\nname = "scalar_unstable"\n')
    assert main([*args, "--out", str(tmp_path / "p")]) == 2
    assert "system.name: expected 'two_input'" in capsys.readouterr().err
