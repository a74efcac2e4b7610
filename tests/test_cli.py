"""The `dualmpc` command: outputs, exit codes, messages, no partial results."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dualmpc.cli import main
from dualmpc.results.io import read_results
from dualmpc.study.config import load_config, paper_config


def test_config_prints_the_paper_preset(capsys, tmp_path):
    assert main(["config"]) == 0
    text = capsys.readouterr().out
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert load_config(path) == paper_config()


def test_paper_small_run_writes_results_and_report(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(
        [
            "paper",
            "--episodes",
            "2",
            "--steps",
            "12",
            "--seed",
            "3",
            "--alpha",
            "0.5",
            "--out",
            str(out),
            "--no-figures",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "verdict" in printed and f"wrote {out / 'results.nc'}" in printed
    ds = read_results(out / "results.nc")
    assert ds.sizes["episode"] == 2 and ds.sizes["time"] == 13 and ds.attrs["seed"] == 3
    assert "alpha = 0.5" in ds.attrs["config_toml"]
    report = (out / "report.md").read_text()
    assert report.startswith("# Reproduction report") and "| claim |" in report
    assert load_config(out / "config.toml").study.alpha == 0.5
    # report and plot subcommands redo outputs from the file
    (out / "report.md").unlink()
    assert main(["report", str(out / "results.nc")]) == 0
    assert (out / "report.md").read_text() == report


def test_config_file_and_flags(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[study]\nsteps = 6\nepisodes = 2\nmethods = ["dual", "ce"]\n')
    out = tmp_path / "o"
    assert main(["paper", "--config", str(cfg), "--episodes", "1", "--out", str(out), "--no-figures"]) == 0
    ds = read_results(out / "results.nc")
    assert ds.sizes["episode"] == 1 and ds.sizes["time"] == 7 and list(ds["method"].values) == ["dual", "ce"]


@pytest.mark.parametrize(
    ("toml", "match"),
    [
        ("[study]\nepisdoes = 3\n", r"\[study\]: expected keys among .* found unknown \['episdoes'\]"),
        ('[study]\nsteps = "many"\n', r"study.steps: expected an integer, found str"),
        ("[study]\nsteps = 0\n", r"study.steps: expected an integer >= 1, found 0"),
        ("[study]\nalpha = -2.0\n", r"study.alpha: expected a value >= 0, found -2"),
        ("[cost]\nN = 0\n", r"N: expected an integer >= 1, found 0"),
        ("[study\n", r"expected valid TOML"),
    ],
)
def test_bad_config_file_exits_nonzero_without_results(tmp_path, capsys, toml, match):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    out = tmp_path / "o"
    assert main(["paper", "--config", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dualmpc: error: ")
    import re

    assert re.search(match, err), err
    assert not (out / "results.nc").exists()


@pytest.mark.parametrize(
    ("flag", "value", "match"),
    [
        ("--steps", "0", "--steps: expected a positive integer, found 0"),
        ("--episodes", "-5", "--episodes: expected a positive integer, found -5"),
        ("--episodes", "two", "--episodes: expected a positive integer, found 'two'"),
        ("--seed", "-1", "--seed: expected a non-negative integer, found -1"),
        ("--alpha", "-0.1", "--alpha: expected a finite number >= 0, found -0.1"),
        ("--alpha", "nan", "--alpha: expected a finite number >= 0, found nan"),
    ],
)
def test_bad_flags(tmp_path, capsys, flag, value, match):
    with pytest.raises(SystemExit) as info:
        main(["paper", flag, value, "--out", str(tmp_path / "o")])
    assert info.value.code == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.nc").exists()


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["paper", "--out", str(blocker / "sub"), "--steps", "3", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "--out: expected a writable folder" in err and str(blocker / "sub") in err


def test_missing_results_file(tmp_path, capsys):
    assert main(["report", str(tmp_path / "none.nc")]) == 2
    assert "results file: expected an existing netCDF file" in capsys.readouterr().err


def test_ctrl_c_leaves_no_results_file(tmp_path):
    out = tmp_path / "o"
    env = dict(os.environ)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dualmpc",
            "paper",
            "--episodes",
            "4000",
            "--steps",
            "100",
            "--no-figures",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        # a child started with SIGINT ignored (as a shell does for background jobs, so also this test
        # when the suite runs in one) keeps ignoring it: give the run Python's usual Ctrl-C
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    # wait until the run is under way (the output folder is created after validation), then interrupt
    deadline = time.monotonic() + 60
    while not out.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(1.0)
    assert proc.poll() is None, "the run finished before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert b"interrupted; no partial results file was written" in err
    assert not (out / "results.nc").exists()
    assert [p for p in out.iterdir()] == []


def test_reproducible_from_the_command(tmp_path):
    args = ["paper", "--episodes", "2", "--steps", "10", "--no-figures"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    a, b = read_results(tmp_path / "a" / "results.nc"), read_results(tmp_path / "b" / "results.nc")
    for name in a.data_vars:
        np.testing.assert_array_equal(a[name].values, b[name].values)
    assert (
        Path(tmp_path / "a" / "report.md").read_text().split("\n", 3)[2]
        == Path(tmp_path / "b" / "report.md").read_text().split("\n", 3)[2]
    )


# ----------------------------------------------------------------------------------------------------------------------
# messages and exit 2 instead of tracebacks


@pytest.mark.parametrize("command", ["paper", "sweep"])
def test_a_config_file_that_is_not_utf8_exits_2(tmp_path, capsys, command):
    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes("[study]\n# Gr\xfc\xdfe\nsteps = 3\n".encode("latin-1"))
    out = tmp_path / "o"
    assert main([command, "--config", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dualmpc: error: ") and "expected UTF-8 text, found an undecodable byte at offset" in err
    assert not out.exists()


@pytest.mark.parametrize("command", [["paper"], ["sweep", "--preset", "alpha"]])
def test_a_bad_dualmpc_threads_exits_2_naming_it(tmp_path, capsys, monkeypatch, command):
    monkeypatch.setenv("DUALMPC_THREADS", "lots")
    out = tmp_path / "o"
    assert main([*command, "--steps", "2", "--episodes", "1", "--out", str(out)]) == 2
    assert "dualmpc: error: DUALMPC_THREADS: expected a positive integer, found 'lots'" in capsys.readouterr().err
    assert not out.exists()


def test_a_full_study_far_too_large_for_memory_exits_2_with_the_summary_hint(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["paper", "--full", "--episodes", str(10**9), "--no-figures", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "study.episodes: expected a full-form study that fits in memory, found about" in err
    assert "--summary" in err
    assert list(out.iterdir()) == []


def test_a_seed_the_results_file_cannot_hold_exits_2_before_the_study(tmp_path, capsys):
    cfg = tmp_path / "big_seed.toml"
    cfg.write_text(f"[study]\nseed = {2**70}\nsteps = 2\nepisodes = 1\n")
    out = tmp_path / "o"
    assert main(["paper", "--config", str(cfg), "--no-figures", "--out", str(out)]) == 2
    assert f"dualmpc: error: study.seed: expected an integer <= {2**63 - 1}, found {2**70}" in capsys.readouterr().err
    assert not out.exists()


def test_an_argument_that_is_not_utf8_fails_before_the_study_not_at_the_write(tmp_path, capsys):
    out = tmp_path / "o\udcff"  # a folder name with an undecodable byte: fine on Linux, not in a netCDF attribute
    assert main(["paper", "--steps", "2", "--episodes", "1", "--no-figures", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "dualmpc: error: command: expected a value a netCDF attribute can hold" in err
    assert not (out / "results.nc").exists()


# ----------------------------------------------------------------------------------------------------------------------
# report and plot on a file that is not a study's results


def _tiny_sweep_file(tmp_path: Path) -> Path:
    from dualmpc.sweep import SweepConfig, run_sweep

    base = paper_config().replace(steps=3, episodes=2)
    out = tmp_path / "sw"
    run_sweep(SweepConfig.create(base, grid={"study.alpha": [1e-3, 1.0]}), out=out, scheduler="serial")
    return out / "sweep.nc"


@pytest.mark.parametrize("command", ["report", "plot"])
def test_report_and_plot_refuse_a_sweep_file_and_say_which_command_reads_it(tmp_path, capsys, command):
    path = _tiny_sweep_file(tmp_path)
    before = sorted(p.name for p in path.parent.iterdir())
    assert main([command, str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(
        f"dualmpc: error: results file {path}: expected a study's results (form 'full' or 'summary'), "
    )
    assert "found a sweep's merged file (form 'sweep', 2 points over alpha)" in err
    assert f"`dualmpc sweep --config {path.parent / 'sweep_config.toml'}`" in err
    assert sorted(p.name for p in path.parent.iterdir()) == before  # no report.md, no figures


@pytest.mark.parametrize("command", ["report", "plot"])
def test_report_and_plot_refuse_a_netcdf_file_of_another_program(tmp_path, capsys, command):
    import xarray as xr

    path = tmp_path / "other.nc"
    xr.Dataset({"temperature": ("time", np.arange(3.0))}, attrs={"institution": "elsewhere"}).to_netcdf(
        path, engine="h5netcdf"
    )
    assert main([command, str(path)]) == 2
    err = capsys.readouterr().err
    assert f"results file {path}: expected a dualmpc results file (attribute form = 'full' or 'summary'), " in err
    assert "found a netCDF file of another program (attributes: institution)" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.nc"]


def test_a_stale_temporary_file_is_removed_by_the_next_run_and_said_so(tmp_path, capsys):
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    out = tmp_path / "o"
    out.mkdir()
    stale = out / f".results.nc.{int(done.stdout)}.tmp"  # as a SIGKILLed run leaves it
    stale.write_bytes(b"partial")
    assert main(["paper", "--steps", "2", "--episodes", "1", "--no-figures", "--out", str(out)]) == 0
    assert f"dualmpc: removed {stale}, a temporary file left by a run that was killed" in capsys.readouterr().err
    assert not stale.exists() and not list(out.glob(".*.tmp"))
