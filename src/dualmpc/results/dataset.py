"""The results data contract (design note section 4): one ``xarray.Dataset`` per study, saved as netCDF.

Dimensions
----------
``method`` (applied controller), ``episode``, ``time`` (``0..T``; per-step quantities hold NaN,
or -1 for integer codes, at ``t = T``), ``state``, ``input``, ``param`` and ``param_`` (the
two axes of ``Sigma``), and ``model`` for the post-learning evaluation.

Every variable carries ``long_name``, ``description`` and ``equation`` attributes;
:data:`VARIABLES` lists them and the README's table is made from it. The Dataset's attributes
hold the full configuration as TOML (``config_toml``), the seed and its entropy, the package
version and the schema version, so a file alone says how it was made.
"""

from __future__ import annotations

import contextlib
import os
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr
from numpy.typing import NDArray

from dualmpc._files import write_with
from dualmpc.exceptions import ConfigError, DualMPCError, ResultsError
from dualmpc.results.running import EPISODE_VARIABLES, STATS

__all__ = ["SCHEMA_VERSION", "VARIABLES", "ResultsError", "build_dataset", "read_results", "write_results"]

SCHEMA_VERSION = 1

M_E_T = ("method", "episode", "time")
VARIABLES: dict[str, tuple[tuple[str, ...], str, str]] = {
    # name: (dims, description, paper equation)
    "x": ((*M_E_T, "state"), "true state x_t of the closed loop", "eq:true_sys"),
    "u": ((*M_E_T, "input"), "applied input u_t (the method's own first MPC input)", "Alg. 1"),
    "w": (("episode", "time", "state"), "process noise w_t, shared by every method of an episode", "eq:true_sys"),
    "u_ce": ((*M_E_T, "input"), "CE shadow input pi_CE(x_t, theta_hat_t)", "eq:ce_mpc, eq:shadow_controls"),
    "u_dual": (
        (*M_E_T, "input"),
        "dual shadow input pi_dual(x_t, theta_hat_t, Sigma_t)",
        "eq:dual_mpc, eq:shadow_controls",
    ),
    "u_dual_eps": ((*M_E_T, "input"), "dual input at the perturbed covariance (1 + eps) Sigma_t", "eq:Gt"),
    "u_oracle": ((*M_E_T, "input"), "oracle input pi_CE(x_t, theta*)", "Sec. Oracle MPC"),
    "theta_hat": (
        (*M_E_T, "param"),
        "posterior mean theta_hat_t of vec([A B]) before the update with x_{t+1}",
        "eq:theta_update",
    ),
    "Sigma": (
        (*M_E_T, "param", "param_"),
        "posterior covariance Sigma_t before the update with x_{t+1}",
        "eq:Sigma_update",
    ),
    "S": (M_E_T, "separation gap ||u_dual - u_ce||_2", "eq:St"),
    "G": (M_E_T, "covariance sensitivity ||u_dual_eps - u_dual||_2 / (eps ||Sigma_t||_F)", "eq:Gt"),
    "E_par": (M_E_T, "model error ||mat(theta_hat_t) - Theta*||_F (also at t = T, after the last update)", "eq:Ecr"),
    "M_orc": (M_E_T, "oracle mismatch ||u_t - u_oracle||_2", "eq:Morc"),
    "stage_cost": (M_E_T, "regulation stage cost x_t' Q x_t + u_t' R u_t", "eq:ell_reg"),
    "J_reg": (M_E_T, "cumulative regulation cost sum_{i<=t} stage_cost_i", "Sec. Monte Carlo (a)"),
    "tr_Sigma": (M_E_T, "trace of Sigma_t (also at t = T)", "Sec. Monte Carlo (b)"),
    "info_gain": (
        M_E_T,
        "exact one-step information gain log det(Sigma_t) - log det(Sigma_{t+1})",
        "eq:exact_info_gain",
    ),
    "info_gain_approx": (M_E_T, "its trace approximation z_t' W(Sigma_t) z_t", "eq:approx_info_gain"),
    "lambda_min_L": (M_E_T, "smallest eigenvalue of the dual stage matrix L(Sigma_t)", "eq:L"),
    "lambda_min_H": (M_E_T, "smallest eigenvalue of the condensed Hessian of the dual QP at Sigma_t", "eq:dual_mpc"),
    "lambda_min_H_eps": (M_E_T, "the same at (1 + eps) Sigma_t", "eq:Gt"),
    "qp_path_dual": (
        M_E_T,
        "solver path of the dual shadow QP: 0 convex active set, 1 convex fallback, 2 exact enumeration (non-convex), -1 none",
        "design 3.4",
    ),
    "qp_path_dual_eps": (M_E_T, "solver path of the perturbed dual QP (codes as qp_path_dual)", "design 3.4"),
    "kkt_max": (
        M_E_T,
        "largest relative KKT residual of the step's QPs (the four shadow QPs, and thompson's own)",
        "certificate",
    ),
    "sqp_iterations": (M_E_T, "dual_horizon: SQP iterations of the step (-1 for the other methods)", "dualmpc.policies.horizon"),
    "sqp_status": (
        M_E_T,
        "dual_horizon: how the step's SQP stopped: 0 converged, 1 max_iter, 2 stalled (-1 for the other methods)",
        "dualmpc.policies.horizon",
    ),
    "sqp_residual": (
        M_E_T,
        "dual_horizon: first-order residual max abs(U - P_box(U - grad J)) / max(1, max abs(grad J)) of the answer (NaN for the others)",
        "dualmpc.policies.horizon",
    ),
    "post_x": (
        ("model", "episode", "time", "state"),
        "post-learning state: CE MPC (alpha = 0) with the frozen model",
        "design 3.9",
    ),
    "post_u": (("model", "episode", "time", "input"), "post-learning input", "design 3.9"),
    "post_stage_cost": (("model", "episode", "time"), "post-learning stage cost", "eq:ell_reg"),
    "post_J_reg": (("model", "episode", "time"), "post-learning cumulative regulation cost", "design 3.9"),
    "post_E_par": (("model", "episode"), "model error of the frozen model", "eq:Ecr"),
    "ep_post_J_final": (("model", "episode"), "post-learning J_reg at the final step t = T-1", "design 3.9"),
}
VARIABLES.update({name: (("method", "episode"), desc, "report") for name, desc in EPISODE_VARIABLES.items()})

