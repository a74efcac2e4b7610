"""Tests of :mod:`dualmpc.plots.paper`: the paper's figures from a results Dataset.

Small seeded studies (10-15 steps, 1-3 episodes) keep the module fast; pytest runs with
warnings as errors, so any matplotlib or numpy warning raised while plotting fails a test.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from matplotlib.axes import Axes
from matplotlib.colors import to_hex, to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ResultsError
from dualmpc.plots.paper import (
    FIGURE_NAMES,
    METHOD_COLORS,
    fig_alpha,
    fig_convexity,
    fig_mc,
    fig_sep_time,
    save_figures,
)
from dualmpc.results.io import read_results, write_results
from dualmpc.study.config import StudyConfig, paper_config
from dualmpc.study.run import run_study

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PDF_SIGNATURE = b"%PDF-"
FIGURE_FUNCTIONS = (fig_mc, fig_sep_time, fig_alpha, fig_convexity)


@pytest.fixture(scope="module")
def ds_paper() -> xr.Dataset:
    """The paper's setting, shortened: 3 methods, 3 episodes, 15 steps."""
    return run_study(paper_config().replace(steps=15, episodes=3))


@pytest.fixture(scope="module")
def ds_custom() -> xr.Dataset:
    """A custom 3-state, 2-input system."""
    cfg = StudyConfig.from_dict(
        {
            "system": {
                "name": "custom",
                "A": [[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 0.9]],
                "B": [[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]],
                "sigma_w2": 1e-3,
            },
            "cost": {
                "Q": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                "R": [[1.0, 0.0], [0.0, 1.0]],
                "u_min": [-5.0, -5.0],
                "u_max": [5.0, 5.0],
            },
            "prior": {
                "A_offset": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]],
                "B_offset": [[0.05, 0.0], [0.0, 0.05], [0.0, 0.0]],
            },
            "study": {"x0": [0.5, -0.2, 0.1], "steps": 10, "episodes": 2},
        }
    )
    return run_study(cfg)


@pytest.fixture(scope="module")
def ds_one() -> xr.Dataset:
    """One episode, two applied methods (std over episodes = 0)."""
    return run_study(paper_config().replace(steps=12, episodes=1, methods=["dual", "ce"]))


@pytest.fixture(scope="module")
def ds_no_post() -> xr.Dataset:
    """No post-learning phase: the Dataset has no ``post_*`` variables."""
    return run_study(paper_config().replace(steps=10, episodes=2, post_learning=False))


def _visible_axes(fig: Figure) -> list[Axes]:
    return [ax for ax in fig.axes if ax.get_visible()]


def _legend_texts(fig: Figure) -> list[str]:
    texts = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    for ax in fig.axes:
        leg = ax.get_legend()
        if leg is not None:
            texts += [t.get_text() for t in leg.get_texts()]
    return texts


def _legend_colors(fig: Figure) -> dict[str, str]:
    """Legend label -> colour (hex, alpha dropped) of the figure legend's handles."""
    out: dict[str, str] = {}
    for leg in fig.legends:
        for handle, text in zip(leg.legend_handles, leg.get_texts(), strict=True):
            if isinstance(handle, Patch):
                rgba = handle.get_facecolor()
            elif isinstance(handle, Line2D):
                rgba = to_rgba(handle.get_color())
            else:
                continue
            out[text.get_text()] = to_hex(rgba[:3])
    return out


def _axis_by_title(fig: Figure, part: str) -> Axes:
    found = [ax for ax in fig.axes if part in ax.get_title()]
    assert len(found) == 1, f"expected one panel titled with {part!r}, found {[a.get_title() for a in fig.axes]}"
    return found[0]


def _assert_labelled(fig: Figure) -> None:
    """Every panel has a title and both axis labels; the figure has at least one legend."""
    axes = _visible_axes(fig)
    assert axes
    for ax in axes:
        assert ax.get_title(), "a panel without title"
        assert ax.get_xlabel(), f"panel {ax.get_title()!r} without x label"
        assert ax.get_ylabel(), f"panel {ax.get_title()!r} without y label"
    assert fig.legends or any(ax.get_legend() is not None for ax in axes)


