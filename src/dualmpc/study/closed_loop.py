"""The closed loop of Algorithm 1, every (applied method, episode) pair stepped together.

At each step ``t`` and for every applied method and episode (a batch of shape (M, E)):

1. CE shadow solve of eq:ce_mpc at the method's own belief -> ``u_ce``;
2. dual shadow solve of eq:dual_mpc at ``Sigma_t`` -> ``u_dual`` and at ``(1 + eps) Sigma_t``
   -> ``u_dual_eps``;
3. oracle solve (eq:ce_mpc with the true model) -> ``u_oracle``;
4. apply the method's input, propagate the true system with the episode's noise (the same
   noise for every method: design decision 5);
5. record ``S_t`` (eq:St), ``G_t`` (eq:Gt), ``E_par`` (eq:Ecr), ``M_orc`` (eq:Morc), the stage
   cost, the exact and approximate information gain of the step and the convexity diagnostics,
   all at the belief before the update (decision 6);
6. update the belief with ``x_{t+1}`` (eq:S -- eq:Sigma_update).

Noise: episode ``e`` of phase ``k`` (0 learning, 1 post-learning) draws from
``numpy.random.default_rng(SeedSequence(seed, spawn_key=(k, e)))`` the array
``sqrt(sigma_w2) * standard_normal((T, n))``, so episode ``e`` has the same noise whatever
the number of episodes, the batch or the chunk it is computed in.

Applied methods (:data:`ALL_METHODS`): the paper's ``dual``, ``ce`` and ``oracle`` apply their
own shadow input; the baselines beyond the paper apply

* ``ce_excite``: the CE input plus Gaussian excitation, clipped to the box
  (:class:`~dualmpc.policies.exploration.ExcitedCEPolicy`);
* ``thompson``: CE MPC with a model drawn from the method's posterior each step
  (:class:`~dualmpc.policies.exploration.ThompsonPolicy`; the kernels use their own Cholesky factor,
  so the two backends agree to rounding);
* ``dual_horizon``: the dual MPC with the covariance propagated over the horizon, solved by
  SQP from the step's fixed-covariance dual plan (:class:`~dualmpc.policies.horizon.HorizonDualPolicy`).

Their shadow metrics (``S``, ``G``, ``M_orc``, ...) are computed exactly as for the paper's
methods, at each method's own belief. The random draws of ``ce_excite`` and ``thompson`` come
from streams of their own, ``SeedSequence(seed, spawn_key=(2, e))`` (excitation,
``standard_normal((T, m))``) and ``SeedSequence(seed, spawn_key=(3, e))`` (posterior samples,
``standard_normal((T, p))``), so adding a method changes no other method's numbers. The
compiled kernels implement every method but ``dual_horizon``, which runs on the numpy path
(with ``backend="numba"`` a study runs the others compiled and ``dual_horizon`` on numpy, and
merges them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dualmpc import _codes as C
from dualmpc._runtime import Backend, default_threads, resolve_backend, run_split
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ShapeError
from dualmpc.model.belief import blr_update_unchecked, mat, phi_times, sigma_phi_t
from dualmpc.model.information import info_weight_unchecked
from dualmpc.model.systems import LinearSystem
from dualmpc.policies.base import MPCCost
from dualmpc.policies.mpc import CEPolicy, DualPolicy, OraclePolicy
from dualmpc.study.methods import ALL_METHODS, KERNEL_METHODS

__all__ = [
    "LearningSpec",
    "simulate_learning",
    "simulate_post_learning",
]

F64 = NDArray[np.float64]
SPECIALIZE_WORK = 10_000_000
"""Jobs of at least this many item-steps run closed-loop kernels compiled for the system's sizes.