SUMMARY_VARIABLES: dict[str, tuple[tuple[str, ...], str]] = {
    "x": (("stat", "method", "time", "state"), "state"),
    "u": (("stat", "method", "time", "input"), "applied input"),
    "S": (("stat", "method", "time"), "separation gap"),
    "G": (("stat", "method", "time"), "covariance sensitivity"),
    "E_par": (("stat", "method", "time"), "model error (also at t = T)"),
    "M_orc": (("stat", "method", "time"), "oracle mismatch"),
    "stage_cost": (("stat", "method", "time"), "stage cost"),
    "J_reg": (("stat", "method", "time"), "cumulative regulation cost"),
    "tr_Sigma": (("stat", "method", "time"), "trace of Sigma (also at t = T)"),
    "info_gain": (("stat", "method", "time"), "exact information gain"),
    "info_gain_approx": (("stat", "method", "time"), "trace approximation of the information gain"),
    "lambda_min_L": (("stat", "method", "time"), "lambda_min of L(Sigma_t)"),
    "lambda_min_H": (("stat", "method", "time"), "lambda_min of the dual condensed Hessian"),
    "lambda_min_H_eps": (("stat", "method", "time"), "the same at (1 + eps) Sigma_t"),
    "kkt_max": (("stat", "method", "time"), "largest relative KKT residual of the step's QPs"),
    "nonconvex_dual": (("stat", "method", "time"), "1 where the dual shadow QP was non-convex (its mean: the share)"),
    "post_x": (("stat", "model", "time", "state"), "post-learning state"),
    "post_u": (("stat", "model", "time", "input"), "post-learning input"),
    "post_stage_cost": (("stat", "model", "time"), "post-learning stage cost"),
    "post_J_reg": (("stat", "model", "time"), "post-learning cumulative cost"),
}
"""Variables of the summary form: statistics over episodes (``stat`` = mean, std, min, max, q05 .. q95)."""


