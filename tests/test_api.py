"""The public API: every exported name resolves to the package's own object, and the core import stays light."""

from __future__ import annotations

import subprocess
import sys

import dualmpc as dm


def test_every_exported_name_resolves_to_a_dualmpc_object():
    assert len(dm.__all__) == len(set(dm.__all__))
    for name in dm.__all__:
        obj = getattr(dm, name)
        module = getattr(obj, "__module__", None)
        if callable(obj) and module is not None:
            assert module.startswith("dualmpc"), (name, module)


def test_the_study_layer_is_exported():
    for name in ("run_study", "StudyConfig", "paper_config", "evaluate_policy", "read_results", "save_figures",
                 "run_sweep", "SweepConfig", "check_policy"):  # fmt: skip
        assert name in dm.__all__ and callable(getattr(dm, name)), name
    assert dm.run_study.__module__ == "dualmpc.study.run"


def test_importing_the_core_does_not_import_the_study_stack():
    code = (
        "import sys, dualmpc; print(sorted(m for m in ('xarray', 'matplotlib', 'dask', 'numba') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_unknown_attribute_is_an_attribute_error():
    try:
        dm.no_such_name  # noqa: B018
    except AttributeError as exc:
        assert "no_such_name" in str(exc)
    else:  # pragma: no cover - the assertion below fails
        raise AssertionError("expected AttributeError")


def test_the_constraints_are_exported():
    assert "MPCConstraints" in dm.__all__ and "InfeasibleError" in dm.__all__
    assert dm.MPCConstraints.__module__ == "dualmpc.policies.constraints"
    assert issubclass(dm.InfeasibleError, dm.DualMPCError) and issubclass(dm.InfeasibleError, ValueError)
    assert dm.policies.MPCConstraints is dm.MPCConstraints
