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

:func:`random_system` draws system ``index`` of a documented distribution of random systems
(:class:`SystemDistribution`: spectral radius in [0.8, 1.1], Gaussian ``B`` checked for
controllability, prior offsets relative to ``‖A‖_F`` and ``‖B‖_F``, an input box checked to
stabilise) from its own ``SeedSequence`` stream (docs/sweeps.md, "The many_systems preset"); the ``many_systems`` sweep
preset (:func:`dualmpc.sweep.config.many_systems_preset`) studies K of them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import ConfigError, InvalidTypeError, ShapeError

__all__ = [
    "RANDOM_SYSTEM_STREAM",
    "SYSTEMS",
    "Benchmark",
    "LinearSystem",
    "RandomSystem",
    "SystemDistribution",
    "controllability_ratio",
    "double_integrator",
    "mass_spring_damper",
    "random_system",
    "scalar_gain",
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


def scalar_gain(a: float = 1.0, b: float = 0.5, *, sigma_w2: float = 0.25) -> LinearSystem:
    """The scalar system of the classic unknown-gain dual-control problem, ``x+ = a x + b u + w``.

    ``a`` is known to the preset's prior; ``b`` is its prior mean (the preset draws each episode's true
    ``b`` from the prior, ``N(0.5, 0.5)``; decision D-BAYES-OPTIMAL).
    """
    av = v.scalar("a", a)
    bv = v.scalar("b", b)
    return LinearSystem(A=np.array([[av]]), B=np.array([[bv]]), sigma_w2=sigma_w2, name="scalar_gain")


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
    Sigma0 : tuple of tuples, optional
        An explicit prior covariance instead of ``Sigma0_scale * I_p``.
    steps : int, optional
        Steps ``T`` of the preset's study (default: the paper's 100).
    methods : tuple of str, optional
        Applied methods of the preset's study (default: the paper's).
    true_model : str, optional
        ``study.true_model`` of the preset (default ``"fixed"``).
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
    Sigma0: Matrix | None = None
    steps: int | None = None
    methods: tuple[str, ...] | None = None
    true_model: str | None = None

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
    "scalar_gain": Benchmark(
        name="scalar_gain",
        description="x+ = x + b u + w with an unknown gain b ~ N(0.5, 0.5), a known; T = 20, truth drawn from the "
        "prior; the Bayes-optimal DP (bayes_optimal) is the yardstick",
        make=lambda Ts, s2: scalar_gain(sigma_w2=s2),
        Ts=1.0,
        sigma_w2=0.25,
        Q=((1.0,),),
        R=((1.0,),),
        N=5,
        u_min=(-2.0,),
        u_max=(2.0,),
        A_offset=((0.0,),),
        B_offset=((0.0,),),
        Sigma0_scale=0.5,
        x0=(1.0,),
        # W(Sigma_0) = diag(4e-10, 2), L(Sigma_0) > 0 for alpha < 0.5: half of it (D-PRESET-ALPHA)
        alpha=0.25,
        # a known to within a standard deviation of 1e-5 (the study's belief), b ~ N(0.5, 0.5)
        Sigma0=((1e-10, 0.0), (0.0, 0.5)),
        steps=20,
        methods=("dual", "ce", "oracle", "ce_excite", "thompson", "dual_horizon", "bayes_optimal"),
        true_model="prior",
    ),
}
"""The benchmark registry: name -> :class:`Benchmark` (system, default prior, cost, ``x0``, ``alpha``)."""


# ---- random systems ------------------------------------------------------------------------

RANDOM_SYSTEM_STREAM = 5
"""First spawn-key entry of the random-system streams: ``SeedSequence(seed, spawn_key=(5, index, attempt))``.

The study's noise and policy streams use first entries 0-4 (D-NOISE-STREAMS), so a system drawn
with seed ``s`` never shares a stream with the noise of a study seeded ``s``.
"""