Size is applied methods x episodes x steps (learning) or models x episodes x steps
(post-learning) of the whole study. A specialised kernel has ``n``, ``m`` and ``N`` as
compile-time constants, so its small loops unroll: the paper's study runs 1.6-1.7x faster
(1.77-1.93 against 2.9-3.1 us per pair and step on one core, measured in one process) with the
same numbers, bit for bit. It is compiled once per size, which takes about 35 s the first time
(then it is cached on disk); the generic kernel serves every size from one compilation. At this
size the saving (estimated from the per-step times: about 6 s on 2 cores) pays for the first
compilation within a few runs.
"""


def _c(a: Any, dtype: Any = np.float64) -> NDArray[Any]:
    """A writeable C-contiguous copy: the compiled kernels get one array type, hence one signature."""
    return np.array(a, dtype=dtype, order="C")


def _model_constants(system: LinearSystem, cost: MPCCost, specialize: bool) -> tuple[Any, ...]:
    """The true model and the MPC data in the argument order of the compiled kernels.

    With ``specialize`` the size tags are tuples of lengths n, m and N (a kernel compiled for
    these sizes, see :data:`SPECIALIZE_WORK`); without, empty tuples (the generic kernel).
    """
    n, m, N = system.n, system.m, int(cost.N)
    return (
        _c(system.A),
        _c(system.B),
        _c(cost.Q),
        _c(cost.R),
        _c(cost.P),
        N,
        (0,) * n if specialize else (),
        (0,) * m if specialize else (),
        (0,) * N if specialize else (),
        _c(cost.u_min),
        _c(cost.u_max),
    )


def resolve_specialize(specialize: bool | None, work: int) -> bool:
    """Whether to run the size-specialised kernels: ``specialize``, or by :data:`SPECIALIZE_WORK` when None."""
    if specialize is None:
        return work >= SPECIALIZE_WORK
    if not isinstance(specialize, (bool, np.bool_)):
        raise InvalidTypeError(f"specialize: expected a bool or None, found {type(specialize).__name__}")
    return bool(specialize)


@dataclass(frozen=True, eq=False)
class LearningSpec:
    """Everything the learning closed loop needs besides the noise."""

    system: LinearSystem
    cost: MPCCost
    theta0: F64
    Sigma0: F64
    x0: F64
    alpha: float
    eps: float
    methods: tuple[str, ...] = ("dual", "ce", "oracle")
    belief_form: str = "covariance"
    nonconvex: str = "global"
    excitation_var: float = 0.25
    excitation_decay: float = 0.0
    horizon_max_iter: int = 50
    horizon_tol: float = 1e-8


def simulate_learning(
    spec: LearningSpec,
    noise: F64,
    *,
    draws: dict[str, F64] | None = None,
    progress: Callable[[int, int], None] | None = None,
    backend: Backend = "auto",
    store_belief: bool = True,
    threads: int | None = None,
    specialize: bool | None = None,
) -> dict[str, F64]:
    """Run Algorithm 1 for all methods and episodes; return every trace.

    Parameters
    ----------
    spec : LearningSpec
    noise : ndarray, shape (E, T, n)
        The episodes' noise (see :func:`episode_noise`).
    draws : dict of ndarray, optional
        The draws of the randomised methods (:func:`method_draws`); required when
        ``spec.methods`` holds ``ce_excite`` or ``thompson``.
    progress : callable, optional
        Called as ``progress(t + 1, T)`` after each step.

    Returns
    -------
    dict of ndarray
        ``x`` (M, E, T+1, n); ``u``, ``u_ce``, ``u_dual``, ``u_dual_eps``, ``u_oracle`` (M, E, T, m);
        ``theta_hat`` (M, E, T+1, p); ``Sigma`` (M, E, T+1, p, p); ``S``, ``G``, ``E_par``, ``M_orc``,
        ``stage_cost``, ``info_gain``, ``info_gain_approx``, ``lambda_min_L``, ``lambda_min_H``,
        ``lambda_min_H_eps``, ``kkt_max`` (M, E, T); ``qp_path_dual``, ``qp_path_dual_eps`` (M, E, T) int8;
        ``E_par_final`` (M, E), ``theta_final`` (M, E, p) and ``tr_Sigma`` (M, E, T+1);
        ``sqp_iterations`` (int32), ``sqp_status`` (int8) and ``sqp_residual`` (M, E, T), the
        SQP diagnostics of ``dual_horizon`` (-1, -1 and NaN for the other methods).
        With ``store_belief=False`` ``theta_hat`` and ``Sigma`` are omitted (memory: ``Sigma`` is
        ``p^2`` numbers per pair and step).

    Other Parameters
    ----------------
    backend : {"auto", "numba", "numpy"}
        The compiled kernels (default when numba is importable) or the numpy reference path;
        they agree to rounding (about 1e-12).
    store_belief : bool
        Keep the full ``theta_hat`` and ``Sigma`` traces.
    threads : int, optional
        Threads for the compiled kernels (default :func:`default_threads`).
    specialize : bool, optional
        Run the compiled kernel built for this system's sizes (same numbers, faster, one
        compilation per size; see :data:`SPECIALIZE_WORK`). Default: for jobs of at least
        :data:`SPECIALIZE_WORK` item-steps. Ignored on the numpy path.
    """
    unknown = [mth for mth in spec.methods if mth not in ALL_METHODS]
    if unknown or len(set(spec.methods)) != len(spec.methods) or not spec.methods:
        raise OutOfRangeError(f"methods: expected distinct names among {list(ALL_METHODS)}, found {list(spec.methods)}")
    needed = {"ce_excite": "excite", "thompson": "thompson"}
    draws = {} if draws is None else draws
    for mth, key in needed.items():
        if mth in spec.methods:
            want = (noise.shape[0], noise.shape[1], spec.system.m if key == "excite" else spec.system.p)
            got = None if key not in draws else np.shape(draws[key])
            if got != want:
                raise ShapeError(f"draws[{key!r}]: expected shape {want} for method {mth!r}, found {got}")
    if resolve_backend(backend, belief_form=spec.belief_form) == "numba":
        spz = resolve_specialize(specialize, len(spec.methods) * noise.shape[0] * noise.shape[1])
        kern = [mth for mth in spec.methods if mth in KERNEL_METHODS]
        extra = [mth for mth in spec.methods if mth not in KERNEL_METHODS]
        if not extra:
            return _with_sqp_defaults(
                _simulate_learning_numba(
                    spec, noise, draws, store_belief=store_belief, threads=threads, progress=progress, specialize=spz
                )
            )
        parts = []
        if kern:
            sub = dataclasses.replace(spec, methods=tuple(kern))
            parts.append(
                _with_sqp_defaults(
                    _simulate_learning_numba(
                        sub, noise, draws, store_belief=store_belief, threads=threads, progress=None, specialize=spz
                    )
                )
            )
        sub = dataclasses.replace(spec, methods=tuple(extra))
        parts.append(_simulate_learning_numpy(sub, noise, draws, progress=progress, store_belief=store_belief))
        order = [(kern + extra).index(mth) for mth in spec.methods]
        return {key: np.concatenate([p_[key] for p_ in parts], axis=0)[order] for key in parts[-1] if key in parts[0]}
    return _simulate_learning_numpy(spec, noise, draws, progress=progress, store_belief=store_belief)


def _with_sqp_defaults(out: dict[str, F64]) -> dict[str, F64]:
    """The SQP diagnostics of the methods that have none: -1 iterations, -1 status, NaN residual."""
    shape = out["S"].shape
    out.setdefault("sqp_iterations", np.full(shape, -1, dtype=np.int32))
    out.setdefault("sqp_status", np.full(shape, -1, dtype=np.int8))
    out.setdefault("sqp_residual", np.full(shape, np.nan))
    return out


def _simulate_learning_numpy(
    spec: LearningSpec,
    noise: F64,
    draws: dict[str, F64],
    *,
    progress: Callable[[int, int], None] | None,
    store_belief: bool = True,
) -> dict[str, F64]:
    """The numpy reference path of :func:`simulate_learning` (every method)."""
    from dualmpc.policies.exploration import ExcitedCEPolicy, ThompsonPolicy
    from dualmpc.policies.horizon import HorizonDualPolicy

    sysm, cost = spec.system, spec.cost
    n, m, p = sysm.n, sysm.m, sysm.p
    E, T = noise.shape[0], noise.shape[1]
    M = len(spec.methods)
    s2 = sysm.sigma_w2
    ce = CEPolicy(cost)
    dual = DualPolicy(cost, alpha=spec.alpha, sigma_w2=s2, nonconvex=spec.nonconvex)  # type: ignore[arg-type]
    oracle = OraclePolicy(cost, sysm)
    excite = ExcitedCEPolicy(cost, variance=spec.excitation_var, decay=spec.excitation_decay)
    thompson = ThompsonPolicy(cost)
    horizon = HorizonDualPolicy(
        cost,
        alpha=spec.alpha,
        sigma_w2=s2,
        max_iter=spec.horizon_max_iter,
        tol=spec.horizon_tol,
        nonconvex="raise" if spec.nonconvex == "raise" else "global",
    )
    theta_star = sysm.theta

    out: dict[str, F64] = {
        "x": np.empty((M, E, T + 1, n)),
        "tr_Sigma": np.empty((M, E, T + 1)),
    }
    if store_belief:
        out["theta_hat"] = np.empty((M, E, T + 1, p))
        out["Sigma"] = np.empty((M, E, T + 1, p, p))

    def record_belief(t: int) -> None:
        out["tr_Sigma"][:, :, t] = np.trace(Sigma, axis1=-2, axis2=-1)
        if store_belief:
            out["theta_hat"][:, :, t] = theta
            out["Sigma"][:, :, t] = Sigma

    x = np.broadcast_to(spec.x0, (M, E, n)).copy()
    theta = np.broadcast_to(spec.theta0, (M, E, p)).copy()
    Sigma = np.broadcast_to(spec.Sigma0, (M, E, p, p)).copy()

    for key in ("u", "u_ce", "u_dual", "u_dual_eps", "u_oracle"):
        out[key] = np.empty((M, E, T, m))
    for key in (
        "S",
        "G",
        "E_par",
        "M_orc",
        "stage_cost",
        "info_gain",
        "info_gain_approx",
        "lambda_min_L",
        "lambda_min_H",
        "lambda_min_H_eps",
        "kkt_max",
    ):
        out[key] = np.empty((M, E, T))
    out["qp_path_dual"] = np.empty((M, E, T), dtype=np.int8)
    out["qp_path_dual_eps"] = np.empty((M, E, T), dtype=np.int8)
    _with_sqp_defaults(out)

    ws_ce = ws_du = ws_de = ws_or = ws_ts = None
    for t in range(T):
        out["x"][:, :, t] = x
        record_belief(t)
        Theta = mat(theta, n)
        A_hat, B_hat = Theta[..., :n], Theta[..., n:]
        r_ce = ce.solve_model(x, A_hat, B_hat, warm_start=ws_ce)
        r_du = dual.solve_model(x, A_hat, B_hat, Sigma, warm_start=ws_du)
        r_de = dual.solve_model(x, A_hat, B_hat, (1.0 + spec.eps) * Sigma, warm_start=ws_de)
        r_or = oracle(x, warm_start=ws_or)
        assert r_ce.qp is not None and r_du.qp is not None and r_de.qp is not None and r_or.qp is not None
        ws_ce, ws_du, ws_de, ws_or = r_ce.qp.active, r_du.qp.active, r_de.qp.active, r_or.qp.active
        shadows = {"dual": r_du.u, "ce": r_ce.u, "oracle": r_or.u}
        u = np.empty((M, E, m))
        kkt = np.maximum.reduce([r_ce.qp.kkt, r_du.qp.kkt, r_de.qp.kkt, r_or.qp.kkt])
        for i, mth in enumerate(spec.methods):
            if mth in shadows:
                u[i] = shadows[mth][i]
            elif mth == "ce_excite":
                u[i] = excite.excite(r_ce.u[i], draws["excite"][:, t], t)
            elif mth == "thompson":
                r_ts = thompson.solve_sample(x[i], theta[i], Sigma[i], draws["thompson"][:, t], warm_start=ws_ts)
                assert r_ts.qp is not None
                ws_ts = r_ts.qp.active
                u[i] = r_ts.u
                kkt[i] = np.maximum(kkt[i], r_ts.qp.kkt)
            else:  # dual_horizon, from the step's fixed-covariance dual plan
                assert r_du.U is not None
                r_hz = horizon.solve_model(x[i], A_hat[i], B_hat[i], Sigma[i], U0=r_du.U[i])
                u[i] = r_hz.u
                out["sqp_iterations"][i, :, t] = r_hz.iterations
                out["sqp_status"][i, :, t] = r_hz.status
                out["sqp_residual"][i, :, t] = r_hz.residual
        w = noise[:, t][None, :, :]
        x_next = x @ sysm.A.T + u @ sysm.B.T + w

        z = np.concatenate([x, u], axis=-1)
        out["u"][:, :, t] = u
        out["u_ce"][:, :, t] = r_ce.u
        out["u_dual"][:, :, t] = r_du.u
        out["u_dual_eps"][:, :, t] = r_de.u
        out["u_oracle"][:, :, t] = r_or.u
        out["S"][:, :, t] = np.linalg.norm(r_du.u - r_ce.u, axis=-1)
        out["G"][:, :, t] = np.linalg.norm(r_de.u - r_du.u, axis=-1) / (spec.eps * np.linalg.norm(Sigma, axis=(-2, -1)))
        out["E_par"][:, :, t] = np.linalg.norm(theta - theta_star, axis=-1)
        out["M_orc"][:, :, t] = np.linalg.norm(u - r_or.u, axis=-1)
        out["stage_cost"][:, :, t] = np.einsum("...i,ij,...j->...", x, cost.Q, x) + np.einsum(
            "...i,ij,...j->...", u, cost.R, u
        )
        Nmat = s2 * np.eye(n) + phi_times(sigma_phi_t(Sigma, z, n), z, n)
        out["info_gain"][:, :, t] = np.linalg.slogdet(Nmat / s2)[1]
        W = info_weight_unchecked(Sigma, s2, n)
        out["info_gain_approx"][:, :, t] = np.einsum("...i,...ij,...j->...", z, W, z)
        out["lambda_min_L"][:, :, t] = r_du.lambda_min_L
        out["lambda_min_H"][:, :, t] = r_du.qp.lambda_min
        out["lambda_min_H_eps"][:, :, t] = r_de.qp.lambda_min
        out["kkt_max"][:, :, t] = kkt
        out["qp_path_dual"][:, :, t] = r_du.qp.path
        out["qp_path_dual_eps"][:, :, t] = r_de.qp.path

        theta, Sigma = blr_update_unchecked(theta, Sigma, z, x_next, s2, spec.belief_form)
        x = x_next
        if progress is not None:
            progress(t + 1, T)
    out["x"][:, :, T] = x
    record_belief(T)
    out["E_par_final"] = np.linalg.norm(theta - theta_star, axis=-1)
    out["theta_final"] = theta
    return out


_SCALAR_NAMES = (
    ("S", "I_S"),
    ("G", "I_G"),
    ("E_par", "I_EPAR"),
    ("M_orc", "I_MORC"),
    ("stage_cost", "I_STAGE"),
    ("info_gain", "I_INFO"),
    ("info_gain_approx", "I_INFO_APX"),
    ("lambda_min_L", "I_LAM_L"),
    ("lambda_min_H", "I_LAM_H"),
    ("lambda_min_H_eps", "I_LAM_HE"),
    ("kkt_max", "I_KKT"),
)


def _raise_kernel_error(err: NDArray[np.int8], spec: LearningSpec) -> None:
    from dualmpc.exceptions import NonConvexError, ProblemTooLargeError, UncertifiedSolutionError

    codes = set(np.unique(err).tolist()) - {C.ERR_NONE}
    if not codes:
        return
    if C.ERR_NONCONVEX in codes:
        raise NonConvexError(
            f"alpha: expected alpha below the largest value that keeps the dual QP convex (nonconvex='raise'), "
            f"found alpha = {spec.alpha:g} with a non-convex dual QP; use nonconvex='global' (exact) or 'clip'"
        )
    if C.ERR_TOO_LARGE in codes:
        raise ProblemTooLargeError(
            f"N * m: expected at most 12 decision variables for the exact non-convex path, found {spec.cost.N * spec.cost.m}"
        )
    if C.ERR_BELIEF in codes:
        raise UncertifiedSolutionError(
            "Sigma: expected positive definite covariances (the innovation's, and the posterior's for thompson's "
            "samples), found a failed Cholesky factorisation"
        )
    raise UncertifiedSolutionError(
        "solve_box_qp: expected certified QP solutions (KKT residual <= 1e-10), found a failure"
    )


def excitation_std(spec: LearningSpec, steps: int) -> F64:
    """Standard deviation of ``ce_excite``'s excitation at ``t = 0 .. steps-1``."""
    from dualmpc.policies.exploration import ExcitedCEPolicy

    return ExcitedCEPolicy(spec.cost, variance=spec.excitation_var, decay=spec.excitation_decay).std(
        np.arange(steps, dtype=float)
    )


