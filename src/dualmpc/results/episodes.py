"""Per-episode statistics of the report's claims: one number per (method, episode) (decision D-CLAIM-WINDOWS).

Both the full and the summary form carry them (:data:`dualmpc.results.schema.EPISODE_VARIABLES`), so the
report is computed the same way from either: final cumulative cost, model error at ``T``, time-means,
early-minus-late differences and per-episode Spearman correlations.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dualmpc._runtime import numba_available

__all__ = ["episode_statistics", "rankdata", "spearman"]

F64 = NDArray[np.float64]


def _window(t_seconds: F64, a: float, b: float) -> slice:
    idx = np.flatnonzero((t_seconds >= a - 1e-9) & (t_seconds < b - 1e-9))
    return slice(int(idx[0]), int(idx[-1]) + 1) if idx.size else slice(0, 0)


_RANK_COMPILED_SIZE = 1 << 18


def rankdata(a: F64) -> F64:
    """Ranks along the last axis, ties given their average rank (``scipy.stats.rankdata``'s default).

    Rows holding a NaN get NaN ranks. Written here because importing ``scipy.stats`` costs
    about 0.5 s, a tenth of the whole ``dualmpc paper`` command. Arrays of at least
    ``_RANK_COMPILED_SIZE`` values are ranked compiled (:func:`dualmpc._numba.summary.rank_rows`,
    rows on threads) when numba is importable (smaller ones do not pay for importing numba);
    the ranks are exact, so both paths give the same numbers.
    """
    if a.size >= _RANK_COMPILED_SIZE and numba_available():
        from dualmpc._numba.summary import rank_rows
        from dualmpc._runtime import default_threads, run_split

        a2 = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, a.shape[-1])
        out2 = np.empty(a2.shape)

        def work(lo: int, hi: int) -> None:
            rank_rows(a2, lo, hi, out2)

        rows = a2.shape[0]
        threads = default_threads()
        run_split(work, rows, threads, block=-(-rows // threads))
        return out2.reshape(a.shape)
    order = np.argsort(a, axis=-1, kind="stable")
    s = np.take_along_axis(a, order, axis=-1)
    n = a.shape[-1]
    pos = np.broadcast_to(np.arange(n), a.shape)
    new = np.ones(a.shape, dtype=bool)
    new[..., 1:] = s[..., 1:] != s[..., :-1]
    last = np.ones(a.shape, dtype=bool)
    last[..., :-1] = new[..., 1:]
    first_idx = np.maximum.accumulate(np.where(new, pos, 0), axis=-1)
    last_idx = np.flip(np.minimum.accumulate(np.flip(np.where(last, pos, n - 1), axis=-1), axis=-1), axis=-1)
    ranks_sorted = 0.5 * (first_idx + last_idx) + 1.0
    out = np.empty(a.shape)
    np.put_along_axis(out, order, ranks_sorted, axis=-1)
    return np.where(np.isnan(a).any(axis=-1, keepdims=True), np.nan, out)


def spearman(a: F64, b: F64) -> F64:
    """Row-wise Spearman correlation along the last axis (NaN for a constant row)."""
    ra = rankdata(a)
    rb = rankdata(b)
    ra = ra - ra.mean(axis=-1, keepdims=True)
    rb = rb - rb.mean(axis=-1, keepdims=True)
    num = (ra * rb).sum(axis=-1)
    den = np.sqrt((ra * ra).sum(axis=-1) * (rb * rb).sum(axis=-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _mean_or_nan(a: F64, sl: slice) -> F64:
    if sl.stop <= sl.start:
        return np.full(a.shape[:-1], np.nan)
    return np.asarray(a[..., sl].mean(axis=-1))


def episode_statistics(learn: dict[str, Any], t_seconds: F64) -> dict[str, F64]:
    """Per-(method, episode) statistics of the claims (see :data:`EPISODE_VARIABLES`).

    Parameters
    ----------
    learn : dict
        Learning traces with ``S, G, M_orc, stage_cost`` (M, E, T), ``tr_Sigma`` (M, E, T+1) and
        ``E_par_final`` (M, E); ``diverged_step`` (M, E), when present, is passed on as int32. An
        episode that diverged (D-DIVERGENCE) holds NaN after its step of divergence, so its sums,
        means and correlations are NaN: the report's paired statistics leave it out.
    t_seconds : ndarray, shape (T + 1,)
    """
    S, G = learn["S"], learn["G"]
    T = S.shape[-1]
    J = np.cumsum(learn["stage_cost"], axis=-1)
    i2 = min(int(np.argmin(np.abs(t_seconds - 2.0))), T - 1)
    i4 = min(int(np.argmin(np.abs(t_seconds - 4.0))), T - 1)
    early = slice(0, max(1, T // 10))
    late = slice(T // 2, T)
    out = {
        "ep_J_final": J[..., T - 1],
        "ep_J_2s": J[..., i2],
        "ep_stage_after_4s": learn["stage_cost"][..., i4:T].sum(axis=-1),
        "ep_trSigma_T": learn["tr_Sigma"][..., T],
        "ep_E_par_T": learn["E_par_final"],
        "ep_M_orc_mean": learn["M_orc"].mean(axis=-1),
        "ep_S_early_late": S[..., early].mean(axis=-1) - S[..., late].mean(axis=-1),
        "ep_G_early_late": G[..., early].mean(axis=-1) - G[..., late].mean(axis=-1),
        "ep_S_rise_4s": _mean_or_nan(S, _window(t_seconds[:T], 3.5, 4.5))
        - _mean_or_nan(S, _window(t_seconds[:T], 2.0, 3.0)),
        "ep_corr_S_trSigma": spearman(S, learn["tr_Sigma"][..., :T]),
        "ep_corr_S_Morc": spearman(S, learn["M_orc"]),
    }
    if "sqp_status" in learn:
        it = learn["sqp_iterations"]
        has = it[..., 0] >= 0  # the methods that ran the SQP (dual_horizon)
        with np.errstate(invalid="ignore"):
            out["ep_sqp_iter_mean"] = np.where(has, it.mean(axis=-1), np.nan)
            out["ep_sqp_unconverged"] = np.where(has, (learn["sqp_status"] > 0).sum(axis=-1), np.nan)
            out["ep_sqp_residual_max"] = np.where(
                has, np.max(np.nan_to_num(learn["sqp_residual"], nan=-1.0), axis=-1), np.nan
            )
    if "violation" in learn:  # a constrained study: the safety of its true closed loop (D-SAFETY)
        from dualmpc.model.safety import episode_safety

        ep = episode_safety(learn["violation"])
        out["ep_violation_steps"] = ep["steps"]
        out["ep_violation_max"] = ep["max"]
        out["ep_failure"] = ep["failure"]
        out["ep_fallback_steps"] = np.sum(learn["fallback"] == 1, axis=-1).astype(float)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an episode stopped at t = 0: no slack at all
            out["ep_slack_mean"] = np.nanmean(learn["slack_max"], axis=-1)
    stats = {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}
    if "diverged_step" in learn:
        stats["diverged_step"] = np.asarray(learn["diverged_step"], dtype=np.int32)
    return stats
