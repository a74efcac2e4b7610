"""The compiled path of the closed loop: the arguments of the kernels of :mod:`dualmpc._numba.closed_loop`.

The numpy reference path (:mod:`dualmpc.study.closed_loop`, :mod:`dualmpc.study.post_learning`) and this
one agree to rounding (about 1e-12). Studies of at least :data:`SPECIALIZE_WORK` item-steps run kernels
compiled for the system's sizes (decision D-SPECIALIZE).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dualmpc import _codes as C
from dualmpc._runtime import default_threads, run_split
from dualmpc.exceptions import InvalidTypeError
from dualmpc.model.systems import LinearSystem
from dualmpc.policies.base import MPCCost
from dualmpc.results.schema import QP_INT_DTYPES
from dualmpc.study.divergence import blank_learning, breakdown_hint
from dualmpc.study.spec import LearningSpec

__all__ = [
    "SPECIALIZE_WORK",
    "excitation_std",
    "resolve_specialize",
    "simulate_learning_compiled",
    "simulate_post_learning_compiled",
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
    ("qp_gap_dual", "I_GAP_DU"),
    ("qp_gap_dual_eps", "I_GAP_DE"),
)


def _raise_kernel_error(err: NDArray[np.int8], spec: LearningSpec, xs: F64) -> None:
    from dualmpc.exceptions import NonConvexError, ProblemTooLargeError, UncertifiedSolutionError

    codes = set(np.unique(err).tolist()) - {C.ERR_NONE}
    if not codes:
        return
    if C.ERR_NONCONVEX in codes:
        raise NonConvexError(
            f"alpha: expected alpha below the largest value that keeps the dual QP convex (nonconvex='raise'), "
            f"found alpha = {spec.alpha:g} with a non-convex dual QP; use nonconvex='global' (exact) or 'clip'"
        )
    if C.ERR_TOO_LARGE in codes:  # only a QP the compiled kernel could not hand to branch and bound
        raise ProblemTooLargeError(
            f"cost.N: expected a horizon whose non-convex dual QPs the compiled kernel can solve, found N = "
            f"{spec.cost.N} (N * m = {spec.cost.N * spec.cost.m} inputs) with study.alpha = {spec.alpha:g}; run it "
            "with backend='numpy', shorten cost.N, lower study.alpha or set study.nonconvex = 'clip'"
        )
    if C.ERR_BELIEF in codes:
        raise UncertifiedSolutionError(
            "Sigma: expected positive definite covariances (the innovation's, and the posterior's for thompson's "
            "samples), found a failed Cholesky factorisation" + breakdown_hint(xs[err != C.ERR_NONE])
        )
    raise UncertifiedSolutionError(
        "solve_box_qp: expected certified QP solutions (KKT residual <= 1e-10), found a failure"
        + breakdown_hint(xs[err != C.ERR_NONE])
    )


def excitation_std(spec: LearningSpec, steps: int) -> F64:
    """Standard deviation of ``ce_excite``'s excitation at ``t = 0 .. steps-1``."""
    from dualmpc.policies.exploration import ExcitedCEPolicy

    return ExcitedCEPolicy(spec.cost, variance=spec.excitation_var, decay=spec.excitation_decay).std(
        np.arange(steps, dtype=float)
    )


