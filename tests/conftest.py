"""Shared fixtures: the paper's numerical setup (Section "Numerical results") and small helpers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

import dualmpc as dm
from dualmpc.study.config import StudyConfig

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class PaperSetup:
    """The numbers of the paper: double integrator Ts = 0.1, Q = diag(10, 1), R = 1, P = Q, N = 3, ..."""

    system: dm.LinearSystem
    Q: F64
    R: F64
    P: F64
    N: int
    x0: F64
    u_max: float
    cost: dm.MPCCost
    A0: F64
    B0: F64
    theta0: F64
    Sigma0: F64
    sigma_w2: float
    alpha: float
    eps: float

    @property
    def belief0(self) -> dm.Belief:
        return dm.Belief(self.theta0, self.Sigma0, self.system.n)


@pytest.fixture(scope="session")
def paper() -> PaperSetup:
    system = dm.double_integrator(0.1, sigma_w2=5e-4)
    Q = np.diag([10.0, 1.0])
    R = np.eye(1)
    cost = dm.MPCCost(Q=Q, R=R, P=Q, N=3, u_min=[-10.0], u_max=[10.0])
    # the paper's biased prior mean
    A0 = system.A + np.array([[0.5, 0.5], [0.0, 0.25]])
    B0 = system.B + np.array([[0.1], [0.25]])
    theta0 = dm.vec(np.concatenate([A0, B0], axis=1))
    return PaperSetup(
        system=system,
        Q=Q,
        R=R,
        P=Q.copy(),
        N=3,
        x0=np.array([0.4, 0.1]),
        u_max=10.0,
        cost=cost,
        A0=A0,
        B0=B0,
        theta0=theta0,
        Sigma0=np.eye(6),
        sigma_w2=5e-4,
        alpha=1.0,
        eps=0.05,
    )


def _random_spd(rng: np.random.Generator, p: int, *, batch: tuple[int, ...] = (), scale: float = 1.0) -> F64:
    """A random symmetric positive definite matrix with eigenvalues in [0.1, 2] * scale."""
    G = rng.standard_normal((*batch, p, p))
    Qm, _ = np.linalg.qr(G)
    lam = rng.uniform(0.1, 2.0, (*batch, p)) * scale
    S = (Qm * lam[..., None, :]) @ np.swapaxes(Qm, -1, -2)
    return 0.5 * (S + np.swapaxes(S, -1, -2))


@pytest.fixture(scope="session")
def random_spd():
    """``random_spd(rng, p, batch=(), scale=1.0)``: random SPD matrices (eigenvalues in [0.1, 2] * scale)."""
    return _random_spd


def _indefinite_box_qps(rng: np.random.Generator, nb: int, k: int) -> tuple[F64, F64, F64, F64]:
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
