"""The results file: data contract, atomic write, read back."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import dualmpc as dm
from dualmpc.exceptions import ResultsError
from dualmpc.results.io import read_results, write_results
from dualmpc.results.schema import CONSTRAINED_ONLY, SCHEMA, SCHEMA_VERSION, VARIABLES, markdown_table
from dualmpc.study.config import load_config, paper_config
from dualmpc.study.run import run_study

DOCS = Path(__file__).resolve().parents[2] / "docs" / "results.md"


@pytest.fixture(scope="module")
def ds() -> xr.Dataset:
    return run_study(paper_config().replace(steps=12, episodes=2))


def test_every_contract_variable_is_present_with_its_schema_attributes(ds):
    # the paper's variables (Algorithm 1's outputs and the validation metrics) are all there
    paper = {"x", "u", "u_ce", "u_dual", "u_dual_eps", "u_oracle", "theta_hat", "Sigma", "S", "G", "E_par",
             "M_orc", "stage_cost", "J_reg", "tr_Sigma", "lambda_min_L", "lambda_min_H", "qp_path_dual"}  # fmt: skip
    assert paper <= set(ds.data_vars)
    # theta_true only in studies with study.true_model = "prior" (checked below), the safety records only with
    # a [constraints] section (tests/study/test_constrained_study.py)
    optional = {"theta_true", *CONSTRAINED_ONLY}
    for name, var in VARIABLES.items():
        if name in optional:
            assert name not in ds
            continue
        assert ds[name].dims == var.dims, name
        assert ds[name].attrs == var.attrs(), name
    assert set(ds.data_vars) <= set(VARIABLES)  # nothing outside the contract


def test_a_prior_drawn_study_stores_its_truths_under_the_contract():
    prior = run_study(paper_config().replace(steps=5, episodes=2, true_model="prior"))
    var = VARIABLES["theta_true"]
    assert prior["theta_true"].dims == var.dims and prior["theta_true"].attrs == var.attrs()
    assert set(prior.data_vars) <= set(VARIABLES)


@pytest.mark.parametrize("form", ["full", "summary", "episode", "sensitivity"])
def test_the_docs_tables_are_the_schema(form):
    """docs/results.md shows each form's table exactly as :func:`markdown_table` makes it from the schema."""
    page = DOCS.read_text(encoding="utf-8")
    found = re.search(rf"<!-- schema:{form}:start -->\n(.*?)\n<!-- schema:{form}:end -->", page, re.S)
    assert found, f"docs/results.md: no schema:{form} markers"
    want = markdown_table(form)
    assert found.group(1).strip() == want, (
        f"docs/results.md's {form} table differs from the schema; it should be:\n{want}"
    )


def test_schema_references_resolve():
    # every reference renders (paper label with a printed number, a named section, or a decision id that
    # docs/decisions.md defines)
    decisions = (DOCS.parent / "decisions.md").read_text(encoding="utf-8")
    for form in SCHEMA:
        markdown_table(form)  # raises on an unknown reference
        for var in SCHEMA[form].values():
            for ref in var.refs:
                if ref.startswith("D-"):
                    assert f"{{#{ref.lower()}}}" in decisions, ref


def test_attributes_say_how_the_file_was_made(ds, tmp_path):
    assert ds.attrs["seed"] == 0 and ds.attrs["seed_entropy"] == str(np.random.SeedSequence(0).entropy)
    assert ds.attrs["dualmpc_version"] == dm.__version__ and ds.attrs["schema_version"] == SCHEMA_VERSION == 3
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(ds.attrs["config_toml"])
    assert load_config(cfg_path) == paper_config().replace(steps=12, episodes=2)


def test_write_read_round_trip(ds, tmp_path):
    path = write_results(ds, tmp_path / "sub" / "results.nc")
    back = read_results(path)
    xr.testing.assert_identical(back.drop_attrs(), ds.drop_attrs())
    assert back.attrs["config_toml"] == ds.attrs["config_toml"]
    assert [p.name for p in path.parent.iterdir()] == ["results.nc"]  # no temporary left over


def test_failed_write_leaves_no_file_and_keeps_the_old_one(ds, tmp_path, monkeypatch):
    path = write_results(ds, tmp_path / "results.nc")
    before = path.read_bytes()

    def boom(self, target, *args, **kwargs):
        Path(target).write_bytes(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(xr.Dataset, "to_netcdf", boom)
    with pytest.raises(KeyboardInterrupt):
        write_results(ds, path)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["results.nc"]


def test_read_errors(tmp_path):
    with pytest.raises(ResultsError, match="expected an existing netCDF file"):
        read_results(tmp_path / "nope.nc")
    junk = tmp_path / "junk.nc"
    junk.write_bytes(b"not netcdf")
    with pytest.raises(ResultsError, match="expected a readable netCDF file"):
        read_results(junk)
    other = tmp_path / "other.nc"
    xr.Dataset({"a": ("t", np.arange(3.0))}).to_netcdf(other, engine="h5netcdf")
    with pytest.raises(ResultsError, match="expected a dualmpc results file"):
        read_results(other)
