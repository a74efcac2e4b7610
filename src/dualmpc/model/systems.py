"""Linear systems with additive Gaussian noise (paper eq:true_sys), and a small library of benchmarks.

Besides the paper's double integrator (:func:`double_integrator`) the module holds benchmark
systems for studies beyond the paper: a scalar unstable system
(:func:`scalar_unstable`), a two-state, two-input system (:func:`two_input`) and a two-mass
spring-damper chain discretised by a zero-order hold (:func:`mass_spring_damper`).

:data:`SYSTEMS` registers each of them as a :class:`Benchmark`: the system plus a documented
default prior (mean = true matrices + offsets, ``Sigma_0 = Sigma0_scale * I``), MPC cost
(``Q, R, N``, input box), initial state and exploration weight. A registered name is selectable
in a configuration file (``[system] name = "NAME"``) and on the command line
(``dualmpc paper --system NAME``); :func:`dualmpc.study.config.preset_config` turns an entry into a
full :class:`~dualmpc.study.config.StudyConfig`.

For the three new benchmarks ``alpha`` is half of the largest exploration weight that keeps
the dual stage matrix ``L(Sigma_0) = blkdiag(Q, R) - alpha W(Sigma_0)`` (eq:L) positive definite,
rounded down. As ``Sigma_t`` only shrinks (``Sigma_{t+1} <= Sigma_t``), ``W(Sigma_t) <= W(Sigma_0)``
and every dual QP of such a study is strictly convex: the regime the paper's Assumption 5.1 (iii)
asks for, unlike the paper's own ``alpha = 1`` (D-NONCONVEX, D-PRESET-ALPHA).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import ShapeError

__all__ = [
    "SYSTEMS",
    "Benchmark",
    "LinearSystem",
    "double_integrator",
    "mass_spring_damper",
    "scalar_unstable",
    "two_input",
]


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


def scalar_unstable(a: float = 1.2, b: float = 1.0, *, sigma_w2: float = 1e-2) -> LinearSystem:
    """The scalar unstable system ``x_{t+1} = a x_t + b u_t + w_t`` (``n = m = 1``, ``p = 2``).

    Parameters
    ----------
    a : float
        Open-loop pole (default 1.2: unstable).
    b : float
        Input gain (default 1).
    sigma_w2 : float
        Noise variance (default 1e-2).
    """
    av = v.scalar("a", a)
    bv = v.scalar("b", b)
    return LinearSystem(A=np.array([[av]]), B=np.array([[bv]]), sigma_w2=sigma_w2, name="scalar_unstable")


def two_input(*, sigma_w2: float = 1e-3) -> LinearSystem:
    """A two-state, two-input system with one unstable mode and coupled inputs (``p = 8``).

    ``A = [[1.05, 0.1], [0, 0.9]]`` (eigenvalues 1.05 and 0.9), ``B = [[0.1, 0], [0.05, 0.1]]``:
    the first input drives both states, the second only the stable one.

    Parameters
    ----------
    sigma_w2 : float
        Noise variance (default 1e-3).
    """
    A = np.array([[1.05, 0.1], [0.0, 0.9]])
    B = np.array([[0.1, 0.0], [0.05, 0.1]])
    return LinearSystem(A=A, B=B, sigma_w2=sigma_w2, name="two_input")


def mass_spring_damper(
    Ts: float = 0.1,
    *,
    masses: tuple[float, float] = (1.0, 1.0),
    springs: tuple[float, float] = (1.0, 1.0),
    dampers: tuple[float, float] = (0.1, 0.1),
    sigma_w2: float = 1e-4,
) -> LinearSystem:
    """Two masses in a chain (wall - k1, c1 - mass 1 - k2, c2 - mass 2), one force on mass 1 (``n = 4``, ``p = 20``).

    State ``[p1, v1, p2, v2]`` (positions and velocities), input the force ``F`` on mass 1. The
    continuous-time model

        m1 dv1/dt = -k1 p1 - c1 v1 + k2 (p2 - p1) + c2 (v2 - v1) + F
        m2 dv2/dt = -k2 (p2 - p1) - c2 (v2 - v1)

    is discretised exactly for a zero-order hold on ``F`` with sampling time ``Ts``:
    ``[[A, B], [0, I]] = expm([[Ac, Bc], [0, 0]] Ts)`` (scipy.linalg.expm). With the defaults the
    undamped natural frequencies are 0.62 and 1.62 rad/s, lightly damped.

    Parameters
    ----------
    Ts : float
        Sampling time (> 0).
    masses, springs, dampers : (float, float)
        ``(m1, m2) > 0``, ``(k1, k2) >= 0``, ``(c1, c2) >= 0``.
    sigma_w2 : float
        Noise variance (default 1e-4).
    """
    from scipy.linalg import expm

    ts = v.scalar("Ts", Ts, low=0.0, low_open=True)
    m1, m2 = (v.scalar(f"masses[{i}]", x, low=0.0, low_open=True) for i, x in enumerate(masses))
    k1, k2 = (v.scalar(f"springs[{i}]", x, low=0.0) for i, x in enumerate(springs))
    c1, c2 = (v.scalar(f"dampers[{i}]", x, low=0.0) for i, x in enumerate(dampers))
    Ac = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-(k1 + k2) / m1, -(c1 + c2) / m1, k2 / m1, c2 / m1],
            [0.0, 0.0, 0.0, 1.0],
            [k2 / m2, c2 / m2, -k2 / m2, -c2 / m2],
        ]
    )
    Bc = np.array([[0.0], [1.0 / m1], [0.0], [0.0]])
    aug = np.zeros((5, 5))
    aug[:4, :4] = Ac
    aug[:4, 4:] = Bc
    Md = expm(aug * ts)
    return LinearSystem(A=Md[:4, :4], B=Md[:4, 4:], sigma_w2=sigma_w2, name="mass_spring_damper")


Matrix = tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class Benchmark:
    """A registered benchmark: the true system and the default study around it.

    Attributes
    ----------
    name : str
        The registry key (also the system's name in results).
    description : str
        One line for listings.
    make : callable
        ``make(Ts, sigma_w2) -> LinearSystem``; ``Ts`` matters only for sampled continuous-time
        models (the double integrator, the mass-spring-damper), elsewhere it labels the time axis.
    Ts, sigma_w2 : float
        Sampling time and noise variance of the preset.
    Q, R : tuple of tuples
        MPC weights; ``P = Q`` (the paper's choice).
    N : int
        Horizon.
    u_min, u_max : tuple of float
        Input box.
    A_offset, B_offset : tuple of tuples
        Prior mean ``[A* + A_offset, B* + B_offset]``.
    Sigma0_scale : float
        Prior covariance ``Sigma_0 = Sigma0_scale * I_p``.
    x0 : tuple of float
        Initial state.
    alpha : float
        Exploration weight of the dual MPC.
    """

    name: str
    description: str
    make: Callable[[float, float], LinearSystem]
    Ts: float
    sigma_w2: float
    Q: Matrix
    R: Matrix
    N: int
    u_min: tuple[float, ...]
    u_max: tuple[float, ...]
    A_offset: Matrix
    B_offset: Matrix
    Sigma0_scale: float
    x0: tuple[float, ...]
    alpha: float

    def system(self, Ts: float | None = None, sigma_w2: float | None = None) -> LinearSystem:
        """The true system, with the preset's ``Ts`` and ``sigma_w2`` unless given."""
        return self.make(self.Ts if Ts is None else Ts, self.sigma_w2 if sigma_w2 is None else sigma_w2)


SYSTEMS: dict[str, Benchmark] = {
    "double_integrator": Benchmark(
        name="double_integrator",
        description="the paper's double integrator (Ts = 0.1, every paper default; alpha = 1, non-convex early on)",
        make=lambda Ts, s2: double_integrator(Ts, sigma_w2=s2),
        Ts=0.1,
        sigma_w2=5e-4,
        Q=((10.0, 0.0), (0.0, 1.0)),
        R=((1.0,),),
        N=3,
        u_min=(-10.0,),
        u_max=(10.0,),
        A_offset=((0.5, 0.5), (0.0, 0.25)),
        B_offset=((0.1,), (0.25,)),
        Sigma0_scale=1.0,
        x0=(0.4, 0.1),
        alpha=1.0,
    ),
    "scalar_unstable": Benchmark(
        name="scalar_unstable",
        description="x+ = 1.2 x + u + w; the prior believes a stable plant with half the gain",
        make=lambda Ts, s2: scalar_unstable(sigma_w2=s2),
        Ts=1.0,
        sigma_w2=1e-2,
        Q=((1.0,),),
        R=((0.1,),),
        N=5,
        u_min=(-2.0,),
        u_max=(2.0,),
        # prior mean a = 0.8 (stable), b = 0.5
        A_offset=((-0.4,),),
        B_offset=((-0.5,),),
        Sigma0_scale=0.25,
        x0=(1.0,),
        # W(Sigma_0) = 25 I, L(Sigma_0) > 0 for alpha < 0.004
        alpha=0.002,
    ),
    "two_input": Benchmark(
        name="two_input",
        description="2 states, 2 coupled inputs, one unstable mode (eigenvalues 1.05, 0.9)",
        make=lambda Ts, s2: two_input(sigma_w2=s2),
        Ts=0.1,
        sigma_w2=1e-3,
        Q=((1.0, 0.0), (0.0, 1.0)),
        R=((0.1, 0.0), (0.0, 0.1)),
        N=3,
        u_min=(-1.0, -1.0),
        u_max=(1.0, 1.0),
        A_offset=((-0.1, 0.05), (0.0, 0.1)),
        B_offset=((0.05, 0.0), (0.0, -0.05)),
        Sigma0_scale=0.05,
        x0=(1.0, -0.5),
        # W(Sigma_0) = 100 I, L(Sigma_0) > 0 for alpha < 0.001
        alpha=5e-4,
    ),
    "mass_spring_damper": Benchmark(
        name="mass_spring_damper",
        description="two masses, springs and dampers in a chain, force on mass 1 (ZOH, Ts = 0.1; 4 states)",
        make=lambda Ts, s2: mass_spring_damper(Ts, sigma_w2=s2),
        Ts=0.1,
        sigma_w2=1e-4,
        Q=((1.0, 0.0, 0.0, 0.0), (0.0, 0.1, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 0.1)),
        R=((0.1,),),
        N=5,
        u_min=(-1.0,),
        u_max=(1.0,),
        # the coupling spring's effect on the velocities misjudged by 0.02 per step, the input gain by 50 %
        A_offset=((0.0, 0.0, 0.0, 0.0), (-0.02, 0.0, 0.02, 0.0), (0.0, 0.0, 0.0, 0.0), (0.02, 0.0, -0.02, 0.0)),
        B_offset=((0.0,), (0.05,), (0.0,), (0.0,)),
        Sigma0_scale=0.01,
        x0=(0.5, 0.0, -0.5, 0.0),
        # W(Sigma_0) = 400 I, L(Sigma_0) > 0 for alpha < 2.5e-4
        alpha=1e-4,
    ),
}
"""The benchmark registry: name -> :class:`Benchmark` (system, default prior, cost, ``x0``, ``alpha``)."""