@dataclass(frozen=True)
class SystemDistribution:
    """A documented distribution of random linear systems and the study around each (docs/sweeps.md).

    One draw (:func:`random_system`) of an ``n``-state, ``m``-input system, in this order from its
    generator:

    1. the spectral radius ``rho ~ U[rho_low, rho_high]``;
    2. the eigenvalues: real 1x1 and 2x2 rotation-scaling blocks ``r [[cos phi, -sin phi], [sin phi, cos phi]]``
       filled in from the first state; while two or more states remain a 2x2 block is taken with
       probability ``p_complex`` (``phi ~ U(0, pi)``), else a real eigenvalue ``+-r`` (sign ``+-1``
       with probability 1/2 each); the first block has modulus ``r = rho``, every other
       ``r ~ U[0, rho]``, so the spectral radius is exactly ``rho``;
    3. ``A = U D U'`` with ``D`` that real block-diagonal matrix and ``U`` a Haar-random orthogonal
       matrix (QR of a standard Gaussian matrix, the columns' signs fixed by ``diag(R) > 0``), so
       ``A`` is normal and ``‖A‖_2 = rho``;
    4. ``B`` with i.i.d. ``N(0, b_std^2)`` entries;
    5. the prior mean offsets ``A_offset = offset_scale ‖A‖_F G_A / ‖G_A‖_F`` and
       ``B_offset = offset_scale ‖B‖_F G_B / ‖G_B‖_F`` (``G`` standard Gaussian): Frobenius norms
       exactly ``offset_scale`` times those of ``A`` and ``B``, in a uniformly random direction;
    6. ``x0 = x0_norm g / ‖g‖`` (``g`` standard Gaussian): uniform on the sphere of radius ``x0_norm``.

    A draw is accepted when

    * ``[B, AB, ..., A^{n-1} B]`` has ``sigma_min / sigma_max >= ctrb_tol`` (controllable, and not
      nearly uncontrollable), and
    * the input box ``|u_i| <= u_bound`` is wide enough to stabilise: the noise-free closed loop
      of the true system from ``x0`` with the input clipped to the box reaches
      ``‖x_t‖ <= check_tol ‖x0‖`` within ``check_steps`` steps, both for the infinite-horizon LQR
      gain of ``(Q, R)`` and for the unconstrained ``N``-step receding-horizon gain with ``P = Q``
      (the MPC of the study without its box);

    otherwise it is drawn again from the next attempt's stream, up to ``max_attempts`` times.

    The study around every system: ``Q = I_n``, ``R = r I_m``, ``P = Q``, horizon ``N``, the box
    ``[-u_bound, u_bound]^m``, noise variance ``sigma_w2`` (fixed), prior covariance
    ``Sigma_0 = Sigma0_scale I_p``.

    Attributes
    ----------
    rho_low, rho_high : float
        Range of the spectral radius of ``A`` (default 0.8 .. 1.1: stable and unstable systems).
    p_complex : float
        Probability of a complex-conjugate pair at each block while two or more states remain.
    b_std : float
        Standard deviation of the entries of ``B``.
    offset_scale : float
        Prior mean offsets, relative to ``‖A‖_F`` and ``‖B‖_F``.
    Sigma0_scale : float
        ``Sigma_0 = Sigma0_scale * I``.
    sigma_w2 : float
        Noise variance of every system.
    r : float
        ``R = r I_m``.
    N : int
        MPC horizon.
    u_bound : float
        Input box half-width.
    x0_norm : float
        ``‖x0‖``.
    ctrb_tol, check_steps, check_tol, max_attempts
        The acceptance rule above.
    """

    rho_low: float = 0.8
    rho_high: float = 1.1
    p_complex: float = 0.5
    b_std: float = 0.3
    offset_scale: float = 0.3
    Sigma0_scale: float = 0.1
    sigma_w2: float = 5e-4
    r: float = 0.1
    N: int = 3
    u_bound: float = 5.0
    x0_norm: float = 1.0
    ctrb_tol: float = 1e-2
    check_steps: int = 200
    check_tol: float = 1e-3
    max_attempts: int = 100

    def __post_init__(self) -> None:
        lo = v.scalar("rho_low", self.rho_low, low=0.0)
        v.scalar("rho_high", self.rho_high, low=lo)
        v.scalar("p_complex", self.p_complex, low=0.0, high=1.0)
        for name in ("b_std", "Sigma0_scale", "sigma_w2", "r", "u_bound", "x0_norm", "ctrb_tol", "check_tol"):
            v.scalar(name, getattr(self, name), low=0.0, low_open=True)
        v.scalar("offset_scale", self.offset_scale, low=0.0)
        v.integer("N", self.N, low=1)
        v.integer("check_steps", self.check_steps, low=1)
        v.integer("max_attempts", self.max_attempts, low=1)


