"""dualmpc.sweep.config: validation before any work, the TOML forms, the canonical form and its hash, presets."""

from __future__ import annotations

import numpy as np
import pytest

from dualmpc.cli import main
from dualmpc.exceptions import ConfigError, NonFiniteError, OutOfRangeError, UnknownKeywordError
from dualmpc.study.config import StudyConfig, paper_config
from dualmpc.sweep import SweepConfig, alpha_preset, load_sweep_config, run_sweep
from tests.sweep.helpers import from_tables


@pytest.mark.parametrize(
    ("sweep", "error", "match"),
    [
        ({"grid": {"stdy.alpha": [1.0]}}, UnknownKeywordError, r"unknown field 'stdy.alpha'.*did you mean 'study.alpha'"),
        ({"grid": {"study.alpah": [1.0]}}, UnknownKeywordError, r"expected a key of \[study\].*did you mean 'study.alpha'"),
        ({"grid": {"study.alpha": [1.0]}, "chunk": 3}, UnknownKeywordError, r"\[sweep\]: expected keys .* found unknown \['chunk'\]"),
        ({"grid": {}}, ConfigError, "sweep.grid: expected at least one field to sweep, found an empty grid"),
        ({"grid": {"study.alpha": []}}, ConfigError, 'sweep.grid."study.alpha": expected at least one value, found an empty list'),
        ({"list": []}, ConfigError, "sweep.list: expected at least one point, found an empty list"),
        ({"list": [{}]}, ConfigError, r"sweep.list\[0\]: expected at least one field"),
        ({"grid": {"study.alpha": [0.1, float("nan")]}}, NonFiniteError, r'sweep.grid."study.alpha"\[1\]: expected a finite number, found nan'),
        ({"grid": {"study.alpha": {"log": [1e-6, float("inf"), 3]}}}, NonFiniteError, r"log\[1\]: expected a finite number"),
        ({"grid": {"prior.A_offset": [[[0.0, float("inf")], [0.0, 0.0]]]}}, NonFiniteError, r"A_offset\"\[0\]\[0\]\[1\]"),
        ({"list": [{"study.alpha": float("-inf")}]}, NonFiniteError, r'sweep.list\[0\]."study.alpha": expected a finite'),
        ({"grid": {"study.alpha": {"log": [0.0, 1.0, 3]}}}, OutOfRangeError, r"log\[0\]: expected a value > 0"),
        ({"grid": {"study.alpha": {"log": [1e-3, 1.0]}}}, ConfigError, r"expected \[lo, hi, n\]"),
        ({"grid": {"study.alpha": {"geom": [1e-3, 1.0, 3]}}}, UnknownKeywordError, r"found keys \['geom'\]"),
        ({"grid": {"study.alpha": [0.1, 0.1]}}, ConfigError, r"expected distinct values .* repeated \['0.1'\]"),
        ({"grid": {"study.alpha": [1.0]}, "list": [{"study.alpha": 1.0}]}, ConfigError, "expected either grid or list, found both"),
        ({"chunk_episodes": 2}, ConfigError, "expected a grid .* or a list of points .* found neither"),
        ({"grid": {"study.alpha": [1.0]}, "mode": "list"}, ConfigError, "mode = 'list' needs sweep.list"),
        ({"grid": {"study.alpha": [1.0]}, "mode": "cube"}, OutOfRangeError, "sweep.mode: expected 'grid' or 'list'"),
        ({"grid": {"study.alpha": [1.0]}, "chunk_episodes": 0}, OutOfRangeError, "sweep.chunk_episodes: expected an integer >= 1"),
        ({"grid": {"study.alpha": [1.0]}, "traces": "yes"}, TypeError, "sweep.traces: expected true or false"),
        ({"grid": {"study.methods": [["dual"], ["ce"]]}}, ConfigError, "'study.methods' cannot be swept"),
        ({"grid": {"study.alpha": [0.1, -1.0]}}, OutOfRangeError, r"sweep point 1 \(study.alpha = -1.0\): study.alpha: expected a value >= 0"),
        ({"grid": {"cost.N": [2, 2.5]}}, TypeError, r"sweep point 1 \(cost.N = 2.5\): cost.N: expected an integer"),
        ({"grid": {"study.alpha": 0.1}}, TypeError, "expected a list of values"),
    ],
)  # fmt: skip
def test_bad_sweep_configs(sweep, error, match):
    with pytest.raises(error, match=match):
        from_tables(sweep)