def _pad(a: NDArray[Any], axis: int, fill: float) -> NDArray[Any]:
    """Append one entry of ``fill`` along ``axis`` (per-step arrays onto the T + 1 time axis)."""
    shape = list(a.shape)
    shape[axis] = 1
    return np.concatenate([a, np.full(shape, fill, dtype=a.dtype)], axis=axis)


def _provenance(ds: xr.Dataset) -> None:
    """Schema version, creation time and the Python and numpy versions, unless already set."""
    ds.attrs.setdefault("schema_version", SCHEMA_VERSION)
    ds.attrs.setdefault("created", datetime.now(UTC).isoformat(timespec="seconds"))
    ds.attrs.setdefault("python", sys.version.split()[0])
    ds.attrs.setdefault("numpy", np.__version__)


def build_dataset(
    *,
    learn: dict[str, NDArray[Any]],
    post: dict[str, NDArray[Any]] | None,
    noise: NDArray[np.float64],
    methods: list[str],
    models: list[str],
    n: int,
    m: int,
    Ts: float,
    attrs: dict[str, Any],
    post_E_par: NDArray[np.float64] | None = None,
    episode_stats: dict[str, NDArray[np.float64]] | None = None,
) -> xr.Dataset:
    """Assemble the Dataset of section 4 (the full form) from the closed-loop traces."""
    E = noise.shape[0]
    T = noise.shape[1]
    p = n * (n + m)
    data: dict[str, Any] = {}

    def put(name: str, arr: NDArray[Any]) -> None:
        dims, desc, eq = VARIABLES[name]
        data[name] = xr.Variable(dims, arr, attrs={"long_name": name, "description": desc, "equation": eq})

    for name in ("x", "theta_hat", "Sigma", "tr_Sigma"):
        put(name, learn[name])
    for name in ("u", "u_ce", "u_dual", "u_dual_eps", "u_oracle"):
        put(name, _pad(learn[name], 2, np.nan))
    for name in (
        "S",
        "G",
        "M_orc",
        "stage_cost",
        "info_gain",
        "info_gain_approx",
        "lambda_min_L",
        "lambda_min_H",
        "lambda_min_H_eps",
        "kkt_max",
    ):
        put(name, _pad(learn[name], 2, np.nan))
    put("E_par", np.concatenate([learn["E_par"], learn["E_par_final"][..., None]], axis=2))
    put("J_reg", _pad(np.cumsum(learn["stage_cost"], axis=2), 2, np.nan))
    for name in ("qp_path_dual", "qp_path_dual_eps", "sqp_status"):
        put(name, _pad(learn[name].astype(np.int8), 2, -1))
    put("sqp_iterations", _pad(learn["sqp_iterations"].astype(np.int32), 2, -1))
    put("sqp_residual", _pad(learn["sqp_residual"], 2, np.nan))
    put("w", _pad(noise, 1, np.nan))
    coords: dict[str, Any] = {
        "method": methods,
        "episode": np.arange(E),
        "time": np.arange(T + 1),
        "t_seconds": ("time", Ts * np.arange(T + 1), {"long_name": "time", "units": "s"}),
        "state": [f"x{i + 1}" for i in range(n)],
        "input": [f"u{i + 1}" for i in range(m)],
        "param": [f"Theta[{i},{j}]" for j in range(n + m) for i in range(n)],
        "param_": [f"Theta[{i},{j}]" for j in range(n + m) for i in range(n)],
    }
    if post is not None:
        coords["model"] = models
        put("post_x", post["x"])
        put("post_u", _pad(post["u"], 2, np.nan))
        put("post_stage_cost", _pad(post["stage_cost"], 2, np.nan))
        put("post_J_reg", _pad(np.cumsum(post["stage_cost"], axis=2), 2, np.nan))
        if post_E_par is not None:
            put("post_E_par", post_E_par)
        put("ep_post_J_final", np.cumsum(post["stage_cost"], axis=2)[:, :, T - 1])
    for name, arr in (episode_stats or {}).items():
        put(name, arr)
    assert data["theta_hat"].shape[-1] == p
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update(attrs)
    _provenance(ds)
    return ds


