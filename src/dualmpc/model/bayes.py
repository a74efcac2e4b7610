"""The Bayes-optimal dual controller of the scalar unknown-gain problem, by dynamic programming.

The problem (:class:`ScalarGainProblem`): ``x+ = a x + b u + w`` with ``a`` known, the gain ``b ~ N(mu, s2)``
unknown (Gaussian prior), ``w ~ N(0, sigma_w2)``, a finite input box ``u_min <= u <= u_max``, horizon ``T`` and
cost ``sum_{t<T} (q x_t^2 + r u_t^2) + q_T x_T^2``. The information state is ``(x, mu, s2)``; after ``u`` and
``x+`` the posterior is ``s2+ = 1 / (1/s2 + u^2/sigma_w2)`` (deterministic) and
``mu+ = mu + s2 u (x+ - a x - mu u) / (sigma_w2 + s2 u^2)``, and ``x+ ~ N(a x + mu u, sigma_w2 + s2 u^2)``
before it is seen. :func:`solve_bayes_dp` runs the Bellman recursion

    ``V_T = q_T x^2``,  ``V_t(x, mu, s2) = min_u [q x^2 + r u^2 + E V_{t+1}(x+, mu+, s2+)]``

backward on a grid (:class:`DPGrid`); ``V_0`` at the prior is the Bayes risk (expected over ``b`` from the prior
and over the noise) of the optimal dual controller, which probes (excites to learn ``b``) exactly as much as it
pays.

Numerical choices
-----------------
Grid
    ``x`` uniform on ``[-x_max, x_max]``, ``mu`` uniform on ``[mu_min, mu_max]``, ``s2`` uniform in ``log s2`` on
    ``[s2_min, s2_max]`` (the variance only shrinks, by factors, so a log grid spends its nodes evenly over the
    learning).
Interpolation (:func:`dualmpc._numba.bayes.interp`)
    Tensor product of a Catmull-Rom cubic in ``x``, a Catmull-Rom cubic in ``mu`` and linear interpolation in
    ``log s2``. In the two end intervals of a cubic axis the missing neighbour is the quadratic through the
    three end nodes, so each cubic axis reproduces quadratics exactly; with a known gain ``V_t`` is quadratic
    in ``x`` and the DP meets the Riccati recursion to rounding (the Riccati test). Linear in ``log s2`` keeps
    the interpolant monotone in the variance and costs two nodes instead of four per evaluation.
Outside the grid
    ``x``: quadratic extrapolation through the three end nodes (exact for the quadratic growth of ``V`` in
    ``x``; clamping would make far states look cheap and the controller stop regulating near the edge).
    ``mu`` and ``s2``: clamped to the grid (the value varies slowly there; in particular below ``s2_min`` the
    gain is taken as known to within ``s2_min``). The grid must hold the states the closed loop visits for
    its numbers to mean anything; :func:`refinement_study` measures what the grid costs.
Expectation
    Gauss-Hermite quadrature with ``n_quad`` nodes over the standardised ``x+``
    (:func:`numpy.polynomial.hermite_e.hermegauss`, weights normalised to one): exact for polynomials of degree
    ``2 n_quad - 1`` in the standardised ``x+``, so for the quadratic known-gain value from ``n_quad = 2`` on.
Minimisation over ``u`` (:func:`dualmpc._numba.bayes.minimise`)
    The best of ``n_u`` evenly spaced inputs on the box (ends included), then golden-section search on the two
    grid cells around it until the bracket is shorter than ``u_tol``; the refined input is kept only if it is
    no worse than the best grid input. The objective is not convex in ``u`` (probing makes it bimodal), hence
    the grid first; the refinement is exact to ``u_tol`` when the minimiser's basin is wider than a grid cell.
    The DP tables use the same minimisation at every grid node; :meth:`BayesDPSolution.policy` uses it at the
    actual state with the interpolated ``V_{t+1}``.

The compiled kernels are :mod:`dualmpc._numba.bayes` (numba is imported on first use); the work of each
backward step is split over threads by :func:`dualmpc._runtime.run_split`, and no number depends on the split.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc._runtime import default_threads, run_split
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError

__all__ = [
    "BayesDPSolution",
    "BayesSimulation",
    "DPGrid",
    "RefinementStudy",
    "ScalarGainProblem",
    "cautious_input",
    "ce_input",
    "lqr_riccati",
    "refinement_study",
    "riccati_cost",
    "simulate_bayes_policy",
    "solve_bayes_dp",
]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ScalarGainProblem:
    """The scalar unknown-gain problem (module docstring).

    Parameters
    ----------
    a : float
        Known state coefficient.
    sigma_w2 : float
        Process-noise variance, ``> 0``.
    q : float
        Stage state weight, ``>= 0``.
    r : float
        Input weight, ``> 0``.
    q_T : float
        Terminal state weight, ``>= 0``.
    u_min, u_max : float
        Finite input bounds, ``u_min < u_max``.
    T : int
        Horizon (number of inputs), ``>= 1``.

    Raises
    ------
    InvalidTypeError, NonFiniteError, OutOfRangeError
        A bad field, named in the message.
    """

    a: float
    sigma_w2: float
    q: float
    r: float
    q_T: float
    u_min: float
    u_max: float
    T: int

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "a", v.scalar("a", self.a))
        set_(self, "sigma_w2", v.scalar("sigma_w2", self.sigma_w2, low=0.0, low_open=True))
        set_(self, "q", v.scalar("q", self.q, low=0.0))
        set_(self, "r", v.scalar("r", self.r, low=0.0, low_open=True))
        set_(self, "q_T", v.scalar("q_T", self.q_T, low=0.0))
        set_(self, "u_min", v.scalar("u_min", self.u_min))
        set_(self, "u_max", v.scalar("u_max", self.u_max, low=self.u_min, low_open=True))
        set_(self, "T", v.integer("T", self.T, low=1))


@dataclass(frozen=True)
class DPGrid:
    """The grid of the information state and the numerical settings of the DP (module docstring).

    Parameters
    ----------
    x_max : float
        The ``x`` grid is ``n_x`` evenly spaced points on ``[-x_max, x_max]``, ``x_max > 0``.
    n_x : int
        ``>= 4`` (a cubic needs four nodes).
    mu_min, mu_max : float
        Range of the gain's mean, ``mu_min < mu_max``.
    n_mu : int
        ``>= 4``.
    s2_min, s2_max : float
        Range of the gain's variance, ``0 < s2_min < s2_max``, evenly spaced in ``log s2``.
    n_s2 : int
        ``>= 2``.
    n_u : int
        Inputs of the grid search over the box, ``>= 3``.
    n_quad : int
        Gauss-Hermite nodes, ``>= 2``.
    u_tol : float
        Bracket length at which the golden-section refinement stops, ``> 0``.

    Raises
    ------
    InvalidTypeError, NonFiniteError, OutOfRangeError
        A bad field, named in the message.
    """

    x_max: float
    n_x: int
    mu_min: float
    mu_max: float
    n_mu: int
    s2_min: float
    s2_max: float
    n_s2: int
    n_u: int = 41
    n_quad: int = 10
    u_tol: float = 1e-8

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "x_max", v.scalar("x_max", self.x_max, low=0.0, low_open=True))
        set_(self, "n_x", v.integer("n_x", self.n_x, low=4))
        set_(self, "mu_min", v.scalar("mu_min", self.mu_min))
        set_(self, "mu_max", v.scalar("mu_max", self.mu_max, low=self.mu_min, low_open=True))
        set_(self, "n_mu", v.integer("n_mu", self.n_mu, low=4))
        set_(self, "s2_min", v.scalar("s2_min", self.s2_min, low=0.0, low_open=True))
        set_(self, "s2_max", v.scalar("s2_max", self.s2_max, low=self.s2_min, low_open=True))
        set_(self, "n_s2", v.integer("n_s2", self.n_s2, low=2))
        set_(self, "n_u", v.integer("n_u", self.n_u, low=3))
        set_(self, "n_quad", v.integer("n_quad", self.n_quad, low=2))
        set_(self, "u_tol", v.scalar("u_tol", self.u_tol, low=0.0, low_open=True))

    @property
    def x(self) -> F64:
        """The ``x`` nodes (n_x,)."""
        return np.linspace(-self.x_max, self.x_max, self.n_x)

    @property
    def mu(self) -> F64:
        """The ``mu`` nodes (n_mu,)."""
        return np.linspace(self.mu_min, self.mu_max, self.n_mu)

    @property
    def s2(self) -> F64:
        """The ``s2`` nodes (n_s2,), evenly spaced in ``log s2``."""
        return np.exp(np.linspace(math.log(self.s2_min), math.log(self.s2_max), self.n_s2))

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(n_x, n_mu, n_s2)``."""
        return (self.n_x, self.n_mu, self.n_s2)

    def geometry(self) -> F64:
        """``(x_lo, hx, mu_lo, hmu, log s2_lo, h_log_s2)``: what the kernels read the grid by."""
        ls_lo, ls_hi = math.log(self.s2_min), math.log(self.s2_max)
        return np.array(
            [
                -self.x_max,
                2.0 * self.x_max / (self.n_x - 1),
                self.mu_min,
                (self.mu_max - self.mu_min) / (self.n_mu - 1),
                ls_lo,
                (ls_hi - ls_lo) / (self.n_s2 - 1),
            ]
        )

    def quadrature(self) -> tuple[F64, F64]:
        """Gauss-Hermite nodes and weights of the standard normal, weights summing to one (n_quad,)."""
        z, w = np.polynomial.hermite_e.hermegauss(self.n_quad)
        return np.ascontiguousarray(z), np.ascontiguousarray(w / w.sum())


