"""The closed loop of Algorithm 1, every (applied method, episode) pair stepped together.

At each step ``t`` and for every applied method and episode (a batch of shape (M, E)):

1. CE shadow solve of eq:ce_mpc at the method's own belief -> ``u_ce``;
2. dual shadow solve of eq:dual_mpc at ``Sigma_t`` -> ``u_dual`` and at ``(1 + eps) Sigma_t``
   -> ``u_dual_eps``;
3. oracle solve (eq:ce_mpc with the true model) -> ``u_oracle``;
4. apply the method's input, propagate the true system with the episode's noise (the same
   noise for every method: D-NOISE-STREAMS);
5. record ``S_t`` (eq:St), ``G_t`` (eq:Gt), ``E_par`` (eq:Ecr), ``M_orc`` (eq:Morc), the stage
   cost, the exact and approximate information gain of the step and the convexity diagnostics,
   all at the belief before the update (D-INDEXING);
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
* ``bayes_optimal``: the Bayes-optimal dual controller of a scalar system with an unknown gain, by
  dynamic programming (:mod:`dualmpc.study.bayes`; numpy path);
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

Constraints (``spec.constraints``, D-CONSTRAINTS): every shadow solve (CE, dual at ``Sigma_t`` and
at ``(1 + eps) Sigma_t``, oracle) and the solves of ``ce_excite`` and ``thompson`` are the
constrained problems, on the numpy path only. Each (method, episode) carries its own ``u_prev``,
the input it applied at the previous step (``spec.u_init`` at ``t = 0``), and the shadow solves of
method ``i`` use method ``i``'s ``u_prev``, so ``S_t`` and ``G_t`` measure the constrained policies.
The loop then also returns the safety records of the true closed loop (D-SAFETY):
``violation`` (:func:`dualmpc.model.safety.violations`), ``slack_max`` and ``fallback`` of the
applied method's own QP. ``dual_horizon`` and ``bayes_optimal`` take no constraints yet.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dualmpc._runtime import Backend, resolve_backend
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ShapeError, UncertifiedSolutionError
from dualmpc.model.belief import Belief, blr_update_unchecked, mat
from dualmpc.model.information import info_weight_unchecked
from dualmpc.model.metrics import (
    covariance_sensitivity,
    information_gain_approx_unchecked,
    information_gain_unchecked,
    model_error_unchecked,
    oracle_mismatch,
    separation_gap,
    stage_cost,
)
from dualmpc.model.safety import violations
from dualmpc.policies.base import MPCCost, PolicyResult
from dualmpc.policies.mpc import CEPolicy, DualPolicy, OraclePolicy
from dualmpc.qp.box import BoxQPSolution
from dualmpc.qp.condense import condense
from dualmpc.results.schema import QP_INT_DTYPES, QP_INT_STEPS, STEP_SCALARS
from dualmpc.study.divergence import beyond_bound, blank_learning, breakdown_hint
from dualmpc.study.kernels import (
    resolve_specialize,
    simulate_learning_compiled,
)
from dualmpc.study.methods import ALL_METHODS, KERNEL_METHODS, check_constrained_methods
from dualmpc.study.spec import LearningSpec

__all__ = ["LearningSpec", "simulate_learning"]

F64 = NDArray[np.float64]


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
        SQP diagnostics of ``dual_horizon`` (-1, -1 and NaN for the other methods);
        ``diverged_step`` (M, E) int32: the first ``t`` whose state is beyond
        ``spec.divergence_bound`` or not finite, -1 if none. Such an episode is stopped there
        (D-DIVERGENCE): its outputs of the steps ``t .. T-1``, its states and beliefs after ``t``
        and its ``E_par_final`` and ``theta_final`` are NaN (integer codes -1).
        With ``store_belief=False`` ``theta_hat`` and ``Sigma`` are omitted (memory: ``Sigma`` is
        ``p^2`` numbers per pair and step). With ``spec.constraints`` also ``violation``
        (M, E, T+1, r) of :func:`dualmpc.model.safety.violations`, ``slack_max`` (M, E, T), the largest
        slack of the applied method's own QP at the step, and ``fallback`` (M, E, T) int8, 1 where that
        QP fell back to all-soft (-1 after a stop).

    Other Parameters
    ----------------
    backend : {"auto", "numba", "numpy"}
        The compiled kernels (default when numba is importable) or the numpy reference path;
        they agree to rounding (about 1e-12). With ``spec.constraints``: the numpy path
        (``"numba"`` raises :class:`~dualmpc.exceptions.OutOfRangeError` naming ``backend`` and
        ``constraints``).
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
    bound = float(spec.divergence_bound)
    if not bound > 0.0:
        raise OutOfRangeError(f"divergence_bound: expected a value > 0 (inf allowed), found {bound:g}")
    if not np.max(np.abs(spec.x0)) <= bound:
        raise OutOfRangeError(
            f"x0: expected a state within divergence_bound = {bound:g} (max |x0[i]|), found "
            f"max |x0[i]| = {np.max(np.abs(spec.x0)):g}"
        )
    if "bayes_optimal" in spec.methods and spec.bayes_policy is None:
        raise InvalidTypeError(
            "bayes_policy: expected a BayesOptimalPolicy in the LearningSpec for method 'bayes_optimal', found None"
        )
    constrained = spec.constraints is not None
    if constrained:
        check_constrained_methods(spec.methods)
        resolve_backend(backend, belief_form=spec.belief_form, constrained=True)  # "numba" raises
    needed = {"ce_excite": "excite", "thompson": "thompson"}
    draws = {} if draws is None else draws
    if spec.true_model not in ("fixed", "prior"):
        raise OutOfRangeError(f"true_model: expected 'fixed' or 'prior', found {spec.true_model!r}")
    if spec.true_model == "prior":
        want_t = (noise.shape[0], spec.system.p)
        got_t = None if "true_theta" not in draws else np.shape(draws["true_theta"])
        if got_t != want_t:
            raise ShapeError(f"draws['true_theta']: expected shape {want_t} for true_model 'prior', found {got_t}")
        # per-episode true models: the numpy path (D-TRUE-MODEL)
        return _simulate_learning_numpy(spec, noise, draws, progress=progress, store_belief=store_belief)
    for mth, key in needed.items():
        if mth in spec.methods:
            want = (noise.shape[0], noise.shape[1], spec.system.m if key == "excite" else spec.system.p)
            got = None if key not in draws else np.shape(draws[key])
            if got != want:
                raise ShapeError(f"draws[{key!r}]: expected shape {want} for method {mth!r}, found {got}")
    if resolve_backend(backend, belief_form=spec.belief_form, constrained=constrained) == "numba":
        spz = resolve_specialize(specialize, len(spec.methods) * noise.shape[0] * noise.shape[1])
        kern = [mth for mth in spec.methods if mth in KERNEL_METHODS]
        extra = [mth for mth in spec.methods if mth not in KERNEL_METHODS]
        if not extra:
            return _with_sqp_defaults(
                simulate_learning_compiled(
                    spec, noise, draws, store_belief=store_belief, threads=threads, progress=progress, specialize=spz
                )
            )
        parts = []
        if kern:
            sub = dataclasses.replace(spec, methods=tuple(kern))
            parts.append(
                _with_sqp_defaults(
                    simulate_learning_compiled(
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


def _qp_record(r: PolicyResult) -> dict[str, NDArray[Any]]:
    """``kkt``, ``path``, ``status``, ``nodes`` and ``gap`` of a result's QP (the all-soft re-solve's where it fell back)."""
    q = r.qp
    if isinstance(q, BoxQPSolution):
        return {"kkt": q.kkt, "path": q.path, "status": q.status, "nodes": q.nodes, "gap": q.gap}
    assert q is not None
    rec: dict[str, NDArray[Any]] = {
        "kkt": np.array(q.kkt),
        "path": np.array(q.path),
        "nodes": np.array(q.nodes),
        "gap": np.array(q.gap),
    }
    sub = r.info.get("fallback_qp")
    if sub is not None:
        idx = np.flatnonzero(np.asarray(r.info["fallback"]).reshape(-1))
        for key in rec:
            rec[key].reshape(-1)[idx] = np.asarray(getattr(sub, key)).reshape(-1)
    rec["status"] = np.asarray(r.info["status"])
    return rec


def _warm(r: PolicyResult) -> Any:
    """The working set to warm-start the next step's box QP from; None (a cold start) for a constrained QP.

    A constrained step's working set includes the rows of the items that fell back to all-soft, or of a
    tightened second solve, and the step's QPs are small: every constrained solve starts cold, so its
    answer does not depend on what the previous step did.
    """
    assert r.qp is not None
    if isinstance(r.qp, BoxQPSolution):
        return r.qp.active
    return None


def _dual_lambda_min_H(cost: MPCCost, x: F64, A: F64, B: F64, Sigma: F64, alpha: F64, sigma_w2: float) -> F64:
    """``lambda_min`` of the condensed Hessian of the dual QP (eq. (22)) with the ``alpha`` the policy used."""
    W = info_weight_unchecked(Sigma, sigma_w2, cost.n)
    L = cost.stage - np.asarray(alpha)[..., None, None] * W
    H = condense(A, B, x, L, cost.P, cost.N).H
    return np.asarray(np.linalg.eigvalsh(H)[..., 0])


def _slack_fallback(r: PolicyResult) -> tuple[F64, NDArray[np.int8]]:
    """The largest slack of each item's QP (0 without soft rows) and its fallback flag."""
    slack = np.asarray(r.info["slack"])
    return np.max(slack, axis=-1, initial=0.0), np.asarray(r.info["fallback"]).astype(np.int8)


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
    cons = spec.constraints
    ce = CEPolicy(cost, constraints=cons)
    dual = DualPolicy(
        cost,
        alpha=spec.alpha,
        sigma_w2=s2,
        nonconvex=spec.nonconvex,  # type: ignore[arg-type]
        node_limit=spec.node_limit,
        constraints=cons,
    )
    oracle = OraclePolicy(cost, sysm, constraints=cons)
    excite = ExcitedCEPolicy(cost, variance=spec.excitation_var, decay=spec.excitation_decay, constraints=cons)
    thompson = ThompsonPolicy(cost, constraints=cons)
    horizon = HorizonDualPolicy(
        cost,
        alpha=spec.alpha,
        sigma_w2=s2,
        max_iter=spec.horizon_max_iter,
        tol=spec.horizon_tol,
        nonconvex="raise" if spec.nonconvex == "raise" else "global",
    )
    if spec.true_model == "prior":  # each episode's own true model (D-TRUE-MODEL), shapes (E, ...)
        theta_star = np.asarray(draws["true_theta"], dtype=float)
        Th_true = mat(theta_star, n)
        A_true, B_true = Th_true[..., :n], Th_true[..., n:]
    else:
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
    u_init = np.zeros(m) if spec.u_init is None else np.asarray(spec.u_init, dtype=float)
    # each (method, episode)'s previous input u_{t-1}: the rate limits of its own and its shadow solves
    u_prev = np.broadcast_to(u_init, (M, E, m)).copy() if cons is not None else None

    def stop_diverged(t: int) -> bool:
        """Flag the episodes whose state at ``t`` is beyond the bound; give every stopped one placeholders.

        The batch keeps stepping together: a stopped episode goes on from ``x0`` and the prior, and
        :func:`blank_learning` blanks what it computes. True when every episode has stopped.
        """
        nonlocal x, theta, Sigma, u_prev
        new = beyond_bound(x, spec.divergence_bound) & (div < 0)
        div[new] = t
        stopped = div >= 0
        if np.any(stopped):
            x = np.where(stopped[..., None], spec.x0, x)
            theta = np.where(stopped[..., None], spec.theta0, theta)
            Sigma = np.where(stopped[..., None, None], spec.Sigma0, Sigma)
            if u_prev is not None:
                u_prev = np.where(stopped[..., None], u_init, u_prev)
        return bool(np.all(stopped))

    for key in ("u", "u_ce", "u_dual", "u_dual_eps", "u_oracle"):
        out[key] = np.empty((M, E, T, m))
    for key in STEP_SCALARS:
        out[key] = np.empty((M, E, T))
    for key in QP_INT_STEPS:
        out[key] = np.empty((M, E, T), dtype=QP_INT_DTYPES[key])
    _with_sqp_defaults(out)
    if cons is not None:
        out["slack_max"] = np.full((M, E, T), np.nan)
        out["fallback"] = np.full((M, E, T), -1, dtype=np.int8)

    div: NDArray[Any] = np.full((M, E), -1, dtype=np.int32)
    ws_ce = ws_du = ws_de = ws_or = ws_ts = None
    try:
        for t in range(T):
            out["x"][:, :, t] = x
            record_belief(t)
            if stop_diverged(t):
                break
            Theta = mat(theta, n)
            A_hat, B_hat = Theta[..., :n], Theta[..., n:]
            r_ce = ce.solve_model(x, A_hat, B_hat, warm_start=ws_ce, u_prev=u_prev, Sigma=Sigma)
            r_du = dual.solve_model(x, A_hat, B_hat, Sigma, warm_start=ws_du, u_prev=u_prev)
            r_de = dual.solve_model(x, A_hat, B_hat, (1.0 + spec.eps) * Sigma, warm_start=ws_de, u_prev=u_prev)
            if spec.true_model == "prior":  # the oracle: CE with the true model (which it does not back off from)
                ce_true = ce if cons is None else CEPolicy(cost, constraints=dataclasses.replace(cons, tighten="none"))
                r_or = ce_true.solve_model(x, A_true, B_true, warm_start=ws_or, u_prev=u_prev)
            else:
                r_or = oracle(x, warm_start=ws_or, u_prev=u_prev)
            assert r_ce.qp is not None and r_du.qp is not None and r_de.qp is not None and r_or.qp is not None
            ws_ce, ws_du, ws_de, ws_or = _warm(r_ce), _warm(r_du), _warm(r_de), _warm(r_or)
            rec = {"ce": _qp_record(r_ce), "dual": _qp_record(r_du), "dual_eps": _qp_record(r_de),
                   "oracle": _qp_record(r_or)}  # fmt: skip
            shadows: dict[str, PolicyResult] = {"dual": r_du, "ce": r_ce, "oracle": r_or}
            u = np.empty((M, E, m))
            kkt = np.maximum.reduce([rec[k]["kkt"] for k in ("ce", "dual", "dual_eps", "oracle")])
            for i, mth in enumerate(spec.methods):
                own: PolicyResult | None = None  # the applied method's own QP (for its slack and fallback)
                if mth in shadows:
                    own = shadows[mth]
                    u[i] = own.u[i]
                elif mth == "ce_excite":
                    own = r_ce
                    u_p = None if u_prev is None else u_prev[i]
                    u[i] = excite.excite(r_ce.u[i], draws["excite"][:, t], t, u_prev=u_p)
                elif mth == "thompson":
                    r_ts = thompson.solve_sample(
                        x[i], theta[i], Sigma[i], draws["thompson"][:, t], warm_start=ws_ts,
                        u_prev=None if u_prev is None else u_prev[i],
                    )  # fmt: skip
                    assert r_ts.qp is not None
                    ws_ts = _warm(r_ts)
                    u[i] = r_ts.u
                    kkt[i] = np.maximum(kkt[i], _qp_record(r_ts)["kkt"])
                    if cons is not None:
                        out["slack_max"][i, :, t], out["fallback"][i, :, t] = _slack_fallback(r_ts)
                elif mth == "bayes_optimal":  # the DP's input at the method's own belief (D-BAYES-OPTIMAL)
                    u[i] = spec.bayes_policy(x[i], Belief(theta[i], Sigma[i], n, validate=False), t=t).u
                else:  # dual_horizon, from the step's fixed-covariance dual plan
                    assert r_du.U is not None
                    r_hz = horizon.solve_model(x[i], A_hat[i], B_hat[i], Sigma[i], U0=r_du.U[i])
                    u[i] = r_hz.u
                    out["sqp_iterations"][i, :, t] = r_hz.iterations
                    out["sqp_status"][i, :, t] = r_hz.status
                    out["sqp_residual"][i, :, t] = r_hz.residual
                if cons is not None and own is not None:
                    slack_i, fb_i = _slack_fallback(own)
                    out["slack_max"][i, :, t], out["fallback"][i, :, t] = slack_i[i], fb_i[i]
            w = noise[:, t][None, :, :]
            if spec.true_model == "prior":
                x_next = np.einsum("eij,mej->mei", A_true, x) + np.einsum("eij,mej->mei", B_true, u) + w
            else:
                x_next = x @ sysm.A.T + u @ sysm.B.T + w

            z = np.concatenate([x, u], axis=-1)
            out["u"][:, :, t] = u
            out["u_ce"][:, :, t] = r_ce.u
            out["u_dual"][:, :, t] = r_du.u
            out["u_dual_eps"][:, :, t] = r_de.u
            out["u_oracle"][:, :, t] = r_or.u
            out["S"][:, :, t] = separation_gap(r_du.u, r_ce.u)
            out["G"][:, :, t] = covariance_sensitivity(r_de.u, r_du.u, Sigma, eps=spec.eps)
            out["E_par"][:, :, t] = model_error_unchecked(theta, theta_star)
            out["M_orc"][:, :, t] = oracle_mismatch(u, r_or.u)
            out["stage_cost"][:, :, t] = stage_cost(x, u, Q=cost.Q, R=cost.R)
            out["info_gain"][:, :, t] = information_gain_unchecked(Sigma, z, s2, n)
            out["info_gain_approx"][:, :, t] = information_gain_approx_unchecked(Sigma, z, s2, n)
            out["lambda_min_L"][:, :, t] = r_du.lambda_min_L
            if isinstance(r_du.qp, BoxQPSolution) and isinstance(r_de.qp, BoxQPSolution):
                out["lambda_min_H"][:, :, t] = r_du.qp.lambda_min
                out["lambda_min_H_eps"][:, :, t] = r_de.qp.lambda_min
            else:  # the constrained QP's solution carries no eigenvalue: from its condensed Hessian
                assert r_du.alpha is not None and r_de.alpha is not None
                out["lambda_min_H"][:, :, t] = _dual_lambda_min_H(cost, x, A_hat, B_hat, Sigma, r_du.alpha, s2)
                out["lambda_min_H_eps"][:, :, t] = _dual_lambda_min_H(
                    cost, x, A_hat, B_hat, (1.0 + spec.eps) * Sigma, r_de.alpha, s2
                )
            out["kkt_max"][:, :, t] = kkt
            for sfx in ("dual", "dual_eps"):
                r_q = rec[sfx]
                out[f"qp_path_{sfx}"][:, :, t] = r_q["path"]
                out[f"qp_status_{sfx}"][:, :, t] = r_q["status"]
                out[f"qp_nodes_{sfx}"][:, :, t] = r_q["nodes"]
                out[f"qp_gap_{sfx}"][:, :, t] = np.maximum(r_q["gap"], 0.0)

            theta, Sigma = blr_update_unchecked(theta, Sigma, z, x_next, s2, spec.belief_form)
            x = x_next
            if u_prev is not None:
                u_prev = u
            if progress is not None:
                progress(t + 1, T)
        else:
            out["x"][:, :, T] = x
            record_belief(T)
            stop_diverged(T)
    except UncertifiedSolutionError as exc:
        raise UncertifiedSolutionError(f"{exc}{breakdown_hint(x)}") from exc
    out["E_par_final"] = model_error_unchecked(theta, theta_star)
    out["theta_final"] = theta
    out["diverged_step"] = div
    blank_learning(out, div)
    if cons is not None:  # the safety of the true closed loop (D-SAFETY), from its blanked trajectories
        out["violation"] = violations(out["x"], out["u"], x_min=cons.x_min, x_max=cons.x_max, C=cons.C, D=cons.D,
                                      d=cons.d)  # fmt: skip
    return out