def test_bad_configs_fail_before_any_work(tmp_path, capsys):
    cfg_file = tmp_path / "bad.toml"
    cfg_file.write_text('[sweep.grid]\n"study.alpah" = [1e-3, 1.0]\n')
    out = tmp_path / "out"
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out)]) == 2
    assert "unknown field 'study.alpah'" in capsys.readouterr().err
    assert not out.exists()
    cfg_file.write_text('[sweep.grid]\n"study.alpha" = [1e-3, nan]\n')
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out)]) == 2
    assert "expected a finite number, found nan" in capsys.readouterr().err
    cfg_file.write_text("[study]\nsteps = 3\n")
    assert main(["sweep", "--config", str(cfg_file), "--out", str(out)]) == 2
    assert "expected a [sweep] table" in capsys.readouterr().err
    with pytest.raises(OutOfRangeError, match="scheduler: expected 'processes', 'serial', 'local' or a Dask address"):
        run_sweep(from_tables({"grid": {"study.alpha": [1.0]}}), out=out, scheduler="threads")
    assert not out.exists()


def test_unreadable_sweep_files_name_the_file(tmp_path):
    missing = tmp_path / "missing.toml"
    with pytest.raises(ConfigError, match=r"sweep config file: expected a readable TOML file, found .*missing\.toml"):
        load_sweep_config(missing)
    broken = tmp_path / "broken.toml"
    broken.write_text("[sweep\n")
    with pytest.raises(
        ConfigError, match=r"sweep config file .*broken\.toml: expected valid TOML, found a syntax error"
    ):
        load_sweep_config(broken)
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b"# caf\xe9\n[sweep]\n")
    with pytest.raises(ConfigError, match="expected UTF-8 text"):
        load_sweep_config(latin)


def test_toml_forms_canonical_round_trip_and_hash(tmp_path):
    text = """
[study]
steps = 3
episodes = 2

[sweep]
chunk_episodes = 1

[sweep.grid]
study.alpha = { log = [1e-4, 1.0, 3] }   # a dotted key: the same field
"system.sigma_w2" = [5e-4, 1e-3]
"""
    f = tmp_path / "s.toml"
    f.write_text(text)
    sweep = load_sweep_config(f)
    assert sweep.fields == ("study.alpha", "system.sigma_w2") and sweep.dims == ("alpha", "sigma_w2")
    assert sweep.values[0] == (1e-4, 1e-2, 1.0)  # 10 ** linspace, rounded to 15 digits: exact decades
    assert len(sweep.points) == 6 and sweep.shape == (3, 2)
    assert sweep.points[1].config.system.sigma_w2 == 1e-3 and sweep.points[1].config.study.alpha == 1e-4
    g = tmp_path / "canonical.toml"
    g.write_text(sweep.to_toml())
    again = load_sweep_config(g)
    assert again.config_hash() == sweep.config_hash() and again.to_toml() == sweep.to_toml()
    assert sweep.replace(steps=4).config_hash() != sweep.config_hash()
    with pytest.raises(ConfigError, match=r"study\.alpha is swept"):
        sweep.replace(alpha=0.5)


def test_the_canonical_form_is_stable():
    """The canonical TOML is hashed, comments included (a changed line refuses every existing folder): its sweep part is fixed."""
    text = from_tables({"grid": {"study.alpha": [1e-3, 1.0]}}).to_toml()
    assert '\n# parameter sweep (see dualmpc.sweep)\n[sweep]\nmode = "grid"\nchunk_episodes = 64\n' in text
    assert text.endswith('[sweep.grid]\n"study.alpha" = [0.001, 1.0]\n')


def test_base_config_tables_in_the_sweep_file(tmp_path):
    sweep = SweepConfig.from_dict(
        {
            "system": {"sigma_w2": 1e-3},
            "study": {"steps": 3, "episodes": 1},
            "sweep": {"grid": {"prior.Sigma0_scale": [0.5, 2.0]}},
        }
    )
    assert all(p.config.system.sigma_w2 == 1e-3 for p in sweep.points)
    assert [p.config.prior.Sigma0_scale for p in sweep.points] == [0.5, 2.0]
    assert isinstance(sweep.base, StudyConfig) and sweep.dims == ("Sigma0_scale",)


def test_alpha_preset():
    sweep = alpha_preset()
    assert sweep.fields == ("study.alpha",) and len(sweep.values[0]) == 13
    alpha = np.array(sweep.values[0])
    assert alpha[0] == 1e-6 and alpha[-1] == 1.0 and alpha[6] == 1e-3
    np.testing.assert_allclose(np.diff(np.log10(alpha)), 0.5, rtol=1e-12)  # half decades (values rounded to 15 digits)
    base = sweep.base
    assert (base.study.episodes, base.study.steps) == (20, 100)
    assert base.replace(alpha=1.0) == paper_config()  # everything else is the paper's
    small = alpha_preset(episodes=3, steps=7)
    assert (small.base.study.episodes, small.base.study.steps) == (3, 7)
