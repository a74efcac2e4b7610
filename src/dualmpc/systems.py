"""Linear systems with additive Gaussian noise (paper eq:true_sys)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _validate as v
from .exceptions import ShapeError

__all__ = ["LinearSystem", "double_integrator"]


@dataclass(frozen=True, eq=False)
class LinearSystem:
    """The true system ``x_{t+1} = A x_t + B u_t + w_t``, ``w_t ~ N(0, sigma_w2 I_n)`` (eq:true_sys).

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix ``A*``.
    B : array_like, shape (n, m)
        Input matrix ``B*``.
    sigma_w2 : float
        Noise variance ``sigma_w^2 > 0``.
    name : str, optional
        A label used in results and reports.
    """

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    sigma_w2: float
    name: str = field(default="system")

    def __post_init__(self) -> None:
        A = v.array("A", self.A, (None, None), batch=False)
        n = A.shape[0]
        if A.shape != (n, n):
            raise ShapeError(f"A: expected a square matrix (n, n), found shape {A.shape}")
        B = v.array("B", self.B, (n, None), batch=False)
        if B.shape[1] < 1 or n < 1:
            raise ShapeError(f"B: expected shape ({n}, m) with m >= 1, found {B.shape}")
        s2 = v.scalar("sigma_w2", self.sigma_w2, low=0.0, low_open=True)
        A.setflags(write=False)
        B.setflags(write=False)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "sigma_w2", s2)

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        """Input dimension."""
        return int(self.B.shape[1])

    @property
    def d(self) -> int:
        """Dimension of ``z = [x; u]``, ``n + m``."""
        return self.n + self.m

    @property
    def p(self) -> int:
        """Number of parameters, ``n (n + m)``."""
        return self.n * self.d

    @property
    def Theta(self) -> NDArray[np.float64]:
        """``[A B]``, shape (n, n + m)."""
        return np.concatenate([self.A, self.B], axis=1)

    @property
    def theta(self) -> NDArray[np.float64]:
        """``vec([A B])`` (column-wise), shape (n (n + m),)."""
        return np.ascontiguousarray(self.Theta.T).reshape(-1)

    def step(self, x: ArrayLike, u: ArrayLike, w: ArrayLike | None = None) -> NDArray[np.float64]:
        """Propagate a batch of states one step.

        Parameters
        ----------
        x : array_like, shape (..., n)
        u : array_like, shape (..., m)
        w : array_like, shape (..., n), optional
            Noise sample; zero when omitted.

        Returns
        -------
        ndarray, shape (..., n)
            ``A x + B u + w`` (eq:true_sys), broadcast over the leading dimensions.
        """
        xa = v.array("x", x, (self.n,))
        ua = v.array("u", u, (self.m,))
        out = xa @ self.A.T + ua @ self.B.T
        if w is not None:
            out = out + v.array("w", w, (self.n,))
        return out

    def sample_noise(self, rng: np.random.Generator, shape: tuple[int, ...]) -> NDArray[np.float64]:
        """Draw ``w`` of shape ``shape + (n,)`` from ``N(0, sigma_w2 I)`` with the given generator."""
        return np.sqrt(self.sigma_w2) * rng.standard_normal((*shape, self.n))


def double_integrator(Ts: float = 0.1, *, sigma_w2: float = 5e-4) -> LinearSystem:
    """The paper's double integrator: ``A = [[1, Ts], [0, 1]]``, ``B = [[Ts^2/2], [Ts]]``.

    Parameters
    ----------
    Ts : float
        Sampling time (> 0); the paper uses 0.1.
    sigma_w2 : float
        Noise variance; the paper uses 5e-4.
    """
    ts = v.scalar("Ts", Ts, low=0.0, low_open=True)
    A = np.array([[1.0, ts], [0.0, 1.0]])
    B = np.array([[0.5 * ts**2], [ts]])
    return LinearSystem(A=A, B=B, sigma_w2=sigma_w2, name="double_integrator")