def _simulate_learning_numba(
    spec: LearningSpec,
    noise: F64,
    draws: dict[str, F64],
    *,
    store_belief: bool,
    threads: int | None,
    progress: Callable[[int, int], None] | None,
    specialize: bool,
) -> dict[str, F64]:
    from dualmpc._numba import closed_loop as K

    sysm, cost = spec.system, spec.cost
    n, m, p = sysm.n, sysm.m, sysm.p
    E, T = noise.shape[0], noise.shape[1]
    M = len(spec.methods)
    npairs = M * E
    method_code = np.repeat([C.METHOD_CODES[mth] for mth in spec.methods], E).astype(np.int64)
    episode_idx = np.tile(np.arange(E), M).astype(np.int64)
    xs = np.empty((npairs, T + 1, n))
    us = np.empty((npairs, T, m))
    uce, udu, ude, uor = (np.empty((npairs, T, m)) for _ in range(4))
    ths = np.empty((npairs, T + 1, p)) if store_belief else np.empty((npairs, 1, p))
    Sigs = np.empty((npairs, T + 1, p, p)) if store_belief else np.empty((npairs, 1, p, p))
    trS = np.empty((npairs, T + 1))
    scal = np.empty((C.N_SCAL, npairs, T))  # one contiguous (pairs, T) block per scalar
    fe = np.empty(npairs)
    ft = np.empty((npairs, p))
    err = np.zeros(npairs, dtype=np.int8)
    noise_c = np.ascontiguousarray(noise, dtype=np.float64)  # a copy only if needed
    consts = (
        *_model_constants(sysm, cost, specialize),
        float(sysm.sigma_w2),
        float(spec.alpha),
        float(spec.eps),
        _c(spec.theta0, dtype=np.float64),
        _c(spec.Sigma0, dtype=np.float64),
        _c(spec.x0, dtype=np.float64),
        spec.belief_form == "joseph",
        C.NONCONVEX_CODES[spec.nonconvex],
        0.9,
        bool(store_belief),
        _c(draws["excite"]) if "excite" in draws else np.zeros((1, 1, 1)),
        _c(excitation_std(spec, T)),
        _c(draws["thompson"]) if "thompson" in draws else np.zeros((1, 1, 1)),
    )

    kernel = K.learn_kernel_fixed if specialize else K.learn_kernel

    def work(a: int, b: int) -> None:
        kernel(  # type: ignore[call-arg]
            a, b, method_code, episode_idx, noise_c, *consts,
            xs, us, uce, udu, ude, uor, ths, Sigs, trS, scal, fe, ft, err,
        )  # fmt: skip

    run_split(work, npairs, default_threads() if threads is None else threads)
    _raise_kernel_error(err, spec)
    if progress is not None:
        progress(T, T)

    def r(a: NDArray[Any]) -> NDArray[Any]:
        return a.reshape(M, E, *a.shape[1:])

    out: dict[str, F64] = {
        "x": r(xs),
        "u": r(us),
        "u_ce": r(uce),
        "u_dual": r(udu),
        "u_dual_eps": r(ude),
        "u_oracle": r(uor),
        "tr_Sigma": r(trS),
        "E_par_final": r(fe),
        "theta_final": r(ft),
    }
    if store_belief:
        out["theta_hat"] = r(ths)
        out["Sigma"] = r(Sigs)
    for name, idx in _SCALAR_NAMES:
        out[name] = r(scal[getattr(K, idx)])  # views of scal: no copies
    out["qp_path_dual"] = r(scal[C.I_PATH_DU].astype(np.int8))
    out["qp_path_dual_eps"] = r(scal[C.I_PATH_DE].astype(np.int8))
    return out