def simulate_learning_compiled(
    spec: LearningSpec,
    noise: F64,
    draws: dict[str, F64],
    *,
    store_belief: bool,
    threads: int | None,
    progress: Callable[[int, int], None] | None,
    specialize: bool,
) -> dict[str, F64]:
    """Algorithm 1 on the compiled kernels: the arguments of :func:`simulate_learning` (the kernel methods only)."""
    from dualmpc._numba import closed_loop as K

    sysm, cost = spec.system, spec.cost
    n, m, p = sysm.n, sysm.m, sysm.p
    E, T = noise.shape[0], noise.shape[1]
    M = len(spec.methods)
    npairs = M * E
    method_code = np.repeat([C.METHOD_CODES[mth] for mth in spec.methods], E).astype(np.int64)
    episode_idx = np.tile(np.arange(E), M).astype(np.int64)
    xs = np.full((npairs, T + 1, n), np.nan)  # NaN where a stopped or failed pair wrote nothing
    us = np.empty((npairs, T, m))
    uce, udu, ude, uor = (np.empty((npairs, T, m)) for _ in range(4))
    ths = np.empty((npairs, T + 1, p)) if store_belief else np.empty((npairs, 1, p))
    Sigs = np.empty((npairs, T + 1, p, p)) if store_belief else np.empty((npairs, 1, p, p))
    trS = np.empty((npairs, T + 1))
    scal = np.empty((C.N_SCAL, npairs, T))  # one contiguous (pairs, T) block per scalar
    fe = np.empty(npairs)
    ft = np.empty((npairs, p))
    err = np.zeros(npairs, dtype=np.int8)
    div = np.full(npairs, -1, dtype=np.int32)
    noise_c = np.ascontiguousarray(noise, dtype=np.float64)  # a copy only if needed
    consts = (
        *_model_constants(sysm, cost, specialize),
        float(sysm.sigma_w2),
        float(spec.alpha),
        float(spec.eps),
        _c(spec.theta0, dtype=np.float64),
        _c(spec.Sigma0, dtype=np.float64),
        _c(spec.x0, dtype=np.float64),
        float(spec.divergence_bound),
        spec.belief_form == "joseph",
        C.NONCONVEX_CODES[spec.nonconvex],
        0.9,
        int(spec.node_limit),
        bool(store_belief),
        _c(draws["excite"]) if "excite" in draws else np.zeros((1, 1, 1)),
        _c(excitation_std(spec, T)),
        _c(draws["thompson"]) if "thompson" in draws else np.zeros((1, 1, 1)),
    )

    kernel = K.learn_kernel_fixed if specialize else K.learn_kernel

    def work(a: int, b: int) -> None:
        kernel(  # type: ignore[call-arg]
            a, b, method_code, episode_idx, noise_c, *consts,
            xs, us, uce, udu, ude, uor, ths, Sigs, trS, scal, fe, ft, err, div,
        )  # fmt: skip

    run_split(work, npairs, default_threads() if threads is None else threads)
    _raise_kernel_error(err, spec, xs)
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
    ints = (
        ("qp_path_dual", C.I_PATH_DU), ("qp_path_dual_eps", C.I_PATH_DE), ("qp_status_dual", C.I_STAT_DU),
        ("qp_status_dual_eps", C.I_STAT_DE), ("qp_nodes_dual", C.I_NODES_DU), ("qp_nodes_dual_eps", C.I_NODES_DE),
    )  # fmt: skip
    if np.any(div >= 0):  # the steps a stopped pair never reached hold no numbers yet: no casts of them
        never = np.arange(T)[None, :] >= np.where(div >= 0, div, T)[:, None]
        for _, slot in ints:
            scal[slot][never] = -1
    for name, slot in ints:
        out[name] = r(scal[slot].astype(QP_INT_DTYPES[name]))
    out["diverged_step"] = r(div)
    blank_learning(out, out["diverged_step"])
    return out


def simulate_post_learning_compiled(
    system: LinearSystem,
    cost: MPCCost,
    A_models: F64,
    B_models: F64,
    x0: F64,
    noise: F64,
    *,
    threads: int | None,
    specialize: bool,
    divergence_bound: float,
) -> dict[str, F64]:
    """The post-learning evaluation on the compiled kernels (:func:`dualmpc.study.post_learning.simulate_post_learning`)."""
    from dualmpc._numba import closed_loop as K
    from dualmpc.exceptions import UncertifiedSolutionError

    nK, E = A_models.shape[:2]
    T = noise.shape[1]
    n, m = system.n, system.m
    npairs = nK * E
    Am = _c(A_models.reshape(npairs, n, n), dtype=np.float64)
    Bm = _c(B_models.reshape(npairs, n, m), dtype=np.float64)
    episode_idx = np.tile(np.arange(E), nK).astype(np.int64)
    xs = np.full((npairs, T + 1, n), np.nan)  # NaN where a stopped or failed pair wrote nothing
    xs[:, 0] = x0
    us = np.empty((npairs, T, m))
    stage = np.empty((npairs, T))
    err = np.zeros(npairs, dtype=np.int8)
    div = np.full(npairs, -1, dtype=np.int32)
    noise_c = np.ascontiguousarray(noise, dtype=np.float64)  # a copy only if needed
    consts = (*_model_constants(system, cost, specialize), float(divergence_bound))

    kernel = K.post_kernel_fixed if specialize else K.post_kernel

    def work(a: int, b: int) -> None:
        kernel(a, b, Am, Bm, episode_idx, noise_c, *consts, xs, us, stage, err, div)  # type: ignore[call-arg]

    run_split(work, npairs, default_threads() if threads is None else threads)
    if np.any(err != C.ERR_NONE):
        raise UncertifiedSolutionError(
            "post-learning: expected certified CE QP solutions, found a failure" + breakdown_hint(xs[err != C.ERR_NONE])
        )
    return {
        "x": xs.reshape(nK, E, T + 1, n),
        "u": us.reshape(nK, E, T, m),
        "stage_cost": stage.reshape(nK, E, T),
        "diverged_step": div.reshape(nK, E),
    }