# ---- save_figures: files, signatures, determinism -----------------------------------------------
@pytest.mark.slow
def test_save_figures_files_and_byte_identical_replot(ds_paper: xr.Dataset, tmp_path: Path) -> None:
    paths = save_figures(ds_paper, tmp_path / "a")
    expected = [tmp_path / "a" / f"{stem}.{fmt}" for stem in FIGURE_NAMES for fmt in ("png", "pdf")]
    assert paths == expected
    for p in paths:
        data = p.read_bytes()
        assert len(data) > 1000, f"{p.name} is almost empty"
        signature = PNG_SIGNATURE if p.suffix == ".png" else PDF_SIGNATURE
        assert data.startswith(signature), f"{p.name} does not start with the {p.suffix} signature"
    # atomic writes leave no temporary files behind
    assert sorted(q.name for q in (tmp_path / "a").iterdir()) == sorted(p.name for p in paths)
    # no dates or versions in the files that would change their bytes from one run to the next
    assert b"/CreationDate" not in paths[1].read_bytes()
    assert b"Software" not in paths[0].read_bytes()
    # re-plotting the Dataset reloaded from netCDF gives the same bytes
    nc = write_results(ds_paper, tmp_path / "results.nc")
    again = save_figures(read_results(nc), tmp_path / "b", formats=("png",))
    for p, q in zip(paths[::2], again, strict=True):
        assert p.read_bytes() == q.read_bytes(), f"{p.name} differs after a netCDF round trip"