@dataclass(frozen=True, eq=False)
class RandomSystem:
    """One draw of a :class:`SystemDistribution`: the true system and the study around it.

    Attributes
    ----------
    seed, index, attempt : int
        The draw came from ``SeedSequence(seed, spawn_key=(RANDOM_SYSTEM_STREAM, index, attempt))``;
        ``attempt`` is the first accepted one.
    system : LinearSystem
        The true system (named ``"random_<n>x<m>_<seed>_<index>"``).
    rho : float
        The drawn spectral radius of ``A``.
    eigenvalues : ndarray, shape (n,)
        The drawn eigenvalues of ``A`` (complex).
    A_offset, B_offset : ndarray
        Prior mean ``[A + A_offset, B + B_offset]``.
    Sigma0_scale : float
        ``Sigma_0 = Sigma0_scale * I_p``.
    Q, R : ndarray
        ``I_n`` and ``r I_m``.
    N : int
        Horizon.
    u_min, u_max : ndarray, shape (m,)
        The input box.
    x0 : ndarray, shape (n,)
        Initial state.
    """

    seed: int
    index: int
    attempt: int
    system: LinearSystem
    rho: float
    eigenvalues: NDArray[np.complex128]
    A_offset: NDArray[np.float64]
    B_offset: NDArray[np.float64]
    Sigma0_scale: float
    Q: NDArray[np.float64]
    R: NDArray[np.float64]
    N: int
    u_min: NDArray[np.float64]
    u_max: NDArray[np.float64]
    x0: NDArray[np.float64]

    @property
    def n(self) -> int:
        """State dimension."""
        return self.system.n

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.system.m


def _haar_orthogonal(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    Qm, Rm = np.linalg.qr(rng.standard_normal((n, n)))
    return Qm * np.where(np.diag(Rm) < 0.0, -1.0, 1.0)


def _draw_A(
    rng: np.random.Generator, n: int, dist: SystemDistribution
) -> tuple[float, NDArray[np.float64], NDArray[np.complex128]]:
    rho = float(rng.uniform(dist.rho_low, dist.rho_high))
    D = np.zeros((n, n))
    eig: list[complex] = []
    i = 0
    while i < n:
        r = rho if i == 0 else float(rng.uniform(0.0, rho))
        if n - i >= 2 and rng.uniform() < dist.p_complex:
            phi = float(rng.uniform(0.0, np.pi))
            c, s = r * np.cos(phi), r * np.sin(phi)
            D[i : i + 2, i : i + 2] = [[c, -s], [s, c]]
            eig += [complex(c, s), complex(c, -s)]
            i += 2
        else:
            lam = r if rng.uniform() < 0.5 else -r
            D[i, i] = lam
            eig.append(complex(lam, 0.0))
            i += 1
    U = _haar_orthogonal(rng, n)
    return rho, U @ D @ U.T, np.array(eig)


def _scaled_direction(rng: np.random.Generator, shape: tuple[int, ...], norm: float) -> NDArray[np.float64]:
    g = rng.standard_normal(shape)
    return norm * g / np.linalg.norm(g)


def controllability_ratio(A: ArrayLike, B: ArrayLike) -> float:
    """``sigma_min / sigma_max`` of the controllability matrix ``[B, AB, ..., A^{n-1} B]`` (0: uncontrollable).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)

    Returns
    -------
    float
    """
    Aa = v.array("A", A, (None, None), batch=False)
    n = Aa.shape[0]
    Ba = v.array("B", B, (n, None), batch=False)
    blocks = [Ba]
    for _ in range(n - 1):
        blocks.append(Aa @ blocks[-1])
    s = np.linalg.svd(np.concatenate(blocks, axis=1), compute_uv=False)
    return float(s[-1] / s[0]) if s[0] > 0 else 0.0


def _clipped_loop_converges(
    A: NDArray[np.float64], B: NDArray[np.float64], K: NDArray[np.float64], x0: NDArray[np.float64],
    u_bound: float, steps: int, tol: float,
) -> bool:  # fmt: skip
    x = x0.copy()
    target = tol * float(np.linalg.norm(x0))
    for _ in range(steps):
        x = A @ x + B @ np.clip(-K @ x, -u_bound, u_bound)
        if not np.all(np.isfinite(x)):
            return False
        if np.linalg.norm(x) <= target:
            return True
    return False


def _gains(
    A: NDArray[np.float64], B: NDArray[np.float64], Q: NDArray[np.float64], R: NDArray[np.float64], N: int
) -> list[NDArray[np.float64]]:
    """The infinite-horizon LQR gain and the first gain of the unconstrained N-step problem with P = Q."""
    from scipy.linalg import solve_discrete_are

    out = []
    try:
        Pi = solve_discrete_are(A, B, Q, R)
        out.append(np.linalg.solve(R + B.T @ Pi @ B, B.T @ Pi @ A))
    except (np.linalg.LinAlgError, ValueError):
        out.append(np.full((B.shape[1], A.shape[0]), np.nan))
    P = np.array(Q, dtype=np.float64)
    K: NDArray[np.float64] = np.zeros((B.shape[1], A.shape[0]))
    for _ in range(N):
        K = np.asarray(np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A), dtype=np.float64)
        P = Q + A.T @ P @ (A - B @ K)
        P = 0.5 * (P + P.T)
    out.append(K)
    return out