def build_summary_dataset(
    *,
    stats: dict[str, NDArray[np.float64]],
    episode_stats: dict[str, NDArray[np.float64]],
    post_E_par: NDArray[np.float64] | None,
    post_J_final: NDArray[np.float64] | None,
    methods: list[str],
    models: list[str],
    n: int,
    m: int,
    episodes: int,
    Ts: float,
    attrs: dict[str, Any],
) -> xr.Dataset:
    """Assemble the summary form: statistics over episodes per time plus per-episode claim statistics."""
    T = stats["S"].shape[-1]
    data: dict[str, Any] = {}
    for name, arr in stats.items():
        dims, desc = SUMMARY_VARIABLES[name]
        if arr.shape[2] == T:  # per-step statistics: pad t = T with NaN
            pad = np.full((*arr.shape[:2], 1, *arr.shape[3:]), np.nan)
            arr = np.concatenate([arr, pad], axis=2)
        data[name] = xr.Variable(
            dims, arr, attrs={"long_name": name, "description": desc + " (statistics over episodes)"}
        )
    for name, arr in episode_stats.items():
        dims, desc, eq = VARIABLES[name]
        data[name] = xr.Variable(dims, arr, attrs={"long_name": name, "description": desc, "equation": eq})
    if post_E_par is not None:
        dims, desc, eq = VARIABLES["post_E_par"]
        data["post_E_par"] = xr.Variable(
            dims, post_E_par, attrs={"long_name": "post_E_par", "description": desc, "equation": eq}
        )
    if post_J_final is not None:
        dims, desc, eq = VARIABLES["ep_post_J_final"]
        data["ep_post_J_final"] = xr.Variable(
            dims, post_J_final, attrs={"long_name": "ep_post_J_final", "description": desc, "equation": eq}
        )
    coords: dict[str, Any] = {
        "stat": list(STATS),
        "method": methods,
        "episode": np.arange(episodes),
        "time": np.arange(T + 1),
        "t_seconds": ("time", Ts * np.arange(T + 1), {"long_name": "time", "units": "s"}),
        "state": [f"x{i + 1}" for i in range(n)],
        "input": [f"u{i + 1}" for i in range(m)],
    }
    if "post_J_reg" in stats:
        coords["model"] = models
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update(attrs)
    _provenance(ds)
    ds.attrs["quantiles"] = "histogram estimates, 40 log bins per decade (relative error within one bin, ~6%)"
    return ds


def write_results(ds: xr.Dataset, path: str | Path) -> Path:
    """Write ``ds`` to netCDF atomically: a temporary file in the same folder, then a rename.

    An interrupted or failed write leaves no partial file at ``path`` (an existing file there
    stays as it was).
    """
    target = Path(path)
    folder = target.parent
    if not folder.exists():
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"out: expected a writable folder, found {exc.strerror}: {folder}") from None
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"out: expected a writable folder, found no write permission: {folder}")
    write_with(target, lambda tmp: ds.to_netcdf(tmp, engine="h5netcdf"))
    return target


def read_results(path: str | Path) -> xr.Dataset:
    """Read a results file written by :func:`write_results` (loaded into memory)."""
    p = Path(path)
    if not p.is_file():
        raise ResultsError(f"results file: expected an existing netCDF file, found nothing at {p}")
    try:
        with xr.open_dataset(p, engine="h5netcdf") as ds:
            out = ds.load()
    except Exception as exc:
        raise ResultsError(f"results file: expected a readable netCDF file, found an error: {exc}") from None
    if "schema_version" not in out.attrs or "x" not in out:
        raise ResultsError(f"results file: expected a dualmpc results file, found other content in {p}")
    return out
