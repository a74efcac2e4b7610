"""Tests of :mod:`dualmpc.plots.information`: the logged exact information gain, its trace approximation, the figure."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from matplotlib.figure import Figure

import dualmpc as dm
from dualmpc.analysis.information import information_totals
from dualmpc.exceptions import ResultsError
from dualmpc.plots.information import fig_information, save_information_figure
from dualmpc.study.config import paper_config, preset_config
from dualmpc.study.run import run_study

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PDF_SIGNATURE = b"%PDF-"


@pytest.fixture(scope="module")
def ds_paper() -> xr.Dataset:
    return run_study(paper_config().replace(steps=30, episodes=2))


@pytest.fixture(scope="module")
def ds_msd() -> xr.Dataset:
    """The 4-state mass-spring-damper preset: p = 20 parameters, Sigma_0 = 0.01 I."""
    return run_study(preset_config("mass_spring_damper").replace(steps=30, episodes=2, post_learning=False))


@pytest.mark.parametrize("name", ["ds_paper", "ds_msd"])
def test_info_gain_is_the_log_det_decrease_of_the_logged_covariances(name, request):
    ds = request.getfixturevalue(name)
    logdet = np.linalg.slogdet(ds["Sigma"].values)
    assert np.all(logdet[0] == 1.0)  # every logged covariance is positive definite
    ref = logdet[1][:, :, :-1] - logdet[1][:, :, 1:]
    logged = ds["info_gain"].values[:, :, :-1]
    # Two exact identities (eq:exact_info_gain) evaluated differently: the logged value is log det(N_t / sigma_w^2)
    # of the n x n innovation matrix (determinant lemma), the reference the difference of two p x p log
    # determinants of covariances that shrink to ~1e-6 with condition numbers up to ~1e5. Each log det carries
    # a rounding of ~p cond(Sigma) 1e-16 <~ 1e-10, and the covariance update's own rounding enters both alike;
    # 1e-8 absolute (observed <= ~5e-11 on the paper run, against gains of up to 24 nats) leaves room for it
    # while a wrong formula (a missing factor, an off-by-one step) would be off by O(1).
    np.testing.assert_allclose(logged, ref, rtol=0, atol=1e-8)
    assert np.all(np.isnan(ds["info_gain"].values[:, :, -1]))


@pytest.mark.parametrize("name", ["ds_paper", "ds_msd"])
def test_trace_approximation_never_underestimates(name, request):
    ds = request.getfixturevalue(name)
    exact = ds["info_gain"].values[:, :, :-1]
    approx = ds["info_gain_approx"].values[:, :, :-1]
    err = approx - exact
    # log det(I + X) <= tr X for X with eigenvalues >= 0 (log(1 + l) <= l); rounding only: ~1e-16 of approx
    assert np.all(err >= -1e-12 * np.maximum(1.0, approx))
    tot = information_totals(ds)
    assert set(tot.data_vars) == {"I_exact", "I_approx", "I_error", "I_ratio", "step_error_max"}
    assert np.all(tot["I_error"].values >= 0.0)
    assert np.all((tot["I_ratio"].values > 0.0) & (tot["I_ratio"].values <= 1.0 + 1e-12))
    # the total exact information telescopes: log det Sigma_0 - log det Sigma_T (same rounding as above)
    ld = np.linalg.slogdet(ds["Sigma"].values)[1]
    np.testing.assert_allclose(tot["I_exact"].values, ld[:, :, 0] - ld[:, :, -1], rtol=0, atol=1e-8)


def test_approximation_error_on_the_paper_prior_is_large_early_and_small_late(ds_paper):
    """With Sigma_0 = I and sigma_w^2 = 5e-4 a first step's X has eigenvalues ~1e3..1e5: tr X >> log det(I + X)."""
    exact = ds_paper["info_gain"].values[:, :, :-1]
    approx = ds_paper["info_gain_approx"].values[:, :, :-1]
    assert np.all(exact[:, :, 0] / approx[:, :, 0] < 0.05)
    # ... while late steps add little information relative to Sigma_t and the approximation is close
    late = exact[:, :, -5:] / approx[:, :, -5:]
    assert np.all(late > 0.9)


def test_fig_information_panels(ds_paper):
    fig = fig_information(ds_paper)
    assert isinstance(fig, Figure)
    axes = fig.axes
    assert len(axes) == 3
    assert [ax.get_yscale() for ax in axes] == ["log", "log", "log"]
    assert all(ax.get_title() and ax.get_xlabel() and ax.get_ylabel() for ax in axes)
    # panel (a): an exact (solid) and an approximate (dashed) mean line per method
    methods = list(ds_paper["method"].values)
    lines = [ln for ln in axes[0].get_lines() if len(ln.get_xdata()) > 1]
    assert len(lines) == 2 * len(methods)
    assert sorted(ln.get_linestyle() for ln in lines) == sorted(["-", "--"] * len(methods))
    # the mean line of the cumulative exact information of the first method is the mean over episodes
    exact = ds_paper["info_gain"].values[0, :, :-1]
    np.testing.assert_allclose(lines[0].get_ydata(), np.cumsum(exact, axis=-1).mean(axis=0), rtol=1e-12)
    legend_texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "exact" in legend_texts and "trace approximation" in legend_texts


def test_save_information_figure(ds_paper, tmp_path: Path):
    paths = save_information_figure(ds_paper, tmp_path / "a")
    assert paths == [tmp_path / "a" / "fig_information.png", tmp_path / "a" / "fig_information.pdf"]
    assert paths[0].read_bytes().startswith(PNG_SIGNATURE) and paths[1].read_bytes().startswith(PDF_SIGNATURE)
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["fig_information.pdf", "fig_information.png"]
    again = save_information_figure(ds_paper, tmp_path / "b", formats=["png"])
    assert again[0].read_bytes() == paths[0].read_bytes()  # no dates in the files: byte-identical replot


def test_save_information_figure_rejects_bad_input(ds_paper, tmp_path: Path):
    with pytest.raises(dm.InvalidTypeError, match=r"formats: expected a sequence of format names"):
        save_information_figure(ds_paper, tmp_path, formats="png")
    with pytest.raises(dm.OutOfRangeError, match=r"formats: expected distinct names among"):
        save_information_figure(ds_paper, tmp_path, formats=["png", "gif"])
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(dm.ConfigError, match=r"out_dir: expected a writable folder"):
        save_information_figure(ds_paper, blocker / "sub")
    with pytest.raises(dm.InvalidTypeError, match=r"fig_information: ds: expected an xarray.Dataset"):
        fig_information({"info_gain": 1})  # type: ignore[arg-type]
    with pytest.raises(ResultsError, match=r"\['info_gain', 'info_gain_approx'\]"):
        fig_information(ds_paper.drop_vars("info_gain"))
    summary = run_study(paper_config().replace(steps=5, episodes=2), summary=True)
    with pytest.raises(ResultsError, match=r"expected the full results form"):
        fig_information(summary)
    assert list(tmp_path.iterdir()) == [blocker]  # nothing written by the failed calls


def test_no_pyplot_import():
    import dualmpc.plots.information as mod

    tree = ast.parse(Path(mod.__file__).read_text(encoding="utf-8"))
    imported = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    imported += [f"{n.module}.{a.name}" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names]
    assert not [name for name in imported if "pyplot" in name]
