"""Exact covariance sensitivity of the dual MPC (beyond the paper: the ``eps -> 0`` limit of eq:Gt).

The paper's ``G_t`` (eq:Gt) is a forward difference along the ray ``Sigma -> (1 + eps) Sigma``
with ``eps = 0.05``; Proposition 5.2 ("Dependence on covariance") says it tends to the directional
derivative of ``u_dual(x_t, theta_hat_t, Sigma)`` along that ray as ``eps -> 0`` when the active
set of eq:dual_mpc is locally constant and LICQ holds. This module computes that derivative
exactly, from the optimality conditions of the QP on its active set, and says where the
proposition's assumptions fail.

The derivative
--------------
``W`` (eq:W) is linear in ``Sigma``, so along the ray the condensed dual QP is

    H(eps) = H_ce - alpha (1 + eps) H_W,    f(eps) = f_ce - alpha (1 + eps) f_W,

where ``(H_ce, f_ce)`` is the condensed CE cost (``condense(A, B, x, blkdiag(Q, R), P, N)``) and
``(H_W, f_W)`` the condensed data of ``sum_{k<N} z_k' W(Sigma) z_k`` without a terminal term
(``condense(A, B, x, W, 0, N)``). With the active set of the minimiser ``u`` fixed (free set ``F``,
active bounds ``A``), stationarity on the free set, ``(H u + f)_F = 0``, differentiated at
``eps = 0`` gives

    du_F/deps = -H_FF^{-1} (dH_FF u_F + dH_FA u_A + df_F),   du_A/deps = 0,

with ``dH = -alpha H_W`` and ``df = -alpha f_W``, i.e. ``du_F/deps = alpha H_FF^{-1} (H_W u + f_W)_F``.
The exact sensitivity is ``G_exact = ||du_0/deps||_2 / ||Sigma||_F``, the limit of eq:Gt.

Where it holds (the flags)
--------------------------
* ``active_set_change``: the active set at ``Sigma`` differs from the one at ``(1 + eps) Sigma``
  for the given ``eps`` (the study's 0.05): the finite difference of eq:Gt then spans a kink of
  the piecewise-smooth policy and need not be close to the derivative.
* ``weakly_active``: a bound with a (near-)zero multiplier, ``|g_i| <= weak_tol * (1 + max|f| +
  max|H u|)`` at an active bound (``g = H u + f``), or a free variable within ``weak_tol * (1 +
  |bound|)`` of a bound. Strict complementarity fails there, the active set changes for
  arbitrarily small ``eps`` and the derivative is one-sided: ``G_exact`` is the derivative on
  the face of the returned minimiser, not necessarily the limit of eq:Gt.
* ``nonconvex``: the condensed Hessian is not positive definite (D-NONCONVEX; the paper's
  own ``alpha = 1`` early on). Assumption 5.1 (iii) fails; the returned minimiser is the exact
  global one over the box (face enumeration) and ``G_exact`` is the derivative of the
  stationary point of its face when ``H_FF`` is positive definite (``face_pd``; the global
  minimiser stays on that face for small ``eps`` unless another face ties). Where ``H_FF`` is
  not positive definite the derivative is undefined and ``G_exact`` is NaN.

:func:`add_exact_sensitivity` computes all of this **post hoc** for a full results Dataset: it
recomputes the dual QP at every logged belief ``(x_t, theta_hat_t, Sigma_t)`` of every method and
episode (numpy, vectorised over the whole batch; QPs by :func:`~dualmpc.qp.box.solve_box_qp`),
and never enters the closed loop.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import xarray as xr
from numpy.typing import ArrayLike, NDArray

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ResultsError, ShapeError
from dualmpc.model.belief import mat
from dualmpc.model.information import info_weight_unchecked, max_alpha_pencil
from dualmpc.policies.base import MPCCost
from dualmpc.qp.box import solve_box_qp
from dualmpc.qp.condense import condense
from dualmpc.results.schema import SENSITIVITY_VARIABLES
from dualmpc.study.config import StudyConfig

__all__ = ["DualSensitivity", "add_exact_sensitivity", "dual_sensitivity"]

F64 = NDArray[np.float64]
B8 = NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class DualSensitivity:
    """The dual policy's first input and its exact derivative along ``Sigma -> (1 + eps) Sigma``.

    Attributes
    ----------
    u : ndarray, shape (..., m)
        First input ``u_0`` of eq:dual_mpc at ``Sigma``.
    U : ndarray, shape (..., N, m)
        The planned inputs.
    du : ndarray, shape (..., m)
        ``d u_0 / d eps`` at ``eps = 0`` (NaN where undefined).
    dU : ndarray, shape (..., N, m)
        The derivative of the whole plan.
    G_exact : ndarray, shape (...)
        ``||du||_2 / ||Sigma||_F``, the ``eps -> 0`` limit of eq:Gt.
    G_fd : ndarray, shape (...)
        The forward difference of eq:Gt at the given ``eps``, recomputed.
    active, active_eps : ndarray of int8, shape (..., N m)
        Active sets (-1 lower, 0 free, +1 upper) at ``Sigma`` and at ``(1 + eps) Sigma``.
    active_set_change, weakly_active, nonconvex : ndarray of bool, shape (...)
        The flags of the module notes.
    face_pd : ndarray of bool, shape (...)
        Whether ``H_FF`` (the Hessian on the free set) is positive definite: the derivative exists.
    lambda_min_H : ndarray, shape (...)
        Smallest eigenvalue of the condensed Hessian.
    lambda_min_HFF : ndarray, shape (...)
        Smallest eigenvalue of ``H_FF`` (``inf`` where no input is free).
    margin : ndarray, shape (...)
        The smallest relative multiplier or distance to a bound that ``weakly_active`` compares
        with its tolerance (``inf`` without bounds).
    alpha : ndarray, shape (...)
        The exploration weight used (below the requested one only where clipped).
    """

    u: F64
    U: F64
    du: F64
    dU: F64
    G_exact: F64
    G_fd: F64
    active: NDArray[np.int8]
    active_eps: NDArray[np.int8]
    active_set_change: B8
    weakly_active: B8
    nonconvex: B8
    face_pd: B8
    lambda_min_H: F64
    lambda_min_HFF: F64
    margin: F64
    alpha: F64


def _face_derivative(H: F64, rhs: F64, active: NDArray[np.int8], *, pd_tol: float) -> tuple[F64, B8, F64]:
    """``dU`` with ``dU_F = H_FF^{-1} rhs_F``, ``dU_A = 0`` on the face of ``active`` (batched).

    Returns ``dU`` (NaN where ``H_FF`` is not positive definite), ``face_pd`` and
    ``lambda_min(H_FF)`` (``inf`` where no variable is free).
    """
    free = active == 0
    k = H.shape[-1]
    lam_all = np.linalg.eigvalsh(H)
    hscale = np.maximum(1.0, np.max(np.abs(lam_all), axis=-1, initial=0.0))
    eye = np.eye(k, dtype=bool)
    both = free[..., :, None] & free[..., None, :]
    # fixed rows and columns get hscale >= lambda_max(H_FF) on the diagonal, so the smallest eigenvalue of this
    # matrix is lambda_min(H_FF) whenever a variable is free
    Mf = np.where(both, H, np.where(eye & ~free[..., :, None], hscale[..., None, None], 0.0))
    lam_f = np.linalg.eigvalsh(Mf)[..., 0] if k else np.full(H.shape[:-2], np.inf)
    any_free = np.any(free, axis=-1)
    lam_ff = np.where(any_free, lam_f, np.inf)
    face_pd = lam_ff > pd_tol * hscale
    safe = np.where(face_pd[..., None, None], Mf, np.eye(k))
    b = np.where(free, rhs, 0.0)
    dU = np.linalg.solve(safe, b[..., None])[..., 0]
    # one step of iterative refinement (as the QP solver's face solves)
    dU = dU + np.linalg.solve(safe, (b - np.einsum("...ij,...j->...i", safe, dU))[..., None])[..., 0]
    dU = np.where(free, dU, 0.0)
    return np.where(face_pd[..., None], dU, np.nan), face_pd, lam_ff


def _weak(H: F64, f: F64, lb: F64, ub: F64, u: F64, active: NDArray[np.int8], weak_tol: float) -> tuple[B8, F64]:
    """Weak activity: relative multiplier at active bounds, relative distance to a bound of free variables."""
    Hu = np.einsum("...ij,...j->...i", H, u)
    g = Hu + f
    gscale = 1.0 + np.max(np.abs(f), axis=-1, initial=0.0) + np.max(np.abs(Hu), axis=-1, initial=0.0)
    fixed_box = lb >= ub  # a variable with lb = ub has no complementarity to lose
    mult = np.abs(g) / gscale[..., None]
    dist = np.minimum(u - lb, ub - u) / (1.0 + np.maximum(np.abs(lb), np.abs(ub)))
    rel = np.where(fixed_box, np.inf, np.where(active != 0, mult, dist))
    margin = np.min(rel, axis=-1, initial=np.inf)
    return margin <= weak_tol, margin


def dual_sensitivity(
    x: ArrayLike,
    A: ArrayLike,
    B: ArrayLike,
    Sigma: ArrayLike,
    *,
    cost: MPCCost,
    alpha: float,
    sigma_w2: float,
    eps: float = 0.05,
    weak_tol: float = 1e-7,
    pd_tol: float = 1e-12,
    clip_fraction: float | None = None,
    backend: Literal["auto", "numba", "numpy"] = "auto",
) -> DualSensitivity:
    """Exact derivative of the dual policy's first input along ``Sigma -> (1 + eps) Sigma`` (eq:Gt, Prop. 5.2).

    Batched over leading dimensions (they broadcast). See the module notes for the formula
    and the flags.

    Parameters
    ----------
    x : array_like, shape (..., n)
        States.
    A : array_like, shape (..., n, n)
    B : array_like, shape (..., n, m)
        The model the dual MPC plans with (the posterior mean).
    Sigma : array_like, shape (..., p, p)
        Posterior covariance of ``theta = vec([A B])``, ``p = n (n + m)`` (positive semidefinite).
    cost : MPCCost
        ``Q, R, P, N`` and the input box.
    alpha : float
        Exploration weight (>= 0).
    sigma_w2 : float
        Noise variance in ``W`` (eq:W), > 0.
    eps : float
        The finite perturbation for ``active_set_change`` and ``G_fd`` (the study's 0.05).
    weak_tol : float
        Relative tolerance of ``weakly_active``.
    pd_tol : float
        ``H`` (or ``H_FF``) counts as positive definite when ``lambda_min > pd_tol * max(1, |lambda|_max)``
        (the QP solver's rule).
    clip_fraction : float, optional
        Reproduce ``DualPolicy(nonconvex="clip")``: ``alpha`` clipped to ``clip_fraction`` times the
        largest alpha keeping the Hessian positive definite. Where clipped, the weight ``alpha (1 +
        eps)`` of ``H_W`` stays at its cap along the ray, so the QP, and the input, do not change:
        the derivative is 0.
    backend : {"auto", "numba", "numpy"}
        Backend of :func:`~dualmpc.qp.box.solve_box_qp`.

    Returns
    -------
    DualSensitivity
    """
    if not isinstance(cost, MPCCost):
        raise InvalidTypeError(f"cost: expected an MPCCost, found {type(cost).__name__}")
    n, m = cost.n, cost.m
    p = n * (n + m)
    xa = v.array("x", x, (n,))
    Aa = v.array("A", A, (n, n))
    Ba = v.array("B", B, (n, m))
    Sa = v.positive_definite("Sigma", v.array("Sigma", Sigma, (p, p)), semi=True)
    a = v.scalar("alpha", alpha, low=0.0)
    s2 = v.scalar("sigma_w2", sigma_w2, low=0.0, low_open=True)
    e = v.scalar("eps", eps, low=0.0, low_open=True)
    wt = v.scalar("weak_tol", weak_tol, low=0.0)
    pt = v.scalar("pd_tol", pd_tol, low=0.0)
    if clip_fraction is not None:
        clip_fraction = v.scalar("clip_fraction", clip_fraction, low=0.0, high=1.0, low_open=True, high_open=True)
    if backend not in ("auto", "numba", "numpy"):
        raise OutOfRangeError(f"backend: expected 'auto', 'numba' or 'numpy', found {backend!r}")
    return _dual_sensitivity(xa, Aa, Ba, Sa, cost, a, s2, e, wt, pt, clip_fraction, backend)


def _dual_sensitivity(
    x: F64,
    A: F64,
    B: F64,
    Sigma: F64,
    cost: MPCCost,
    alpha: float,
    sigma_w2: float,
    eps: float,
    weak_tol: float,
    pd_tol: float,
    clip_fraction: float | None,
    backend: Literal["auto", "numba", "numpy"],
) -> DualSensitivity:
    n, m, N = cost.n, cost.m, cost.N
    W = info_weight_unchecked(Sigma, sigma_w2, n)
    ce = condense(A, B, x, cost.stage, cost.P, N)
    cw = condense(A, B, x, W, np.zeros_like(cost.P), N)
    batch = np.broadcast_shapes(ce.H.shape[:-2], ce.f.shape[:-1], cw.H.shape[:-2], cw.f.shape[:-1])
    k = N * m
    H_ce = np.broadcast_to(ce.H, (*batch, k, k))
    f_ce = np.broadcast_to(ce.f, (*batch, k))
    H_w = np.broadcast_to(cw.H, (*batch, k, k))
    f_w = np.broadcast_to(cw.f, (*batch, k))
    # the weight of (H_W, f_W) along the ray: w(eps) = alpha (1 + eps), or min(alpha (1 + eps), cap) when clipped
    w0 = np.full(batch, alpha)
    w_eps = np.full(batch, alpha * (1.0 + eps))
    dw = np.full(batch, alpha)
    if clip_fraction is not None and alpha > 0.0:
        cap = clip_fraction * np.broadcast_to(max_alpha_pencil(ce.H, cw.H), batch)
        w0 = np.minimum(alpha, cap)
        # DualPolicy clips alpha against the Hessian of (1 + eps) Sigma, whose H_W is (1 + eps) H_W
        w_eps = (1.0 + eps) * np.minimum(alpha, cap / (1.0 + eps))
        dw = np.where(alpha < cap, alpha, 0.0)
    H = H_ce - w0[..., None, None] * H_w
    f = f_ce - w0[..., None] * f_w
    H_e = H_ce - w_eps[..., None, None] * H_w
    f_e = f_ce - w_eps[..., None] * f_w
    lb, ub = cost.lb, cost.ub
    sol = solve_box_qp(H, f, lb, ub, nonconvex="global", validate=False, backend=backend)
    sol_e = solve_box_qp(H_e, f_e, lb, ub, nonconvex="global", validate=False, backend=backend)
    u = sol.u
    lam = np.linalg.eigvalsh(H)
    lam_min: F64 = np.asarray(lam[..., 0], dtype=np.float64)
    nonconvex = lam_min <= pd_tol * np.maximum(1.0, np.max(np.abs(lam), axis=-1))
    rhs = dw[..., None] * (np.einsum("...ij,...j->...i", H_w, u) + f_w)
    dU, face_pd, lam_ff = _face_derivative(H, rhs, sol.active, pd_tol=pd_tol)
    lbb = np.broadcast_to(lb, (*batch, k))
    ubb = np.broadcast_to(ub, (*batch, k))
    weak, margin = _weak(H, f, lbb, ubb, u, sol.active, weak_tol)
    snorm = np.broadcast_to(np.linalg.norm(Sigma, axis=(-2, -1)), batch)
    U = u.reshape(*batch, N, m)
    dUr = dU.reshape(*batch, N, m)
    du = dUr[..., 0, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        G_exact = np.linalg.norm(du, axis=-1) / snorm
        G_fd = np.linalg.norm(sol_e.u[..., :m] - u[..., :m], axis=-1) / (eps * snorm)
    return DualSensitivity(
        u=U[..., 0, :],
        U=U,
        du=du,
        dU=dUr,
        G_exact=G_exact,
        G_fd=G_fd,
        active=sol.active,
        active_eps=sol_e.active,
        active_set_change=np.any(sol.active != sol_e.active, axis=-1),
        weakly_active=weak,
        nonconvex=nonconvex,
        face_pd=face_pd,
        lambda_min_H=lam_min,
        lambda_min_HFF=lam_ff,
        margin=margin,
        alpha=w0,
    )


def _config_of(ds: xr.Dataset, config: StudyConfig | None) -> StudyConfig:
    if config is not None:
        if not isinstance(config, StudyConfig):
            raise InvalidTypeError(f"config: expected a StudyConfig, found {type(config).__name__}")
        return config
    text = ds.attrs.get("config_toml")
    if not isinstance(text, str):
        raise ResultsError("config: expected a StudyConfig or a Dataset with the attribute config_toml, found neither")
    return StudyConfig.from_dict(tomllib.loads(text))


def add_exact_sensitivity(
    ds: xr.Dataset,
    config: StudyConfig | None = None,
    *,
    weak_tol: float = 1e-7,
    backend: Literal["auto", "numba", "numpy"] = "auto",
) -> xr.Dataset:
    """A copy of the full results ``ds`` with the exact covariance sensitivity and Proposition 5.2's flags.

    **Post hoc**: recomputes the dual shadow QP (eq:dual_mpc) at every logged belief ``(x_t,
    theta_hat_t, Sigma_t)``, ``t < T``, of every applied method and episode in one vectorised batch
    (:func:`dual_sensitivity`), with the configuration's ``alpha``, ``eps``, ``sigma_w2`` and cost;
    the closed loop is not rerun. Adds :data:`SENSITIVITY_VARIABLES` (``G_exact`` NaN and the
    int8 flags -1 at ``t = T``, as the results file's per-step variables) and the attributes
    ``sensitivity_eps``, ``sensitivity_weak_tol``, ``sensitivity_check_u_dual`` (largest
    ``|u_dual recomputed - u_dual logged|``) and ``sensitivity_check_G`` (largest ``|G_fd
    recomputed - G logged| / max(1, |G|)``): both are rounding where the recomputation reproduces
    the logged QPs.

    Parameters
    ----------
    ds : xarray.Dataset
        A full-form results Dataset of :func:`dualmpc.study.run.run_study` (``x``, ``theta_hat``, ``Sigma``).
    config : StudyConfig, optional
        The study's configuration (default: read from ``ds.attrs["config_toml"]``).
    weak_tol : float
        Relative tolerance of ``weakly_active``.
    backend : {"auto", "numba", "numpy"}
        Backend of the QP solves.

    Returns
    -------
    xarray.Dataset
        A new Dataset (``ds`` is not modified).
    """
    if not isinstance(ds, xr.Dataset):
        raise InvalidTypeError(f"ds: expected an xarray.Dataset of results, found {type(ds).__name__}")
    if "stat" in ds.dims:
        raise ResultsError("ds: expected the full results form (every trace), found the summary form")
    missing = [name for name in ("x", "theta_hat", "Sigma", "u_dual", "G") if name not in ds.variables]
    if missing:
        raise ResultsError(
            f"ds: expected the results variables x, theta_hat, Sigma, u_dual, G, found {missing} missing"
        )
    cfg = _config_of(ds, config)
    system, cost, s = cfg.system.build(), cfg.cost.build(), cfg.study
    n = system.n
    dims = ("method", "episode", "time")
    x = np.asarray(ds["x"].transpose(*dims, "state").values, dtype=float)[:, :, :-1]
    theta = np.asarray(ds["theta_hat"].transpose(*dims, "param").values, dtype=float)[:, :, :-1]
    Sigma = np.asarray(ds["Sigma"].transpose(*dims, "param", "param_").values, dtype=float)[:, :, :-1]
    if x.shape[-1] != n or theta.shape[-1] != system.p:
        raise ShapeError(
            f"config: expected n = {x.shape[-1]}, p = {theta.shape[-1]} as in ds, found n = {n}, p = {system.p}"
        )
    # stopped episodes (D-DIVERGENCE) hold NaN beliefs after their stop: solved at placeholders, blanked below
    ok = np.isfinite(x).all(axis=-1) & np.isfinite(theta).all(axis=-1) & np.isfinite(Sigma).all(axis=(-2, -1))
    if "diverged_step" in ds:  # no step is taken from the state of divergence on (its belief there is kept)
        div = np.asarray(ds["diverged_step"].transpose("method", "episode").values, dtype=np.int64)
        ok &= np.arange(x.shape[2]) < np.where(div >= 0, div, x.shape[2])[..., None]
    if not ok.all():
        x = np.where(ok[..., None], x, 0.0)
        theta = np.where(ok[..., None], theta, system.theta)
        Sigma = np.where(ok[..., None, None], Sigma, np.eye(system.p))
    Theta = mat(theta, n)
    res = _dual_sensitivity(
        x,
        Theta[..., :n],
        Theta[..., n:],
        Sigma,
        cost,
        s.alpha,
        system.sigma_w2,
        s.eps,
        v.scalar("weak_tol", weak_tol, low=0.0),
        1e-12,
        0.9 if s.nonconvex == "clip" else None,
        backend,
    )
    regular = ~res.nonconvex & ~res.active_set_change & ~res.weakly_active & res.face_pd
    u_logged = np.asarray(ds["u_dual"].transpose(*dims, "input").values, dtype=float)[:, :, :-1]
    G_logged = np.asarray(ds["G"].transpose(*dims).values, dtype=float)[:, :, :-1]

    def pad_f(a: F64) -> F64:
        return np.concatenate([np.where(ok, a, np.nan), np.full((*a.shape[:2], 1), np.nan)], axis=2)

    def pad_i(a: B8) -> NDArray[np.int8]:
        a8 = np.where(ok, a.astype(np.int8), np.int8(-1)).astype(np.int8)
        return np.concatenate([a8, np.full((*a.shape[:2], 1), -1, dtype=np.int8)], axis=2)

    values: dict[str, Any] = {
        "G_exact": pad_f(res.G_exact),
        "active_set_change": pad_i(res.active_set_change),
        "weakly_active": pad_i(res.weakly_active),
        "nonconvex": pad_i(res.nonconvex),
        "sensitivity_regular": pad_i(regular),
    }
    new = {}
    for name, arr in values.items():
        svar = SENSITIVITY_VARIABLES[name]
        vdims = svar.dims
        new[name] = xr.Variable(vdims, arr, attrs=svar.attrs())
    out = ds.assign(new)
    out.attrs = dict(ds.attrs)
    out.attrs["sensitivity_eps"] = float(s.eps)
    out.attrs["sensitivity_weak_tol"] = float(weak_tol)
    out.attrs["sensitivity_check_u_dual"] = float(np.max(np.abs(res.u - u_logged)[ok], initial=0.0))
    out.attrs["sensitivity_check_G"] = float(
        np.max((np.abs(res.G_fd - G_logged) / np.maximum(1.0, np.abs(G_logged)))[ok], initial=0.0)
    )
    out.attrs["sensitivity_note"] = (
        "G_exact and its flags were computed by dualmpc.study.sensitivity.add_exact_sensitivity from the "
        "logged beliefs (by run_study itself with study.sensitivity = true)"
    )
    return out