def simulate_post_learning(
    system: LinearSystem,
    cost: MPCCost,
    A_models: F64,
    B_models: F64,
    x0: F64,
    noise: F64,
    *,
    backend: Backend = "auto",
    threads: int | None = None,
    specialize: bool | None = None,
) -> dict[str, F64]:
    """Post-learning evaluation (decision 9): CE MPC (alpha = 0) with frozen models, no belief update.

    Parameters
    ----------
    A_models : ndarray, shape (K, E, n, n)
    B_models : ndarray, shape (K, E, n, m)
        Frozen models per evaluated model kind and episode.
    x0 : ndarray, shape (n,)
    noise : ndarray, shape (E, T, n)
        Post-learning noise, shared by every model of an episode.

    Returns
    -------
    dict of ndarray
        ``x`` (K, E, T+1, n), ``u`` (K, E, T, m), ``stage_cost`` (K, E, T).

    Other Parameters
    ----------------
    backend, threads, specialize
        As in :func:`simulate_learning` (the work is K x E x T).
    """
    if resolve_backend(backend) == "numba":
        spz = resolve_specialize(specialize, A_models.shape[0] * A_models.shape[1] * noise.shape[1])
        return _post_numba(system, cost, A_models, B_models, x0, noise, threads=threads, specialize=spz)
    K, E = A_models.shape[:2]
    T = noise.shape[1]
    n, m = system.n, system.m
    ce = CEPolicy(cost)
    x = np.broadcast_to(x0, (K, E, n)).copy()
    xs = np.empty((K, E, T + 1, n))
    us = np.empty((K, E, T, m))
    stage = np.empty((K, E, T))
    ws = None
    for t in range(T):
        xs[:, :, t] = x
        r = ce.solve_model(x, A_models, B_models, warm_start=ws)
        assert r.qp is not None
        ws = r.qp.active
        u = r.u
        us[:, :, t] = u
        stage[:, :, t] = np.einsum("...i,ij,...j->...", x, cost.Q, x) + np.einsum("...i,ij,...j->...", u, cost.R, u)
        x = x @ system.A.T + u @ system.B.T + noise[:, t][None]
    xs[:, :, T] = x
    return {"x": xs, "u": us, "stage_cost": stage}


