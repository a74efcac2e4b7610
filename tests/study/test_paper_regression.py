"""The paper's default study is a fixed point: its numbers, stored once, may not move.

``tests/data/paper_reference.npz`` holds every variable of ``dualmpc paper`` on its built-in defaults (seed 0,
E = 20, T = 100, alpha = 1; the numpy reference path, which ``backend="auto"`` runs at this size) as computed at
commit fe78d5a, apart from ``Sigma``/``theta_hat`` (``tr_Sigma`` and ``E_par`` stand for them), the noise and the
rounding-level KKT residuals. Integer codes (solver paths, SQP counters) must be equal; floats agree to 1e-12
relative (the stored run and this one are bit-identical on the machine that stored it; the tolerance leaves room
only for a different BLAS build's rounding, three orders below any number the report prints). ``G`` (eq. (25)) is
the norm of a difference of two nearly equal inputs over ``eps ||Sigma||_F``: the inputs' 1e-12 becomes
``1e-12 (|u_dual| + |u_dual_eps|) / |u_dual_eps - u_dual|`` relative in ``G``, its tolerance (on OpenBLAS's
Haswell/Zen kernels, where the stored run's SkylakeX bits are not reproduced, ``G`` moves by up to 1e-10
relative where the two inputs agree to a few digits; every other float stays within 1e-12).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dualmpc.study.config import paper_config
from dualmpc.study.run import run_study

REFERENCE = Path(__file__).resolve().parents[1] / "data" / "paper_reference.npz"


@pytest.fixture(scope="module")
def paper_run():
    return run_study(paper_config())


def test_paper_defaults_are_unchanged():
    cfg = paper_config()
    assert (cfg.study.episodes, cfg.study.steps, cfg.study.seed, cfg.study.alpha) == (20, 100, 0, 1.0)


def test_the_paper_study_reproduces_its_stored_numbers(paper_run):
    ref = np.load(REFERENCE)
    assert len(ref.files) >= 40
    for name in ref.files:
        got, want = paper_run[name].values, ref[name]
        assert got.shape == want.shape, name
        if np.issubdtype(want.dtype, np.integer):
            np.testing.assert_array_equal(got, want, err_msg=name)
        elif name == "G":  # a difference quotient: the inputs' 1e-12, carried through eq. (25)
            ud, ue = ref["u_dual"][..., 0], ref["u_dual_eps"][..., 0]
            amplify = (np.abs(ud) + np.abs(ue)) / np.maximum(np.abs(ue - ud), 1e-300)
            tol = 1e-12 + 1e-12 * (1.0 + amplify) * np.abs(want)
            ok = np.isnan(got) == np.isnan(want)
            assert ok.all(), name
            fin = np.isfinite(want)
            assert np.all(np.abs(got - want)[fin] <= tol[fin]), (name, float(np.max((np.abs(got - want) / tol)[fin])))
        else:
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=name)
    assert float(paper_run["kkt_max"].max()) <= 1e-10  # every QP of the run certified (D-CERTIFIED)