def _check(obj: object, cls: type, name: str) -> Any:
    if not isinstance(obj, cls):
        raise InvalidTypeError(f"{name}: expected a {cls.__name__}, found {type(obj).__name__}")
    return obj


def _threads(threads: object) -> int:
    if threads is None:
        return default_threads()
    return v.integer("threads", threads, low=1)


def _states(x: ArrayLike, mu: ArrayLike, s2: ArrayLike) -> tuple[F64, F64, F64, tuple[int, ...]]:
    xa, ma, sa = v.array("x", x), v.array("mu", mu), v.array("s2", s2)
    shape = v.batch_shape(x=xa.shape, mu=ma.shape, s2=sa.shape)
    if np.any(sa <= 0.0):
        raise OutOfRangeError(f"s2: expected variances > 0, found {float(np.min(sa)):g}")
    flat = [np.ascontiguousarray(np.broadcast_to(arr, shape), dtype=np.float64).reshape(-1) for arr in (xa, ma, sa)]
    return flat[0], flat[1], flat[2], shape


@dataclass(frozen=True, eq=False)
class BayesDPSolution:
    """The solved DP: value tables and the Bayes-optimal policy (module docstring).

    Attributes
    ----------
    problem : ScalarGainProblem
    grid : DPGrid
    V : ndarray, shape (T+1, n_x, n_mu, n_s2)
        ``V[t]`` is ``V_t`` at the grid nodes (``V[T] = q_T x^2``).
    U : ndarray, shape (T, n_x, n_mu, n_s2)
        The minimising input at each grid node.
    seconds : float
        Wall time of the backward sweep.
    """

    problem: ScalarGainProblem
    grid: DPGrid
    V: F64
    U: F64
    seconds: float = 0.0

    def _step(self, t: object, last: int) -> int:
        return v.integer("t", t, low=0, high=last)

    def value(self, t: int, x: ArrayLike, mu: ArrayLike, s2: ArrayLike) -> F64:
        """``V_t(x, mu, s2)`` interpolated from the table (module docstring), broadcast over the arguments.

        Parameters
        ----------
        t : int
            Stage, ``0 <= t <= T``.
        x, mu, s2 : array_like
            States, means and variances (``s2 > 0``) that broadcast together.

        Returns
        -------
        ndarray
            Of the broadcast shape.

        Raises
        ------
        OutOfRangeError, InvalidTypeError, NonFiniteError, ShapeError
            A bad argument, named in the message.
        """
        from dualmpc._numba import bayes as FK

        step = self._step(t, self.problem.T)
        xf, mf, sf, shape = _states(x, mu, s2)
        out = np.empty(xf.shape[0])
        FK.value_range(self.V[step], xf, mf, sf, self.grid.geometry(), out, 0, xf.shape[0])
        return out.reshape(shape)

    def bellman(
        self, t: int, x: ArrayLike, mu: ArrayLike, s2: ArrayLike, *, threads: int | None = None
    ) -> tuple[F64, F64]:
        """The minimiser and the minimum of the one-step Bellman objective at the actual states.

        ``min_u q x^2 + r u^2 + E V_{t+1}(x+, mu+, s2+)`` with ``V_{t+1}`` interpolated, minimised over the box
        as in the module docstring (to ``grid.u_tol``).

        Parameters
        ----------
        t : int
            Stage, ``0 <= t <= T - 1``.
        x, mu, s2 : array_like
            States, means and variances (``s2 > 0``) that broadcast together.
        threads : int, optional
            Worker threads (default :func:`dualmpc._runtime.default_threads`).

        Returns
        -------
        u, J : ndarray
            Of the broadcast shape: the input and the Bellman value at the state (``J`` at ``t = 0`` and the
            prior is the DP's Bayes risk without interpolation at stage 0).

        Raises
        ------
        OutOfRangeError, InvalidTypeError, NonFiniteError, ShapeError
            A bad argument (``t >= T`` included), named in the message.
        """
        from dualmpc._numba import bayes as FK

        step = self._step(t, self.problem.T - 1)
        xf, mf, sf, shape = _states(x, mu, s2)
        k = _threads(threads)
        n = xf.shape[0]
        out_u, out_j = np.empty(n), np.empty(n)
        p, g = self.problem, self.grid
        geo, prob = g.geometry(), _prob(p)
        z, w = g.quadrature()
        Vn = self.V[step + 1]

        def work(i0: int, i1: int) -> None:
            FK.policy_range(Vn, xf, mf, sf, geo, prob, z, w, p.u_min, p.u_max, g.n_u, g.u_tol, out_u, out_j, i0, i1)

        run_split(work, n, k, block=256)
        return out_u.reshape(shape), out_j.reshape(shape)

    def policy(self, t: int, x: ArrayLike, mu: ArrayLike, s2: ArrayLike, *, threads: int | None = None) -> F64:
        """The Bayes-optimal input at stage ``t`` for the states ``x`` and beliefs ``N(mu, s2)`` of the gain.

        The minimiser of :meth:`bellman` (same parameters and errors), in the input box.
        """
        return self.bellman(t, x, mu, s2, threads=threads)[0]


