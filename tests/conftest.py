"""Shared fixtures: the paper's numerical setup (Section "Numerical results").

Helper functions live in :mod:`tests.helpers`; this file holds fixtures only. It also keys numba's
on-disk cache on a hash of the compiled sources (see ``tests.helpers.numba_cache_dir``): numba's own
cache does not notice an edit to a compiled function that lives in another file than its caller.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

import dualmpc as dm
from tests.helpers import numba_cache_dir
from tests.helpers import random_spd as _random_spd

F64 = NDArray[np.float64]

# before anything imports numba, in this process and in every subprocess a test starts
os.environ.setdefault("NUMBA_CACHE_DIR", str(numba_cache_dir()))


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


@pytest.fixture(scope="session")
def random_spd():
    """``random_spd(rng, p, batch=(), scale=1.0)``: random SPD matrices (eigenvalues in [0.1, 2] * scale)."""
    return _random_spd