@pytest.mark.slow
def test_start_figures_renders_in_the_background_the_same_files(
    ds_paper: xr.Dataset, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dualmpc.plots.paper import start_figures

    ref = save_figures(ds_paper, tmp_path / "ref", formats=("png",))
    for workers in ("2", "1"):
        monkeypatch.setenv("DUALMPC_PLOT_WORKERS", workers)
        wait = start_figures(ds_paper, tmp_path / workers, formats=("png",))
        (tmp_path / workers / "meanwhile.txt").write_text("the caller goes on")  # while the figures render
        paths = wait()
        assert [p.name for p in paths] == [p.name for p in ref]
        for p, q in zip(paths, ref, strict=True):
            assert p.read_bytes() == q.read_bytes(), f"{p.name} ({workers} workers)"
    with pytest.raises(OutOfRangeError, match="formats"):
        start_figures(ds_paper, tmp_path / "bad", formats=("gif",))  # bad arguments raise at once


def test_save_figures_skips_alpha_without_post_learning(ds_no_post: xr.Dataset, tmp_path: Path) -> None:
    paths = save_figures(ds_no_post, tmp_path, formats=("png",))
    assert [p.name for p in paths] == ["fig_mc.png", "fig_sep_time.png", "fig_convexity.png"]
    with pytest.raises(ResultsError, match="post_J_reg"):
        fig_alpha(ds_no_post)


def test_save_figures_overwrites_atomically(
    ds_one: xr.Dataset, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "fig_mc.png"
    target.write_bytes(b"old content")

    def failing_savefig(self: Figure, fname: object, **kwargs: object) -> None:
        Path(str(fname)).write_bytes(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(Figure, "savefig", failing_savefig)
    with pytest.raises(RuntimeError, match="disk full"):
        save_figures(ds_one, tmp_path, formats=("png",))
    assert target.read_bytes() == b"old content"  # the old file stays whole
    assert [p.name for p in tmp_path.iterdir()] == ["fig_mc.png"]  # and no temporary file is left


@pytest.mark.slow
def test_save_figures_svg_and_validation(ds_one: xr.Dataset, tmp_path: Path) -> None:
    paths = save_figures(ds_one, tmp_path, formats=["svg"])
    assert all(p.suffix == ".svg" and p.read_bytes().lstrip().startswith(b"<?xml") for p in paths)
    with pytest.raises(OutOfRangeError, match="formats"):
        save_figures(ds_one, tmp_path, formats=("png", "jpeg"))
    with pytest.raises(OutOfRangeError, match="formats"):
        save_figures(ds_one, tmp_path, formats=())
    with pytest.raises(OutOfRangeError, match="formats"):
        save_figures(ds_one, tmp_path, formats=("png", "png"))
    with pytest.raises(InvalidTypeError, match="formats"):
        save_figures(ds_one, tmp_path, formats="png")
    with pytest.raises(InvalidTypeError, match=r"xarray\.Dataset"):
        save_figures({"x": 1}, tmp_path)  # type: ignore[arg-type]


@pytest.mark.parametrize("func", FIGURE_FUNCTIONS, ids=lambda f: f.__name__)
def test_figure_rejects_non_dataset_and_missing_variables(func: object, ds_one: xr.Dataset) -> None:
    assert callable(func)
    with pytest.raises(InvalidTypeError, match=r"xarray\.Dataset"):
        func(np.zeros(3))
    with pytest.raises(ResultsError, match="missing"):
        func(xr.Dataset())


# ---- figure content --------------------------------------------------------------------------
@pytest.mark.parametrize("func", FIGURE_FUNCTIONS, ids=lambda f: f.__name__)
def test_every_panel_is_labelled(func: object, ds_paper: xr.Dataset) -> None:
    assert callable(func)
    fig = func(ds_paper)
    assert isinstance(fig, Figure)
    _assert_labelled(fig)


def test_fig_mc_panels_scales_and_units(ds_paper: xr.Dataset) -> None:
    fig = fig_mc(ds_paper)
    axes = _visible_axes(fig)
    assert len(axes) == 2 + 2 + 1  # J_reg, tr Sigma, x1, x2, u1
    assert _axis_by_title(fig, "posterior uncertainty").get_yscale() == "log"
    assert _axis_by_title(fig, "cumulative regulation cost").get_yscale() == "linear"
    ylabels = [ax.get_ylabel() for ax in axes]
    assert "x1 [m]" in ylabels and "x2 [m/s]" in ylabels  # double integrator: physical units
    assert all(ax.get_xlabel() == "time [s]" for ax in axes)
    # time axis in seconds from t_seconds: the J_reg curve ends at t = (T - 1) Ts
    line = _axis_by_title(fig, "cumulative regulation cost").get_lines()[0]
    assert np.isclose(line.get_xdata()[-1], float(ds_paper["t_seconds"][-2]))
    assert set(_legend_texts(fig)) >= {"dual MPC", "CE-MPC", "oracle MPC"}


def test_fig_mc_band_is_mean_plus_minus_std(ds_paper: xr.Dataset) -> None:
    ax = _axis_by_title(fig_mc(ds_paper), "cumulative regulation cost")
    J = ds_paper["J_reg"].isel(method=0).values[:, :-1]  # (episode, time), drop the NaN at t = T
    line = ax.get_lines()[0]  # the first method's mean
    np.testing.assert_allclose(line.get_ydata(), J.mean(axis=0), rtol=1e-12)  # same arithmetic, rounding only
    band = ax.collections[0].get_paths()[0].vertices[:, 1]
    expected = np.concatenate([J.mean(0) - J.std(0), J.mean(0) + J.std(0)])
    assert np.isclose(band.min(), expected.min()) and np.isclose(band.max(), expected.max())


def test_fig_sep_time_log_scales_and_all_methods(ds_paper: xr.Dataset) -> None:
    fig = fig_sep_time(ds_paper)
    axes = _visible_axes(fig)
    assert len(axes) == 4
    for ax in axes:
        assert ax.get_yscale() == "log", f"{ax.get_title()!r} is not log-scaled"
    assert set(_legend_texts(fig)) >= {"dual MPC", "CE-MPC", "oracle MPC"}
    # the oracle-applied run has M_orc = 0 at every step: said in the legend, not silently dropped
    m_orc = _axis_by_title(fig, "oracle mismatch")
    assert float(np.abs(ds_paper["M_orc"].sel({"method": "oracle"})).max()) == 0.0
    assert any("oracle MPC" in t and "0 at every step" in t for t in _legend_texts(fig))
    assert len([ln for ln in m_orc.get_lines() if len(ln.get_xdata()) == 15]) == 2  # dual and CE drawn in full


def test_log_panel_keeps_zero_values_at_a_stated_floor(ds_paper: xr.Dataset) -> None:
    ds = ds_paper.copy(deep=True)
    G = ds["G"].values
    G[0, :, :5] = 0.0  # dual: G = 0 in every episode for the first five steps
    fig = fig_sep_time(ds)
    ax = _axis_by_title(fig, "covariance sensitivity")
    assert ax.get_yscale() == "log"
    assert "drawn" in ax.get_ylabel() or "clipped" in ax.get_ylabel()
    means = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 15 and ln.get_color() == METHOD_COLORS["dual"]]
    assert len(means) == 1
    y = np.asarray(means[0].get_ydata())
    assert np.all(np.isfinite(y)) and np.all(y > 0)  # every step is drawn, zeros at the positive floor
    assert np.all(y[:5] == y[:5].min()) and y[:5].min() < np.min(y[5:])
    assert any("mean = 0" in t for t in _legend_texts(fig))


def test_fig_alpha_panels(ds_paper: xr.Dataset) -> None:
    fig = fig_alpha(ds_paper)
    axes = _visible_axes(fig)
    assert len(axes) == 3
    epar = _axis_by_title(fig, "model error")
    assert epar.get_yscale() == "log"
    ticks = [t.get_text() for t in _axis_by_title(fig, "final post-learning cost").get_xticklabels()]
    assert ticks == ["dual-learned", "CE-learned", "oracle-run-learned", "true model"]
    texts = _legend_texts(fig)
    assert "true model" in texts and any("episode" in t for t in texts)


def test_fig_alpha_without_post_e_par(ds_paper: xr.Dataset) -> None:
    fig = fig_alpha(ds_paper.drop_vars("post_E_par"))
    assert len(_visible_axes(fig)) == 2
    _assert_labelled(fig)


def test_fig_convexity_symlog_zero_line_and_fraction(ds_paper: xr.Dataset) -> None:
    fig = fig_convexity(ds_paper)
    lam_l = _axis_by_title(fig, "dual stage matrix")
    lam_h = _axis_by_title(fig, "condensed Hessian")
    frac = _axis_by_title(fig, "fraction of episodes")
    for ax in (lam_l, lam_h):
        assert ax.get_yscale() == "symlog"
        lo, hi = ax.get_ylim()
        assert lo < 0 < hi  # zero is inside the view
        assert any(np.all(np.asarray(ln.get_ydata()) == 0.0) for ln in ax.get_lines())  # the zero line
    assert frac.get_ylim()[0] < 0 and frac.get_ylim()[1] > 1
    paths = ds_paper["qp_path_dual"].values[:, :, :-1]
    for line, i in zip(frac.get_lines(), range(paths.shape[0]), strict=True):
        np.testing.assert_array_equal(line.get_ydata(), (paths[i] == 2).mean(axis=0))  # the same division k / E


def test_colours_are_consistent_across_figures(ds_paper: xr.Dataset) -> None:
    colours = [_legend_colors(f(ds_paper)) for f in (fig_mc, fig_sep_time, fig_convexity)]
    for c in colours:
        assert c["dual MPC"] == colours[0]["dual MPC"] and c["CE-MPC"] == colours[0]["CE-MPC"]
    alpha = _legend_colors(fig_alpha(ds_paper))
    assert alpha["dual-learned"] == colours[0]["dual MPC"]
    assert len({colours[0]["dual MPC"], colours[0]["CE-MPC"], colours[0]["oracle MPC"], alpha["true model"]}) == 4


# ---- other systems, subsets, one episode -----------------------------------------------------
@pytest.mark.slow
def test_custom_three_state_two_input_system(ds_custom: xr.Dataset, tmp_path: Path) -> None:
    fig = fig_mc(ds_custom)
    axes = _visible_axes(fig)
    assert len(axes) == 2 + 3 + 2
    ylabels = [ax.get_ylabel() for ax in axes]
    for name in ("x1", "x2", "x3"):
        assert name in ylabels  # named by the state coordinate, no physical units for a custom system
    assert all("[m" not in y for y in ylabels)
    assert sum(y.startswith("u1") or y.startswith("u2") for y in ylabels) == 2
    for func in FIGURE_FUNCTIONS:
        _assert_labelled(func(ds_custom))
    assert len(save_figures(ds_custom, tmp_path, formats=("png",))) == 4


@pytest.mark.slow
def test_one_episode_two_methods(ds_one: xr.Dataset, tmp_path: Path) -> None:
    for func in FIGURE_FUNCTIONS:
        fig = func(ds_one)
        _assert_labelled(fig)
        texts = _legend_texts(fig)
        assert not any("oracle" in t for t in texts), f"{func.__name__} shows a method that was not run"
    ax = _axis_by_title(fig_mc(ds_one), "cumulative regulation cost")
    band = ax.collections[0].get_paths()[0].vertices[:, 1]
    line = ax.get_lines()[0].get_ydata()
    assert np.isclose(band.min(), np.min(line)) and np.isclose(band.max(), np.max(line))  # std = 0
    assert len(save_figures(ds_one, tmp_path, formats=("png",))) == 4


def test_no_pyplot_state(ds_one: xr.Dataset, tmp_path: Path) -> None:
    # plots.py draws on Figure objects only: it never imports pyplot (whose global state leaks) ...
    import dualmpc.plots.paper

    tree = ast.parse(Path(dualmpc.plots.paper.__file__).read_text(encoding="utf-8"))
    imported = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    imported += [f"{n.module}.{a.name}" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names]
    assert not [name for name in imported if "pyplot" in name]
    # ... and, in a fresh interpreter, drawing and saving figures opens no pyplot figure
    nc = write_results(ds_one, tmp_path / "one.nc")
    code = (
        "from dualmpc.results.io import read_results\n"
        "from dualmpc.plots import paper as plots\n"
        f"ds = read_results({str(nc)!r})\n"
        "for fig in (plots.fig_mc(ds), plots.fig_alpha(ds)):\n"  # fig_alpha has box plots, which touch rcParams
        f"    fig.savefig({str(tmp_path / 'f.png')!r})\n"
        "import matplotlib.pyplot as plt\n"
        "assert plt.get_fignums() == [], plt.get_fignums()\n"
    )
    done = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
