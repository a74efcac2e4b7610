"""Helpers shared by the tests (imported as ``tests.helpers``; conftest holds fixtures only)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from dualmpc.study.config import StudyConfig

F64 = NDArray[np.float64]

SRC = Path(__file__).resolve().parents[1] / "src" / "dualmpc"


def numba_cache_dir() -> Path:
    """A numba cache folder keyed on a hash of every compiled source file (``dualmpc/_numba/*.py``).

    numba's cache checks the time stamp of the file of the function it loads, not of the functions that
    one calls in other files, so after an edit of a shared compiled helper it could load a stale caller.
    A folder per source hash makes every edit compile afresh.
    """
    import dualmpc

    root = Path(dualmpc.__file__).resolve().parent / "_numba"
    digest = hashlib.sha256()
    for f in sorted(root.glob("*.py")):
        digest.update(f.name.encode())
        digest.update(f.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dualmpc-numba"
    return base / digest.hexdigest()[:16]


def random_spd(rng: np.random.Generator, p: int, *, batch: tuple[int, ...] = (), scale: float = 1.0) -> F64:
    """A random symmetric positive definite matrix with eigenvalues in [0.1, 2] * scale."""
    G = rng.standard_normal((*batch, p, p))
    Qm, _ = np.linalg.qr(G)
    lam = rng.uniform(0.1, 2.0, (*batch, p)) * scale
    S = (Qm * lam[..., None, :]) @ np.swapaxes(Qm, -1, -2)
    return 0.5 * (S + np.swapaxes(S, -1, -2))


def indefinite_box_qps(rng: np.random.Generator, nb: int, k: int) -> tuple[F64, F64, F64, F64]:
    """nb random symmetric (mostly indefinite) box QPs of size k with finite bounds."""
    G = rng.standard_normal((nb, k, k))
    H = 0.5 * (G + np.swapaxes(G, -1, -2)) + rng.uniform(-1.0, 1.0, (nb, 1, 1)) * np.eye(k)
    f = rng.standard_normal((nb, k))
    lb = -rng.uniform(0.1, 1.0, (nb, k))
    ub = rng.uniform(0.1, 1.0, (nb, k))
    return H, f, lb, ub


def daqp_box_qp(H: F64, f: F64, lb: F64, ub: F64) -> F64:
    """DAQP's minimiser of one box QP (the tests' independent solver; DAQP exit flag 1 = optimal).

    ``primal_tol = 1e-10``: with DAQP's default 1e-6 a near-degenerate bound can be left violated by
    ~1e-6 (bench/boxqp.py), which would fail the tests' 1e-8 comparisons.
    """
    import daqp

    k = f.shape[0]
    x, _fval, exitflag, _info = daqp.solve(
        np.ascontiguousarray(H, dtype=np.float64), np.ascontiguousarray(f, dtype=np.float64), np.zeros((0, k)),
        np.array(ub, dtype=np.float64), np.array(lb, dtype=np.float64), np.zeros(k, np.int32), primal_tol=1e-10,
    )  # fmt: skip
    assert exitflag == 1, exitflag
    return np.asarray(x)


def three_state_two_input_config(**study: object) -> StudyConfig:
    """A 3-state, 2-input system with a non-diagonal prior offset (N = 2: four decision variables)."""
    return StudyConfig.from_dict(
        {
            "system": {
                "name": "custom",
                "A": [[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 0.95]],
                "B": [[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]],
                "sigma_w2": 1e-3,
                "Ts": 0.1,
            },
            "cost": {
                "Q": np.eye(3).tolist(),
                "R": np.eye(2).tolist(),
                "N": 2,
                "u_min": [-1.0, -2.0],
                "u_max": [1.0, 2.0],
            },
            "prior": {
                "A_offset": (0.1 * np.eye(3)).tolist(),
                "B_offset": [[0.0, 0.1], [0.0, 0.0], [0.1, 0.0]],
                "Sigma0_scale": 0.5,
            },
            "study": {"x0": [1.0, 0.0, -0.5], **study},
        }
    )


def live_processes(*, group: int | None = None, parent: int | None = None) -> list[int]:
    """PIDs of live (not zombie) processes in process group ``group`` or with parent ``parent``, read from /proc."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:  # ended meanwhile
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) ": state, ppid, pgrp, ...
        state, ppid, pgrp = fields[0], int(fields[1]), int(fields[2])
        if state in ("Z", "X"):
            continue
        if (group is not None and pgrp == group) or (parent is not None and ppid == parent):
            found.append(int(entry.name))
    return found


def child_env() -> dict[str, str]:
    """The environment of a ``python -m dualmpc`` subprocess: this checkout's sources first on the path."""
    env = dict(os.environ)
    src = str(SRC.parent)
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def default_sigint() -> None:
    """``preexec_fn`` of a child that must get Python's usual Ctrl-C (a background shell job starts it ignored)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


_WARMED: list[bool] = []


def warm_compiled_kernels() -> None:
    """Compile (or load from the cache) the kernels a ``dualmpc paper`` or ``dualmpc sweep`` child will run.

    A child that has to compile them first (a fresh environment: 1-2 minutes) cannot react to a signal while
    LLVM compiles, and its first unit file comes late; tests that time a child's reaction warm the cache first
    (once per session: the children share it through ``NUMBA_CACHE_DIR``). The summary form at this size runs
    the closed-loop, post-learning, summary and rank kernels.
    """
    import subprocess
    import sys
    import tempfile

    if _WARMED:
        return
    with tempfile.TemporaryDirectory() as out:
        args = ["paper", "--episodes", "3000", "--steps", "30", "--backend", "numba", "--no-figures", "--out", out]
        done = subprocess.run(
            [sys.executable, "-m", "dualmpc", *args], capture_output=True, text=True, env=child_env(), timeout=900
        )
    assert done.returncode == 0, done.stderr
    _WARMED.append(True)