def _post_numba(
    system: LinearSystem,
    cost: MPCCost,
    A_models: F64,
    B_models: F64,
    x0: F64,
    noise: F64,
    *,
    threads: int | None,
    specialize: bool,
) -> dict[str, F64]:
    from dualmpc._numba import closed_loop as K
    from dualmpc.exceptions import UncertifiedSolutionError

    nK, E = A_models.shape[:2]
    T = noise.shape[1]
    n, m = system.n, system.m
    npairs = nK * E
    Am = _c(A_models.reshape(npairs, n, n), dtype=np.float64)
    Bm = _c(B_models.reshape(npairs, n, m), dtype=np.float64)
    episode_idx = np.tile(np.arange(E), nK).astype(np.int64)
    xs = np.empty((npairs, T + 1, n))
    xs[:, 0] = x0
    us = np.empty((npairs, T, m))
    stage = np.empty((npairs, T))
    err = np.zeros(npairs, dtype=np.int8)
    noise_c = np.ascontiguousarray(noise, dtype=np.float64)  # a copy only if needed
    consts = (*_model_constants(system, cost, specialize),)

    kernel = K.post_kernel_fixed if specialize else K.post_kernel

    def work(a: int, b: int) -> None:
        kernel(a, b, Am, Bm, episode_idx, noise_c, *consts, xs, us, stage, err)  # type: ignore[call-arg]

    run_split(work, npairs, default_threads() if threads is None else threads)
    if np.any(err != C.ERR_NONE):
        raise UncertifiedSolutionError("post-learning: expected certified CE QP solutions, found a failure")
    return {
        "x": xs.reshape(nK, E, T + 1, n),
        "u": us.reshape(nK, E, T, m),
        "stage_cost": stage.reshape(nK, E, T),
    }
