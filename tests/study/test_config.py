"""Configuration: paper defaults, TOML round trip, and every bad-input branch."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

import dualmpc as dm
from dualmpc.study.config import StudyConfig, load_config, paper_config


def test_paper_defaults_are_the_papers_numbers():
    cfg = paper_config()
    system = cfg.system.build()
    np.testing.assert_array_equal(system.A, [[1.0, 0.1], [0.0, 1.0]])
    np.testing.assert_allclose(system.B, [[0.005], [0.1]], rtol=1e-15)
    assert system.sigma_w2 == 5e-4
    cost = cfg.cost.build()
    np.testing.assert_array_equal(cost.Q, np.diag([10.0, 1.0]))
    np.testing.assert_array_equal(cost.R, [[1.0]])
    np.testing.assert_array_equal(cost.P, cost.Q)
    assert cost.N == 3 and cost.u_min.tolist() == [-10.0] and cost.u_max.tolist() == [10.0]
    theta0, S0 = cfg.prior.build(system)
    Theta0 = dm.mat(theta0, 2)
    np.testing.assert_allclose(Theta0[:, :2], system.A + np.array([[0.5, 0.5], [0.0, 0.25]]), rtol=1e-15)
    np.testing.assert_allclose(Theta0[:, 2:], system.B + np.array([[0.1], [0.25]]), rtol=1e-15)
    np.testing.assert_array_equal(S0, np.eye(6))
    s = cfg.study
    assert (s.steps, s.episodes, s.alpha, s.eps, s.x0) == (100, 20, 1.0, 0.05, [0.4, 0.1])


def test_toml_round_trip(tmp_path):
    cfg = paper_config().replace(episodes=7, alpha=0.25)
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    assert load_config(path) == cfg
    assert tomllib.loads(cfg.to_toml())["study"]["episodes"] == 7


def test_partial_file_takes_defaults(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[study]\nepisodes = 3\n")
    cfg = load_config(path)
    assert cfg.study.episodes == 3 and cfg.study.steps == 100 and cfg.cost.N == 3


@pytest.mark.parametrize(
    ("data", "exc", "match"),
    [
        ({"studdy": {}}, dm.UnknownKeywordError, r"config: expected tables among .* found unknown \['studdy'\]"),
        (
            {"study": {"episode": 3}},
            dm.UnknownKeywordError,
            r"\[study\]: expected keys among .* found unknown \['episode'\]",
        ),
        ({"study": {"steps": "ten"}}, dm.InvalidTypeError, r"study.steps: expected an integer, found str"),
        ({"study": {"steps": 2.5}}, dm.InvalidTypeError, r"study.steps: expected an integer, found float"),
        ({"study": {"steps": 0}}, dm.OutOfRangeError, r"study.steps: expected an integer >= 1, found 0"),
        ({"study": {"episodes": -3}}, dm.OutOfRangeError, r"study.episodes: expected an integer >= 1, found -3"),
        ({"study": {"alpha": -1.0}}, dm.OutOfRangeError, r"study.alpha: expected a value >= 0, found -1"),
        ({"study": {"alpha": float("nan")}}, dm.OutOfRangeError, r"study.alpha: expected a finite number"),
        ({"study": {"eps": 0.0}}, dm.OutOfRangeError, r"study.eps: expected a value > 0, found 0"),
        ({"study": {"post_learning": 1}}, dm.InvalidTypeError, r"study.post_learning: expected true or false"),
        ({"study": {"methods": ["dual", "lqr"]}}, dm.OutOfRangeError, r"study.methods: expected distinct names"),
        ({"study": {"belief_form": "sqrt"}}, dm.OutOfRangeError, r"study.belief_form: expected"),
        ({"study": {"x0": [1.0, 2.0, 3.0]}}, dm.ShapeError, r"study.x0: expected shape \(2,\), found \(3,\)"),
        ({"system": {"sigma_w2": 0.0}}, dm.OutOfRangeError, r"sigma_w2: expected a value > 0, found 0"),
        ({"system": {"name": "pendulum"}}, dm.ConfigError, r"system.name: expected 'double_integrator' or 'custom'"),
        ({"system": {"name": "custom"}}, dm.ConfigError, r"system.A, system.B: expected both matrices"),
        ({"cost": {"Q": [1.0, 2.0]}}, dm.ConfigError, r"cost.Q: expected a matrix"),
        ({"cost": {"Q": [[1.0, 2.0], [0.0, 1.0]]}}, dm.NotSymmetricError, r"Q: expected a symmetric matrix"),
        ({"cost": {"R": [[-1.0]]}}, dm.NotPositiveDefiniteError, r"R: expected a positive definite matrix"),
        ({"cost": {"N": 0}}, dm.OutOfRangeError, r"N: expected an integer >= 1, found 0"),
        ({"cost": {"u_min": [5.0], "u_max": [1.0]}}, dm.OutOfRangeError, r"u_min, u_max: expected u_min <= u_max"),
        ({"cost": {"Q": [[1.0, "a"], [0.0, 1.0]]}}, dm.InvalidTypeError, r"cost.Q: expected"),
        ({"prior": {"Sigma0_scale": -1.0}}, dm.OutOfRangeError, r"prior.Sigma0_scale: expected a value > 0"),
        ({"prior": {"A_offset": [[0.0]]}}, dm.ShapeError, r"prior.A_offset: expected shape \(2, 2\), found \(1, 1\)"),
        ({"study": 3}, dm.InvalidTypeError, r"\[study\]: expected a table, found int"),
    ],
)
def test_bad_config_values(data, exc, match):
    with pytest.raises(exc, match=match) as info:
        StudyConfig.from_dict(data)
    assert isinstance(info.value, dm.DualMPCError) and isinstance(info.value, (ValueError, TypeError))


def test_load_config_errors(tmp_path):
    with pytest.raises(dm.ConfigError, match="config file: expected a readable TOML file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[study\nsteps = 3\n")
    with pytest.raises(dm.ConfigError, match="expected valid TOML, found a syntax error"):
        load_config(bad)


def test_replace_rejects_unknown_keys():
    with pytest.raises(dm.UnknownKeywordError, match=r"replace: expected keys among .* found unknown \['episodez'\]"):
        paper_config().replace(episodez=3)


# ----------------------------------------------------------------------------------------------------------------------
# infinite input bounds (TOML inf / -inf)


def _unbounded_toml(tmp_path, study_lines: str) -> object:
    path = tmp_path / "unbounded.toml"
    path.write_text(f"[cost]\nu_min = [-inf]\nu_max = [inf]\n[study]\nsteps = 4\nepisodes = 2\n{study_lines}\n")
    return path


def test_toml_infinite_bounds_are_accepted_where_every_dual_qp_is_convex(tmp_path):
    from dualmpc.study.run import run_study

    cfg = load_config(_unbounded_toml(tmp_path, "alpha = 1e-4"))  # < 2.5e-4, L(Sigma_0) positive definite
    assert cfg.cost.build().u_max.tolist() == [np.inf]
    ds = run_study(cfg, backend="numpy")
    assert np.all(np.isfinite(ds["u"].values[..., :-1]))  # the last time slot holds no input (NaN by design)


def test_toml_infinite_bounds_with_clip_are_accepted(tmp_path):
    cfg = load_config(_unbounded_toml(tmp_path, 'alpha = 1.0\nnonconvex = "clip"'))
    assert cfg.study.nonconvex == "clip"


@pytest.mark.parametrize("nonconvex", ["global", "raise"])
def test_infinite_bounds_with_the_papers_alpha_are_refused_at_config_check(tmp_path, nonconvex):
    with pytest.raises(dm.ConfigError) as info:
        load_config(_unbounded_toml(tmp_path, f'alpha = 1.0\nnonconvex = "{nonconvex}"'))
    msg = str(info.value)
    assert msg.startswith("cost.u_min, cost.u_max: expected finite input bounds")
    assert 'study.nonconvex = "clip"' in msg and "study.alpha < 0.00025" in msg


def test_nan_bound_in_a_mapping_is_refused_naming_the_key():
    d = paper_config().to_dict()
    d["cost"]["u_min"] = [float("nan")]
    with pytest.raises(dm.NonFiniteError, match="u_min: expected numbers or"):
        StudyConfig.from_dict(d)