def _prob(p: ScalarGainProblem) -> F64:
    return np.array([p.a, p.sigma_w2, p.q, p.r])


def solve_bayes_dp(problem: ScalarGainProblem, grid: DPGrid, *, threads: int | None = None) -> BayesDPSolution:
    """Backward dynamic programming of the scalar unknown-gain problem on a grid (module docstring).

    Parameters
    ----------
    problem : ScalarGainProblem
    grid : DPGrid
    threads : int, optional
        Worker threads (default :func:`dualmpc._runtime.default_threads`); the numbers do not depend on it.

    Returns
    -------
    BayesDPSolution

    Raises
    ------
    InvalidTypeError
        ``problem`` or ``grid`` of the wrong type.
    OutOfRangeError
        ``threads < 1``.
    """
    from dualmpc._numba import bayes as FK

    p = _check(problem, ScalarGainProblem, "problem")
    g = _check(grid, DPGrid, "grid")
    k = _threads(threads)
    xs, mus, s2s = g.x, g.mu, g.s2
    geo, prob = g.geometry(), _prob(p)
    z, w = g.quadrature()
    V = np.empty((p.T + 1, *g.shape))
    U = np.empty((p.T, *g.shape))
    V[p.T] = p.q_T * xs[:, None, None] ** 2
    total = g.n_x * g.n_mu * g.n_s2
    block = max(64, total // (8 * k))
    t0 = time.perf_counter()
    for t in range(p.T - 1, -1, -1):
        Vn, Vt, Ut = V[t + 1], V[t], U[t]

        def work(i0: int, i1: int, Vn: F64 = Vn, Vt: F64 = Vt, Ut: F64 = Ut) -> None:
            FK.sweep_range(Vn, Vt, Ut, xs, mus, s2s, geo, prob, z, w, p.u_min, p.u_max, g.n_u, g.u_tol, i0, i1)

        run_split(work, total, k, block=block)
    seconds = time.perf_counter() - t0
    V.setflags(write=False)
    U.setflags(write=False)
    return BayesDPSolution(problem=p, grid=g, V=V, U=U, seconds=seconds)


def lqr_riccati(problem: ScalarGainProblem, *, b: ArrayLike) -> tuple[F64, F64]:
    """The finite-horizon Riccati recursion with a known gain ``b`` and no input bounds.

    ``p_T = q_T``, ``p_t = q + a^2 p_{t+1} - (a b p_{t+1})^2 / (r + b^2 p_{t+1})``; the optimal input is
    ``u_t = -k_t x_t`` with ``k_t = a b p_{t+1} / (r + b^2 p_{t+1})``.

    Parameters
    ----------
    problem : ScalarGainProblem
        Its bounds are ignored.
    b : array_like
        The gain (any shape: the recursion runs for each entry).

    Returns
    -------
    p : ndarray, shape (T+1, *b.shape)
    k : ndarray, shape (T, *b.shape)

    Raises
    ------
    InvalidTypeError, NonFiniteError
        A bad argument, named in the message.
    """
    pr = _check(problem, ScalarGainProblem, "problem")
    ba = v.array("b", b)
    return _riccati(pr, ba * ba, pr.a * ba)


def _riccati(p: ScalarGainProblem, b2: F64, ab: F64) -> tuple[F64, F64]:
    """Riccati recursion with ``E b^2 = b2`` and ``a E b = ab`` (the cautious one has ``b2 = mu^2 + s2``)."""
    P = np.empty((p.T + 1, *b2.shape))
    K = np.empty((p.T, *b2.shape))
    P[p.T] = p.q_T
    for t in range(p.T - 1, -1, -1):
        den = p.r + b2 * P[t + 1]
        K[t] = ab * P[t + 1] / den
        P[t] = p.q + p.a * p.a * P[t + 1] - (ab * P[t + 1]) ** 2 / den
    return P, K


def riccati_cost(problem: ScalarGainProblem, x0: float, *, b: float) -> float:
    """The optimal expected cost with the gain ``b`` known and no input bounds: ``p_0 x0^2 + sigma_w2 sum p_t``.

    Parameters
    ----------
    problem : ScalarGainProblem
        Its bounds are ignored.
    x0 : float
        Initial state.
    b : float
        The known gain.

    Returns
    -------
    float
        ``p_0 x0^2 + sigma_w2 sum_{t=1}^{T} p_t`` (:func:`lqr_riccati`).

    Raises
    ------
    InvalidTypeError, NonFiniteError
        A bad argument, named in the message.
    """
    pr = _check(problem, ScalarGainProblem, "problem")
    x = v.scalar("x0", x0)
    P, _ = lqr_riccati(pr, b=v.scalar("b", b))
    return float(P[0] * x * x + pr.sigma_w2 * np.sum(P[1:]))


def ce_input(problem: ScalarGainProblem, t: int, x: ArrayLike, mu: ArrayLike) -> F64:
    """The certainty-equivalent input: the LQR input with ``b = mu`` at stage ``t``, clipped to the box.

    ``clip(-k_t(mu) x, u_min, u_max)`` with ``k_t`` of :func:`lqr_riccati` (the gain of the remaining horizon).

    Parameters
    ----------
    problem : ScalarGainProblem
    t : int
        Stage, ``0 <= t <= T - 1``.
    x, mu : array_like
        States and gain means that broadcast together.

    Returns
    -------
    ndarray
        Of the broadcast shape.
    """
    pr = _check(problem, ScalarGainProblem, "problem")
    step = v.integer("t", t, low=0, high=pr.T - 1)
    xa, ma = v.array("x", x), v.array("mu", mu)
    _, K = _riccati(pr, ma * ma, pr.a * ma)
    return np.asarray(np.clip(-K[step] * xa, pr.u_min, pr.u_max))


def cautious_input(problem: ScalarGainProblem, t: int, x: ArrayLike, mu: ArrayLike, s2: ArrayLike) -> F64:
    """The cautious input: the Riccati input with ``E b^2 = mu^2 + s2`` and no learning, clipped to the box.

    The optimal feedback if the belief ``N(mu, s2)`` never changed:
    ``p_t = q + a^2 p_{t+1} - (a mu p_{t+1})^2 / (r + (mu^2 + s2) p_{t+1})``,
    ``u = clip(-a mu p_{t+1} x / (r + (mu^2 + s2) p_{t+1}), u_min, u_max)``; it damps the input where the gain
    is uncertain instead of probing.

    Parameters
    ----------
    problem : ScalarGainProblem
    t : int
        Stage, ``0 <= t <= T - 1``.
    x, mu, s2 : array_like
        States, gain means and variances that broadcast together.

    Returns
    -------
    ndarray
        Of the broadcast shape.
    """
    pr = _check(problem, ScalarGainProblem, "problem")
    step = v.integer("t", t, low=0, high=pr.T - 1)
    xa, ma, sa = v.array("x", x), v.array("mu", mu), v.array("s2", s2)
    _, K = _riccati(pr, ma * ma + sa, pr.a * ma)
    return np.asarray(np.clip(-K[step] * xa, pr.u_min, pr.u_max))


@dataclass(frozen=True, eq=False)
class BayesSimulation:
    """Closed-loop episodes of :func:`simulate_bayes_policy`.

    Attributes
    ----------
    cost : ndarray, shape (E,)
        Each episode's cost ``sum_t (q x_t^2 + r u_t^2) + q_T x_T^2``.
    x : ndarray, shape (E, T+1)
    u : ndarray, shape (E, T)
    mu, s2 : ndarray, shape (E, T+1)
        The belief over the gain along each episode.
    b : ndarray, shape (E,)
        The true gain of each episode (drawn from the prior).
    """

    cost: F64
    x: F64
    u: F64
    mu: F64
    s2: F64
    b: F64

    @property
    def mean(self) -> float:
        """Mean cost over the episodes."""
        return float(np.mean(self.cost))

    @property
    def stderr(self) -> float:
        """Standard error of :attr:`mean` (sample standard deviation over ``sqrt(E)``)."""
        return float(np.std(self.cost, ddof=1) / math.sqrt(self.cost.shape[0]))


def episode_draws(seed: int, episodes: int, T: int) -> tuple[F64, F64]:
    """Standard-normal draws of each episode: ``xi_b`` (E,) for the gain and ``xi_w`` (E, T) for the noise.

    Episode ``e`` draws from ``default_rng(SeedSequence(seed, spawn_key=(e,)))`` (its ``SeedSequence(seed)``
    child ``e``): first the gain's draw, then the ``T`` noise draws; so an episode's numbers do not depend on
    how many episodes are drawn with it.
    """
    s = v.integer("seed", seed, low=0)
    E = v.integer("episodes", episodes, low=1)
    xi_b = np.empty(E)
    xi_w = np.empty((E, T))
    for e in range(E):
        gen = np.random.default_rng(np.random.SeedSequence(s, spawn_key=(e,)))
        xi_b[e] = gen.standard_normal()
        xi_w[e] = gen.standard_normal(T)
    return xi_b, xi_w


Controller = Callable[[int, F64, F64, F64], F64]
"""``controller(t, x, mu, s2) -> u``: a feedback on the information state, arrays of shape (E,)."""


def simulate_bayes_policy(
    solution: BayesDPSolution,
    x0: float,
    mu0: float,
    s2_0: float,
    episodes: int,
    seed: int,
    *,
    controller: Controller | None = None,
    threads: int | None = None,
) -> BayesSimulation:
    """Monte Carlo of the closed loop: the gain drawn from the prior per episode, the belief updated exactly.

    Episode ``e`` has ``b = mu0 + sqrt(s2_0) xi_b`` and ``w_t = sqrt(sigma_w2) xi_w[t]`` with the draws of
    :func:`episode_draws` (every draw from ``SeedSequence(seed)``'s child ``e``: the same seed gives the same
    episode whatever the number of episodes). The controllers of one seed meet the same gains and noise, so
    their costs are paired.

    Parameters
    ----------
    solution : BayesDPSolution
    x0, mu0, s2_0 : float
        Initial state and prior of the gain (``s2_0 > 0``).
    episodes : int
        ``>= 1``.
    seed : int
        ``>= 0``.
    controller : callable, optional
        ``controller(t, x, mu, s2) -> u`` on arrays of shape (E,), e.g. a closure over :func:`ce_input`;
        default the DP policy :meth:`BayesDPSolution.policy`. Its inputs are applied as returned.
    threads : int, optional
        Worker threads of the DP policy.

    Returns
    -------
    BayesSimulation

    Raises
    ------
    InvalidTypeError, NonFiniteError, OutOfRangeError
        A bad argument, named in the message.
    """
    sol = _check(solution, BayesDPSolution, "solution")
    p = sol.problem
    x_0 = v.scalar("x0", x0)
    m_0 = v.scalar("mu0", mu0)
    s_0 = v.scalar("s2_0", s2_0, low=0.0, low_open=True)
    if controller is not None and not callable(controller):
        raise InvalidTypeError(
            f"controller: expected a callable (t, x, mu, s2) -> u, found {type(controller).__name__}"
        )
    k = _threads(threads)
    xi_b, xi_w = episode_draws(seed, episodes, p.T)
    E = xi_b.shape[0]
    b = m_0 + math.sqrt(s_0) * xi_b
    X = np.empty((E, p.T + 1))
    U = np.empty((E, p.T))
    M = np.empty((E, p.T + 1))
    S = np.empty((E, p.T + 1))
    X[:, 0], M[:, 0], S[:, 0] = x_0, m_0, s_0
    cost = np.zeros(E)
    sw = math.sqrt(p.sigma_w2)
    for t in range(p.T):
        x, mu, s2 = X[:, t], M[:, t], S[:, t]
        if controller is None:
            u = sol.policy(t, x, mu, s2, threads=k)
        else:
            u = v.array("controller output u", controller(t, x.copy(), mu.copy(), s2.copy()), (E,), batch=False)
        U[:, t] = u
        cost += p.q * x * x + p.r * u * u
        xn = p.a * x + b * u + sw * xi_w[:, t]
        den = p.sigma_w2 + s2 * u * u
        M[:, t + 1] = mu + s2 * u * (xn - p.a * x - mu * u) / den
        S[:, t + 1] = s2 * p.sigma_w2 / den
        X[:, t + 1] = xn
    cost += p.q_T * X[:, p.T] ** 2
    return BayesSimulation(cost=cost, x=X, u=U, mu=M, s2=S, b=b)


@dataclass(frozen=True, eq=False)
class RefinementStudy:
    """``V_0`` at one initial belief on successively finer grids (:func:`refinement_study`).

    Attributes
    ----------
    grids : tuple of DPGrid
    V0 : ndarray, shape (G,)
        The Bellman value at stage 0 at the actual initial state (:meth:`BayesDPSolution.bellman`).
    u0 : ndarray, shape (G,)
        The optimal first input.
    seconds : ndarray, shape (G,)
        Wall time of each backward sweep.
    """

    grids: tuple[DPGrid, ...]
    V0: F64
    u0: F64
    seconds: F64

    @property
    def differences(self) -> F64:
        """``|V0[g] - V0[g-1]|`` (G-1,): the measured change from one grid to the next."""
        return np.asarray(np.abs(np.diff(self.V0)))


def refinement_study(
    problem: ScalarGainProblem,
    grids: list[DPGrid] | tuple[DPGrid, ...],
    x0: float,
    mu0: float,
    s2_0: float,
    *,
    threads: int | None = None,
) -> RefinementStudy:
    """Solve the DP on each grid and report ``V_0`` and the first input at ``(x0, mu0, s2_0)``.

    The grid error is measured, not assumed: finer grids should change ``V_0`` by shrinking amounts
    (:attr:`RefinementStudy.differences`).

    Parameters
    ----------
    problem : ScalarGainProblem
    grids : sequence of DPGrid
        At least one, coarse to fine.
    x0, mu0, s2_0 : float
        Initial state and prior of the gain (``s2_0 > 0``).
    threads : int, optional
        Worker threads.

    Returns
    -------
    RefinementStudy

    Raises
    ------
    InvalidTypeError, OutOfRangeError, NonFiniteError
        A bad argument, named in the message.
    """
    _check(problem, ScalarGainProblem, "problem")
    if not isinstance(grids, (list, tuple)) or not grids:
        raise InvalidTypeError(f"grids: expected a non-empty list of DPGrid, found {grids!r}")
    for i, g in enumerate(grids):
        _check(g, DPGrid, f"grids[{i}]")
    x_0 = v.scalar("x0", x0)
    m_0 = v.scalar("mu0", mu0)
    s_0 = v.scalar("s2_0", s2_0, low=0.0, low_open=True)
    V0, u0, sec = [], [], []
    for g in grids:
        sol = solve_bayes_dp(problem, g, threads=threads)
        u, j = sol.bellman(0, x_0, m_0, s_0, threads=threads)
        V0.append(float(j))
        u0.append(float(u))
        sec.append(sol.seconds)
    return RefinementStudy(grids=tuple(grids), V0=np.array(V0), u0=np.array(u0), seconds=np.array(sec))
