"""Golden digests of the compiled results: a change of any bit of the numbers fails here.

The other kernel tests compare the compiled path with the numpy reference to rounding, which a change of the
arithmetic (another summation order, a fused operation, another factorisation) would pass. These tests hash the
exact bits of seeded results of every compiled entry point: the batch solver ``solve_box_qp(backend="numba")``,
:class:`dualmpc.BoxQPWorkspace` and the closed-loop kernels (through ``run_study``). The digests were recorded with
the code before the compiled box-QP solver was made one family and were unchanged by it.

A deliberate change of the numbers (or another platform's libm, whose ``acos``/``cos`` enter the closed-form
eigenvalues, or BLAS kernels: each entry lists the digests of the platforms it was recorded on) changes them: check the new numbers against the reference path first (``test_kernels.py``), then
print the new digests with ``python -m tests._numba.test_golden`` and replace them here (or, for a new platform
with unchanged code, add them), saying why in the commit.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest

from tests.helpers import numba_cache_dir

os.environ.setdefault("NUMBA_CACHE_DIR", str(numba_cache_dir()))  # as conftest, for `python -m` too
pytest.importorskip("numba")

import dualmpc as dm
from dualmpc.study.config import paper_config
from dualmpc.study.run import run_study
from tests.helpers import indefinite_box_qps, random_spd, three_state_two_input_config

DIVERGENCE_FLAGS = ("diverged_step", "post_diverged_step")
"""Left out of the digests, which were recorded before they existed; no episode of these studies diverges."""

QP_RECORDS = (
    "qp_status_dual",
    "qp_status_dual_eps",
    "qp_gap_dual",
    "qp_gap_dual_eps",
    "qp_nodes_dual",
    "qp_nodes_dual_eps",
)
"""Left out of the digests too (recorded later); these studies' QPs are small enough for the exact paths, so the
records must say: every QP proved (status optimal or global), gap 0, no branch-and-bound nodes."""

QP_FIELDS = ("u", "objective", "status", "path", "kkt", "lambda_min", "iterations", "active")

GOLDEN: dict[str, tuple[str, ...]] = {
    # The solver digests depend on the BLAS kernels OpenBLAS picks for the CPU: the compiled kernels call LAPACK's
    # symmetric eigenvalue routine (through scipy) for lambda_min above three variables, and the test problems are
    # built with numpy's QR. The first digest of each was recorded with OpenBLAS's SkylakeX (AVX-512) kernels, the
    # second on an AMD Zen 5 machine whose OpenBLAS takes other kernels (OPENBLAS_CORETYPE=SkylakeX there gives the
    # first); the study digests are the same on both.
    "solve_box_qp": ("495b203d3ff8cf47a4338701", "81d691510416c4bfa0140428"),
    "workspace": ("a4e40c010f131ad0047aa87a", "37f1bf0eb260c6a8f4c38d53"),
    "study_paper": ("def5a2d7636d7ab475a60c0e",),
    "study_3x2": ("342abe41ca877efbbd2edabd",),
    "study_paper_diverged": ("none",),
    "study_3x2_diverged": ("none",),
    "study_paper_qp_records": ("exact",),
    "study_3x2_qp_records": ("exact",),
}


def _digest(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        if a.dtype == object:  # coordinate labels
            a = a.astype(str)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:24]


def _problems():
    """Seeded convex (some nearly singular) and indefinite problems, k = 1 .. 8, with random warm starts."""
    rng = np.random.default_rng(20_261_218)
    out = []
    for k in range(1, 9):
        H = random_spd(rng, k, batch=(200,), scale=2.0)
        H[:20] -= 0.099 * 2.0 * np.eye(k)  # eigenvalues down to ~0.002
        f = 2.0 * rng.standard_normal((200, k))
        lb, ub = -rng.uniform(0.05, 1.5, (200, k)), rng.uniform(0.05, 1.5, (200, k))
        ws = rng.integers(-1, 2, (200, k))
        out.append((k, (H, f, lb, ub), ws))
        out.append((k, indefinite_box_qps(rng, 100, k), None))
    return out


def digests() -> dict[str, str]:
    """The digests of the current code (the values :data:`GOLDEN` holds)."""
    batch, single = [], []
    for k, args, ws in _problems():
        for kw in ({}, {"compute_lambda_min": False}, {"max_iter": 1}, {"warm_start": ws}):
            if "warm_start" in kw and ws is None:
                continue
            sol = dm.solve_box_qp(*args, backend="numba", on_failure="flag", **kw)
            batch.extend(getattr(sol, name) for name in QP_FIELDS)
        work = dm.BoxQPWorkspace(k, on_failure="flag", compute_lambda_min=True)
        u = np.empty(k)
        for i in range(args[1].shape[0]):
            work.solve(*(np.ascontiguousarray(a[i]) for a in args), out=u, warm_start=work.active if i % 2 else None)
            single.append(np.array([*u, work.objective, work.kkt, work.lambda_min, work.status, work.path,
                                    work.iterations, *work.active]))  # fmt: skip
    out = {"solve_box_qp": _digest(batch), "workspace": _digest(single)}
    for name, cfg in (
        ("study_paper", paper_config().replace(steps=30, episodes=4, methods=["dual", "ce", "oracle", "thompson"])),
        ("study_3x2", three_state_two_input_config(steps=30, episodes=4)),
    ):
        ds = run_study(cfg, backend="numba")
        names = sorted(set(ds.data_vars) - set(DIVERGENCE_FLAGS) - set(QP_RECORDS))
        out[name] = _digest([ds[v].values for v in names] + [ds[c].values for c in sorted(ds.coords)])
        flags = np.concatenate([ds[v].values.ravel() for v in DIVERGENCE_FLAGS])
        out[f"{name}_diverged"] = "none" if np.all(flags == -1) else f"{int(np.sum(flags != -1))} flagged"
        solved = ds["qp_path_dual"].values >= 0
        exact = all(
            np.all(np.isin(ds[f"qp_status_{s}"].values[solved], (dm.STATUS_OPTIMAL, dm.STATUS_GLOBAL)))
            and np.all(ds[f"qp_gap_{s}"].values[solved] == 0.0)
            and np.all(ds[f"qp_nodes_{s}"].values[solved] == 0)
            for s in ("dual", "dual_eps")
        )
        out[f"{name}_qp_records"] = "exact" if exact else "not exact"
    return out


@pytest.fixture(scope="module")
def current() -> dict[str, str]:
    return digests()


@pytest.mark.parametrize("name", list(GOLDEN))
def test_compiled_results_are_the_recorded_bits(name, current):
    assert current[name] in GOLDEN[name], f"{name}: the compiled numbers changed (see the module docstring)"


if __name__ == "__main__":
    for key, value in digests().items():
        print(f'    "{key}": "{value}",')
