"""The paper's dual MPC QPs as stand-alone problems: one for a given state and belief, or a seeded random set.

:func:`dual_qp` returns the box QP ``min 1/2 U' H U + f' U``, ``lb <= U <= ub`` that
:class:`~dualmpc.policies.mpc.DualPolicy` solves at one step (eq. (22), ``eq:dual_mpc``), built by the
same function as the policy. :func:`paper_dual_qps` draws a reproducible set of such problems around
the paper's double integrator (or another registered benchmark), with exploration weights and
covariances spread so that convex, indefinite and concave Hessians all occur: instances for
benchmarking any box-QP solver, convex or global, on the paper's problems.

Both return the problem in the form of :func:`~dualmpc.qp.box.solve_box_qp`'s arguments
(``H, f, lb, ub = dual_qp(...)``; ``solve_box_qp(*instances.arrays())``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ShapeError
from dualmpc.model.belief import mat
from dualmpc.model.systems import SYSTEMS, Benchmark
from dualmpc.policies.base import MPCCost, check_cost, check_state
from dualmpc.policies.mpc import _dual_problem

__all__ = ["DualQP", "DualQPSet", "dual_qp", "paper_dual_qps"]

F64 = NDArray[np.float64]

CURVATURES = ("convex", "indefinite", "concave")
"""The curvature classes of :attr:`DualQPSet.curvature`."""

_MAX_REDRAWS = 1000


@dataclass(frozen=True, eq=False)
class DualQP:
    """The dual QP of eq. (22) for one state and model (or a batch): ``min 1/2 U' H U + f' U``, ``lb <= U <= ub``.

    Unpacks as the arguments of :func:`~dualmpc.qp.box.solve_box_qp`: ``H, f, lb, ub = dual_qp(...)``.

    Attributes
    ----------
    H : ndarray, shape (..., k, k)
        Condensed Hessian, ``k = N m`` (symmetric, any inertia).
    f : ndarray, shape (..., k)
        Linear term.
    lb, ub : ndarray, shape (..., k)
        The input box stacked over the horizon (``cost.lb``, ``cost.ub``), broadcast to ``f``.
    c : ndarray, shape (...)
        Constant term: ``1/2 U'HU + f'U + c`` is the MPC cost of eq. (22) exactly.
    L : ndarray, shape (..., n + m, n + m)
        The stage matrix ``blkdiag(Q, R) - alpha W(Sigma)`` (eq. (20)).
    lambda_min_L : ndarray, shape (...)
        Smallest eigenvalue of ``L`` (``< 0``: the stage cost is indefinite).
    """

    H: F64
    f: F64
    lb: F64
    ub: F64
    c: F64
    L: F64
    lambda_min_L: F64

    def __iter__(self) -> Iterator[F64]:
        """``H, f, lb, ub``: the arguments of :func:`~dualmpc.qp.box.solve_box_qp`."""
        return iter((self.H, self.f, self.lb, self.ub))

    @property
    def k(self) -> int:
        """Number of decision variables ``N m``."""
        return int(self.f.shape[-1])


def dual_qp(
    cost: MPCCost,
    x: ArrayLike,
    A: ArrayLike,
    B: ArrayLike,
    Sigma: ArrayLike,
    *,
    alpha: float,
    sigma_w2: float,
) -> DualQP:
    """The dual MPC QP of eq. (22) that :class:`~dualmpc.policies.mpc.DualPolicy` solves for one state and model.

    Built by the same code as ``DualPolicy(cost, alpha=alpha, sigma_w2=sigma_w2).solve_model(x, A, B,
    Sigma)``: the stage matrix ``L(Sigma) = blkdiag(Q, R) - alpha W(Sigma)`` (eq. (20), ``W`` of
    eq. (18)) at every prediction step, the terminal weight ``P``, condensed over the horizon
    (:func:`~dualmpc.qp.condense.condense`). The policy's first input is ``U[:m]`` of the QP's global
    minimiser.

    Parameters
    ----------
    cost : MPCCost
        Weights, horizon ``N`` and input box.
    x : array_like, shape (..., n)
        Current state(s).
    A : array_like, shape (..., n, n)
        Model state matrix (e.g. the posterior mean ``A_hat``).
    B : array_like, shape (..., n, m)
        Model input matrix.
    Sigma : array_like, shape (..., p, p)
        Covariance of ``theta = vec([A B])`` (column-wise), ``p = n (n + m)``, positive semidefinite.
    alpha : float
        Exploration weight, ``>= 0`` (the paper uses 1).
    sigma_w2 : float
        Noise variance in ``W``, ``> 0``.

    Returns
    -------
    DualQP
        ``H, f, lb, ub`` (and ``c``, ``L``, ``lambda_min_L``), with the broadcast batch shape of the
        arguments.

    Raises
    ------
    InvalidTypeError, ShapeError, NonFiniteError, NotSymmetricError, NotPositiveDefiniteError, OutOfRangeError
        ``cost`` not an :class:`~dualmpc.policies.base.MPCCost`; arrays of the wrong shape,
        non-finite or batch shapes that do not broadcast; ``Sigma`` not symmetric positive
        semidefinite; ``alpha < 0`` or ``sigma_w2 <= 0``.

    Examples
    --------
    >>> import numpy as np
    >>> from dualmpc.model.systems import double_integrator
    >>> from dualmpc.policies.base import MPCCost
    >>> from dualmpc.qp.box import solve_box_qp
    >>> sys = double_integrator()
    >>> cost = MPCCost(Q=np.diag([10.0, 1.0]), R=np.eye(1), P=np.diag([10.0, 1.0]), N=3, u_min=-10.0, u_max=10.0)
    >>> qp = dual_qp(cost, [0.4, 0.1], sys.A, sys.B, np.eye(6), alpha=1.0, sigma_w2=5e-4)
    >>> qp.k, bool(qp.lambda_min_L < 0)
    (3, True)
    >>> sol = solve_box_qp(*qp)
    """
    cost = check_cost(cost)
    n, m = cost.n, cost.m
    p = n * (n + m)
    xa = check_state(x, n)
    Aa = v.array("A", A, (n, n))
    Ba = v.array("B", B, (n, m))
    S = v.positive_definite("Sigma", v.array("Sigma", Sigma, (p, p)), semi=True)
    a = v.scalar("alpha", alpha, low=0.0)
    s2 = v.scalar("sigma_w2", sigma_w2, low=0.0, low_open=True)
    v.batch_shape(x=xa.shape[:-1], A=Aa.shape[:-2], B=Ba.shape[:-2], Sigma=S.shape[:-2])
    problem = _dual_problem(cost, xa, Aa, Ba, S, alpha=a, sigma_w2=s2)
    qp = problem.qp
    lam_L = np.asarray(np.linalg.eigvalsh(problem.L)[..., 0], dtype=np.float64)
    lb = np.array(np.broadcast_to(cost.lb, qp.f.shape))
    ub = np.array(np.broadcast_to(cost.ub, qp.f.shape))
    return DualQP(H=qp.H, f=qp.f, lb=lb, ub=ub, c=qp.c, L=problem.L, lambda_min_L=lam_L)


@dataclass(frozen=True, eq=False)
class DualQPSet:
    """A seeded set of the paper's dual QPs (:func:`paper_dual_qps`), stacked, with what each was drawn from.

    Indexing gives one problem as ``(H, f, lb, ub)``, iterating gives each in turn, and
    :meth:`arrays` the whole stack (the arguments of a batched
    :func:`~dualmpc.qp.box.solve_box_qp`).

    Attributes
    ----------
    H : ndarray, shape (count, k, k)
    f : ndarray, shape (count, k)
    lb, ub : ndarray, shape (count, k)
    c : ndarray, shape (count,)
        Constant terms (``1/2 U'HU + f'U + c`` is the MPC cost).
    x : ndarray, shape (count, n)
        The states.
    A : ndarray, shape (count, n, n)
    B : ndarray, shape (count, n, m)
        The models (the true system plus a draw from ``N(0, Sigma)``).
    Sigma : ndarray, shape (count, p, p)
        The covariances.
    alpha : ndarray, shape (count,)
        The exploration weights.
    isotropic : ndarray of bool, shape (count,)
        ``Sigma = s I_p`` (else a random rotation of log-uniform eigenvalues).
    lambda_min_L : ndarray, shape (count,)
        Smallest eigenvalue of the stage matrix ``L``.
    eigenvalues : ndarray, shape (count, k)
        Eigenvalues of ``H``, ascending.
    cost : MPCCost
        The cost all problems share (its ``N = k / m``).
    sigma_w2 : float
        The noise variance in ``W``.
    system : str
        The benchmark's name.
    seed : int
        The seed the set was drawn from.
    """

    H: F64
    f: F64
    lb: F64
    ub: F64
    c: F64
    x: F64
    A: F64
    B: F64
    Sigma: F64
    alpha: F64
    isotropic: NDArray[np.bool_]
    lambda_min_L: F64
    eigenvalues: F64
    cost: MPCCost
    sigma_w2: float
    system: str
    seed: int

    def __len__(self) -> int:
        return int(self.f.shape[0])

    def __getitem__(self, i: int) -> tuple[F64, F64, F64, F64]:
        """Problem ``i`` as ``(H, f, lb, ub)``."""
        return self.H[i], self.f[i], self.lb[i], self.ub[i]

    def __iter__(self) -> Iterator[tuple[F64, F64, F64, F64]]:
        return (self[i] for i in range(len(self)))

    def arrays(self) -> tuple[F64, F64, F64, F64]:
        """The stacked ``(H, f, lb, ub)``."""
        return self.H, self.f, self.lb, self.ub

    @property
    def k(self) -> int:
        """Number of decision variables ``N m``."""
        return int(self.f.shape[-1])

    @property
    def negative_eigenvalues(self) -> NDArray[np.int64]:
        """Per problem: the number of eigenvalues of ``H`` below ``-1e-12 max(1, |lambda|_max)``."""
        return np.sum(self.eigenvalues < -self._eig_tol()[:, None], axis=-1).astype(np.int64)

    @property
    def curvature(self) -> NDArray[np.str_]:
        """Per problem: ``"convex"``, ``"indefinite"`` or ``"concave"``.

        ``"convex"``: ``H`` positive definite as :func:`~dualmpc.qp.box.solve_box_qp` decides,
        ``lambda_min > 1e-12 max(1, |lambda|_max)``; ``"concave"``: every eigenvalue below minus that
        threshold; ``"indefinite"``: the rest, semidefinite ones included.
        """
        tol = self._eig_tol()
        out = np.full(len(self), "indefinite", dtype="<U10")
        out[self.eigenvalues[:, 0] > tol] = "convex"
        out[self.eigenvalues[:, -1] < -tol] = "concave"
        return out

    def _eig_tol(self) -> F64:
        return 1e-12 * np.maximum(1.0, np.max(np.abs(self.eigenvalues), axis=-1))


def _benchmark(system: Benchmark | str | None) -> Benchmark:
    if system is None:
        return SYSTEMS["double_integrator"]
    if isinstance(system, Benchmark):
        return system
    if isinstance(system, str):
        if system not in SYSTEMS:
            raise OutOfRangeError(f"system: expected a registered benchmark among {sorted(SYSTEMS)}, found {system!r}")
        return SYSTEMS[system]
    raise InvalidTypeError(f"system: expected a Benchmark, a registered name or None, found {type(system).__name__}")


def _log_range(name: str, value: object) -> tuple[float, float]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise InvalidTypeError(f"{name}: expected a pair (low, high), found {value!r}")
    lo = v.scalar(f"{name}[0]", value[0], low=0.0, low_open=True)
    hi = v.scalar(f"{name}[1]", value[1], low=lo)
    return lo, hi


def _log_uniform(rng: np.random.Generator, lo: float, hi: float, size: int | None = None) -> F64:
    return np.asarray(np.exp(rng.uniform(np.log(lo), np.log(hi), size)), dtype=np.float64)


def paper_dual_qps(
    k: int,
    count: int,
    *,
    seed: int,
    alpha_range: tuple[float, float] = (1e-4, 1.0),
    sigma_range: tuple[float, float] = (0.01, 1.0),
    system: Benchmark | str | None = None,
    sigma: str = "mixed",
    sigma_w2: float | None = None,
    state_box: float = 1.0,
    x0_every: int | None = 10,
    max_spectral_radius: float | None = 1.2,
) -> DualQPSet:
    """Random dual MPC QPs (eq. (22)) of the paper's system: seeded, reproducible benchmark instances.

    Problem ``i`` is :func:`dual_qp` for a state, model, covariance and exploration weight drawn
    from its own stream ``numpy.random.SeedSequence(seed).spawn(count)[i]``:

    * ``alpha`` log-uniform in ``alpha_range``;
    * ``Sigma``: with ``sigma="isotropic"`` ``s I_p``, ``s`` log-uniform in ``sigma_range``; with
      ``"rotated"`` ``V diag(s_1..s_p) V'``, ``s_j`` log-uniform in ``sigma_range`` and ``V`` a
      Haar-random rotation; ``"mixed"`` (default) one or the other with probability 1/2;
    * the model ``[A B] = [A* B*] + mat(Sigma^{1/2} z)``, ``z ~ N(0, I_p)``: a draw from the belief
      ``N(theta*, Sigma)`` around the true system, redrawn while the spectral radius of ``A``
      exceeds ``max_spectral_radius`` (an unstable model makes ``H`` grow like ``rho(A)^{2N}``);
    * the state ``x`` uniform in ``[-state_box, state_box]^n``, except for problems
      ``0, x0_every, 2 x0_every, ...``, which start at the benchmark's ``x0`` (the paper's
      ``(0.4, 0.1)``).

    The cost is the benchmark's (the paper's ``Q = diag(10, 1)``, ``R = 1``, ``P = Q``,
    ``-10 <= u <= 10``) with the horizon ``N = k / m``; ``sigma_w2`` the benchmark's (5e-4).
    Problem ``i`` depends on ``(seed, i)`` only: the first problems of a larger ``count`` are the
    same, and the same ``seed`` at another ``k`` gives the same states, models, covariances and
    weights with a longer horizon.

    Parameters
    ----------
    k : int
        Number of decision variables, a multiple of the system's ``m`` (``k = N`` for the double
        integrator).
    count : int
        Number of problems, ``>= 1``.
    seed : int
        Seed of :class:`numpy.random.SeedSequence` (``>= 0``).
    alpha_range : (float, float)
        Range of the exploration weight, ``0 < low <= high``.
    sigma_range : (float, float)
        Range of the covariance scale (or eigenvalues), ``0 < low <= high``.
    system : Benchmark or str, optional
        A :class:`~dualmpc.model.systems.Benchmark` or a name in
        :data:`~dualmpc.model.systems.SYSTEMS` (default: the paper's ``"double_integrator"``).
    sigma : {"mixed", "isotropic", "rotated"}
        The covariance family (above).
    sigma_w2 : float, optional
        Noise variance in ``W`` (default: the benchmark's).
    state_box : float
        Half-width of the state box, ``> 0``.
    x0_every : int, optional
        Every ``x0_every``-th problem starts at the benchmark's ``x0``; ``None``: none does.
    max_spectral_radius : float, optional
        Largest spectral radius of a drawn ``A`` (``None``: no limit), ``> 0``.

    Returns
    -------
    DualQPSet
        The stacked problems and what they were drawn from; ``.curvature`` and
        ``.negative_eigenvalues`` classify them.

    Raises
    ------
    InvalidTypeError, OutOfRangeError, ShapeError
        Arguments of the wrong type or out of range, ``k`` not a multiple of ``m``; ``RuntimeError``
        when 1000 draws of a model all exceed ``max_spectral_radius``.

    Notes
    -----
    On the paper's system the stage matrix is ``L = diag(10, 1, 1) - alpha W`` with
    ``W = 4000 s I_3`` for ``Sigma = s I_6`` (``W = tr``-blocks of ``Sigma`` over ``sigma_w^2``):
    ``L`` is indefinite once ``4000 alpha s > 1``, negative definite once it exceeds 10. With the
    default ranges ``log10(4000 alpha s)`` spreads over ``[-2.4, 3.6]``, so small and large
    curvatures both occur. Measured on ``seed = 0``, 2000 problems per ``k`` (the defaults:
    ``sigma="mixed"``, ``max_spectral_radius=1.2``):

    ====  ======  ==========  =======  ==========================================================
    k     convex  indefinite  concave  negative eigenvalues of a non-convex ``H`` (10/50/90 %)
    ====  ======  ==========  =======  ==========================================================
    3     35.4 %  11.2 %      53.4 %   1 or 2 (indefinite ones)
    10    34.9 %  17.6 %      47.5 %   8 / 10 / 10
    20    34.7 %  19.3 %      46.0 %   16 / 20 / 20
    30    34.6 %  20.1 %      45.3 %   24 / 30 / 30
    ====  ======  ==========  =======  ==========================================================

    ``L`` is indefinite in 69.6 % of the problems, at every ``k`` (it does not depend on ``N``). A
    non-convex problem is nearly concave: its ``H`` has all or all but a few eigenvalues negative
    (0.9 to 1.5 % of them have 1 to 3 negative eigenvalues, at k = 10 to 30), because once ``alpha W`` exceeds
    ``R`` every input direction has negative curvature and only the terminal and state weights push
    back. A concave problem has its minimiser at a vertex of the box (``2^k`` candidates), an
    indefinite one on a face: the hard cases for a global solver. Isotropic and rotated
    covariances give about the same mix (36.9 % and 33.0 % convex at ``k = 10``). Half of the first
    model draws (51 %) exceed ``max_spectral_radius = 1.2`` and are redrawn, so the models are the
    belief's draws conditioned on ``rho(A) <= 1.2``; ``max|H|`` then has median 44 (``k = 10``) to
    260 (``k = 30``) and reaches 1e6 to 5e8: scale-aware tolerances matter.

    Examples
    --------
    >>> qps = paper_dual_qps(10, 50, seed=0)
    >>> len(qps), qps.k, qps.H.shape
    (50, 10, (50, 10, 10))
    >>> H, f, lb, ub = qps[0]
    >>> sorted(set(qps.curvature)) == ["concave", "convex", "indefinite"]
    True
    """
    bench = _benchmark(system)
    true = bench.system()
    n, m = true.n, true.m
    kk = v.integer("k", k, low=1)
    if kk % m:
        raise ShapeError(f"k: expected a multiple of the system's m = {m} (k = N m), found {kk}")
    N = kk // m
    cnt = v.integer("count", count, low=1)
    sd = v.integer("seed", seed, low=0)
    a_lo, a_hi = _log_range("alpha_range", alpha_range)
    s_lo, s_hi = _log_range("sigma_range", sigma_range)
    if sigma not in ("mixed", "isotropic", "rotated"):
        raise OutOfRangeError(f"sigma: expected 'mixed', 'isotropic' or 'rotated', found {sigma!r}")
    s2 = bench.sigma_w2 if sigma_w2 is None else v.scalar("sigma_w2", sigma_w2, low=0.0, low_open=True)
    box = v.scalar("state_box", state_box, low=0.0, low_open=True)
    every = None if x0_every is None else v.integer("x0_every", x0_every, low=1)
    rho_max = (
        None
        if max_spectral_radius is None
        else v.scalar("max_spectral_radius", max_spectral_radius, low=0.0, low_open=True)
    )
    Q = np.array(bench.Q, dtype=float)
    cost = MPCCost(
        Q=Q, R=np.array(bench.R, dtype=float), P=Q, N=N, u_min=np.array(bench.u_min), u_max=np.array(bench.u_max)
    )
    p = true.p
    theta_true = true.theta
    x0 = np.array(bench.x0, dtype=float)

    xs = np.empty((cnt, n))
    As = np.empty((cnt, n, n))
    Bs = np.empty((cnt, n, m))
    Sigmas = np.empty((cnt, p, p))
    alphas = np.empty(cnt)
    iso = np.empty(cnt, dtype=bool)
    for i, child in enumerate(np.random.SeedSequence(sd).spawn(cnt)):
        rng = np.random.default_rng(child)
        alphas[i] = _log_uniform(rng, a_lo, a_hi)
        iso[i] = sigma == "isotropic" or (sigma == "mixed" and rng.random() < 0.5)
        if iso[i]:
            S = _log_uniform(rng, s_lo, s_hi) * np.eye(p)
        else:
            V, R = np.linalg.qr(rng.standard_normal((p, p)))
            V = V * np.sign(np.diag(R))  # Haar: fix the signs of the QR factor
            S = (V * _log_uniform(rng, s_lo, s_hi, p)) @ V.T
            S = 0.5 * (S + S.T)
        root = np.linalg.cholesky(S)
        for _ in range(_MAX_REDRAWS):
            Theta = mat(theta_true + root @ rng.standard_normal(p), n)
            if rho_max is None or np.max(np.abs(np.linalg.eigvals(Theta[:, :n]))) <= rho_max:
                break
        else:
            raise RuntimeError(
                f"max_spectral_radius: {_MAX_REDRAWS} draws of a model for problem {i} all had a spectral "
                f"radius above {rho_max:g}; give a larger max_spectral_radius or a smaller sigma_range"
            )
        xi = rng.uniform(-box, box, n)
        xs[i] = x0 if every is not None and i % every == 0 else xi
        As[i], Bs[i], Sigmas[i] = Theta[:, :n], Theta[:, n:], S
    qps = [dual_qp(cost, xs[i], As[i], Bs[i], Sigmas[i], alpha=alphas[i], sigma_w2=s2) for i in range(cnt)]
    H = np.stack([q.H for q in qps])
    return DualQPSet(
        H=H,
        f=np.stack([q.f for q in qps]),
        lb=np.stack([q.lb for q in qps]),
        ub=np.stack([q.ub for q in qps]),
        c=np.array([float(q.c) for q in qps]),
        x=xs,
        A=As,
        B=Bs,
        Sigma=Sigmas,
        alpha=alphas,
        isotropic=iso,
        lambda_min_L=np.array([float(q.lambda_min_L) for q in qps]),
        eigenvalues=np.asarray(np.linalg.eigvalsh(H), dtype=np.float64),
        cost=cost,
        sigma_w2=s2,
        system=bench.name,
        seed=sd,
    )