def random_system(
    seed: int, index: int, *, n: int, m: int, distribution: SystemDistribution | None = None
) -> RandomSystem:
    """System ``index`` of the random-system distribution with root seed ``seed`` (docs/sweeps.md).

    Attempt ``j`` draws from ``numpy.random.default_rng(SeedSequence(seed, spawn_key=(RANDOM_SYSTEM_STREAM,
    index, j)))``, in the order of :class:`SystemDistribution`, until a draw is accepted; so system
    ``index`` is the same however many systems are drawn, and in whatever order.

    Parameters
    ----------
    seed : int
        Root seed (>= 0).
    index : int
        Which system (>= 0).
    n, m : int
        State and input dimension (>= 1).
    distribution : SystemDistribution, optional
        Default: :class:`SystemDistribution` ``()``.

    Returns
    -------
    RandomSystem

    Raises
    ------
    InvalidTypeError, OutOfRangeError
        For a bad argument, naming it.
    ConfigError
        When no draw of ``max_attempts`` is accepted.
    """
    s = v.integer("seed", seed, low=0)
    i = v.integer("index", index, low=0)
    nn = v.integer("n", n, low=1)
    mm = v.integer("m", m, low=1)
    dist = SystemDistribution() if distribution is None else distribution
    if not isinstance(dist, SystemDistribution):
        raise InvalidTypeError(f"distribution: expected a SystemDistribution, found {type(dist).__name__}")
    Q = np.eye(nn)
    R = dist.r * np.eye(mm)
    for attempt in range(dist.max_attempts):
        rng = np.random.default_rng(np.random.SeedSequence(s, spawn_key=(RANDOM_SYSTEM_STREAM, i, attempt)))
        rho, A, eig = _draw_A(rng, nn, dist)
        B = dist.b_std * rng.standard_normal((nn, mm))
        dA = _scaled_direction(rng, (nn, nn), dist.offset_scale * float(np.linalg.norm(A)))
        dB = _scaled_direction(rng, (nn, mm), dist.offset_scale * float(np.linalg.norm(B)))
        x0 = _scaled_direction(rng, (nn,), dist.x0_norm)
        if controllability_ratio(A, B) < dist.ctrb_tol:
            continue
        gains = _gains(A, B, Q, R, dist.N)
        if not all(
            np.all(np.isfinite(K))
            and _clipped_loop_converges(A, B, K, x0, dist.u_bound, dist.check_steps, dist.check_tol)
            for K in gains
        ):
            continue
        system = LinearSystem(A=A, B=B, sigma_w2=dist.sigma_w2, name=f"random_{nn}x{mm}_{s}_{i}")
        return RandomSystem(
            seed=s, index=i, attempt=attempt, system=system, rho=rho, eigenvalues=eig, A_offset=dA, B_offset=dB,
            Sigma0_scale=dist.Sigma0_scale, Q=Q, R=R, N=dist.N, u_min=-dist.u_bound * np.ones(mm),
            u_max=dist.u_bound * np.ones(mm), x0=x0,
        )  # fmt: skip
    raise ConfigError(
        f"random_system(seed={s}, index={i}, n={nn}, m={mm}): expected an accepted draw within "
        f"max_attempts = {dist.max_attempts}, found none (controllability or the stabilising-box check failed)"
    )
