"""Per-episode statistics and bounded-memory summaries over episodes (the summary mode of large studies).

Two things live here:

* :func:`episode_statistics`: one number per (method, episode) for every claim of the report
  (final cumulative cost, model error at ``T``, time-means, early-minus-late differences,
  per-episode Spearman correlations). Both the full and the summary results carry them, so the
  report is computed the same way from either.
* :class:`RunningSummary`: statistics over episodes per (method, time[, state | input]) that are
  merged chunk by chunk, so memory does not grow with the number of episodes: count, mean and
  standard deviation (exact, Chan et al.'s pairwise update), min and max (exact), and the 5, 25,
  50, 75 and 95% quantiles estimated from a histogram with 40 logarithmic bins per decade on
  each sign over ``1e-12 <= |v| <= 1e12`` plus a zero bin (linear interpolation of the empirical
  distribution within a bin in log scale; relative error within one bin, about 6%, and exact
  for values that are exactly 0).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from dualmpc.exceptions import OutOfRangeError, ShapeError

__all__ = ["STATS", "QUANTILES", "RunningSummary", "episode_statistics", "EPISODE_VARIABLES"]

F64 = NDArray[np.float64]

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
STATS = ("mean", "std", "min", "max", "q05", "q25", "q50", "q75", "q95")

_DECADES = (-12.0, 12.0)
_PER_DECADE = 40
_NSIDE = int((_DECADES[1] - _DECADES[0]) * _PER_DECADE)
NBINS = 2 * _NSIDE + 1  # negative side (most negative first), zero, positive side
_EDGES = np.linspace(_DECADES[0], _DECADES[1], _NSIDE + 1)  # log10 edges of one side


_EDGE_VALUES = 10.0**_EDGES  # |v| edges of one side's bins: bin j holds _EDGE_VALUES[j] <= |v| < _EDGE_VALUES[j + 1]


def bin_index(v: F64) -> NDArray[np.int64]:
    """Histogram bin of each value (NaN values get -1 and are not counted).

    The bin is found from ``log10 |v|`` and then corrected by one comparison each way with
    the edge values, so it depends on the edges only, not on the last bit of ``log10``: the
    compiled summary kernel (:mod:`dualmpc._numba.summary`) gives the same bins.
    """
    a = np.abs(v)
    finite_nz = np.isfinite(v) & (a > 0)
    lg = np.where(finite_nz, np.log10(np.where(finite_nz, a, 1.0)), _DECADES[1])
    j = np.clip(np.floor((lg - _DECADES[0]) * _PER_DECADE), 0, _NSIDE - 1).astype(np.int64)
    j = np.where(finite_nz & (j > 0) & (a < _EDGE_VALUES[j]), j - 1, j)
    j = np.where(finite_nz & (j < _NSIDE - 1) & (a >= _EDGE_VALUES[np.minimum(j + 1, _NSIDE)]), j + 1, j)
    idx = np.where(v > 0, _NSIDE + 1 + j, np.where(v < 0, _NSIDE - 1 - j, _NSIDE))
    return np.where(np.isnan(v), -1, idx)


def _bin_bounds(b: NDArray[np.int64]) -> tuple[F64, F64]:
    """Value range [lo, hi] of histogram bins ``b`` (the zero bin is [0, 0])."""
    pos = b > _NSIDE
    neg = b < _NSIDE
    jp = np.clip(b - _NSIDE - 1, 0, _NSIDE - 1)
    jn = np.clip(_NSIDE - 1 - b, 0, _NSIDE - 1)
    lo = np.where(pos, 10.0 ** _EDGES[jp], np.where(neg, -(10.0 ** _EDGES[jn + 1]), 0.0))
    hi = np.where(pos, 10.0 ** _EDGES[jp + 1], np.where(neg, -(10.0 ** _EDGES[jn]), 0.0))
    return lo, hi


def _compiled() -> bool:
    from dualmpc._runtime import numba_available

    return numba_available()


class RunningSummary:
    """Statistics over episodes of arrays shaped ``(episodes, *cell_shape)``, merged chunk by chunk.

    Parameters
    ----------
    cell_shape : tuple of int
        Shape of one episode's values (e.g. ``(methods, time)``).
    """

    def __init__(self, cell_shape: tuple[int, ...]) -> None:
        self.cell_shape = tuple(cell_shape)
        cells = int(np.prod(cell_shape)) if cell_shape else 1
        self.count = np.zeros(cells)
        self.mean = np.zeros(cells)
        self.m2 = np.zeros(cells)
        self.min = np.full(cells, np.inf)
        self.max = np.full(cells, -np.inf)
        self.hist = np.zeros((cells, NBINS), dtype=np.int64)

    def update(self, values: F64, *, episode_axis: int = 0) -> None:
        """Add a chunk of episodes (NaN entries are skipped).

        Parameters
        ----------
        values : ndarray
            Shape ``(e, *cell_shape)``, or with ``episode_axis=1`` shape
            ``(cell_shape[0], e, *cell_shape[1:])``: a study's (methods, episodes, time, ...)
            output as it is, without a copy on the compiled path.
        episode_axis : {0, 1}
            The axis of ``values`` that runs over episodes.

        Compiled (:mod:`dualmpc._numba.summary`) when numba is importable, numpy otherwise;
        the two give the same counts, minima, maxima and histograms and the same moments
        (the same sequential sums over episodes).
        """
        if episode_axis not in (0, 1):
            raise OutOfRangeError(f"episode_axis: expected 0 or 1, found {episode_axis!r}")
        arr = np.asarray(values, dtype=np.float64)
        if episode_axis == 1 and arr.ndim < 2:
            raise ShapeError(f"values: expected at least 2 dimensions for episode_axis=1, found shape {arr.shape}")
        e = arr.shape[episode_axis]
        cells_of = arr.shape[:episode_axis] + arr.shape[episode_axis + 1 :]
        if tuple(cells_of) != self.cell_shape:
            raise ShapeError(
                f"values: expected cells of shape {self.cell_shape} (episodes on axis {episode_axis}), "
                f"found shape {arr.shape}"
            )
        groups = arr.shape[0] if episode_axis == 1 else 1
        inner = int(np.prod(self.cell_shape)) // groups if self.cell_shape else 1
        v3 = np.ascontiguousarray(arr).reshape(groups, e, inner)  # a view when the array is contiguous
        if _compiled():
            from dualmpc._numba.summary import summary_update
            from dualmpc._runtime import run_split, default_threads

            bits = v3.view(np.int64)

            def work(lo: int, hi: int) -> None:
                summary_update(
                    v3, bits, lo, hi, _EDGE_VALUES, self.count, self.mean, self.m2, self.min, self.max, self.hist
                )

            cells = groups * v3.shape[2]
            threads = default_threads() if v3.size >= 1 << 20 else 1  # a thread pool costs more than a small chunk
            run_split(work, cells, threads, block=-(-cells // threads))
            return
        self._update_numpy(np.moveaxis(v3, 1, 0).reshape(e, -1))

    def _update_numpy(self, v: F64) -> None:
        ok = ~np.isnan(v)
        n_b = ok.sum(axis=0).astype(np.float64)
        vz = np.where(ok, v, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_b = np.where(n_b > 0, vz.sum(axis=0) / np.maximum(n_b, 1), 0.0)
        with np.errstate(invalid="ignore"):  # infinite values give NaN moments, as in the compiled path
            m2_b = np.where(ok, (v - mean_b) ** 2, 0.0).sum(axis=0)
            n_a = self.count
            n = n_a + n_b
            delta = mean_b - self.mean
            frac = np.where(n > 0, n_b / np.maximum(n, 1), 0.0)
            self.mean = self.mean + delta * frac
            self.m2 = self.m2 + m2_b + delta**2 * n_a * frac
        self.count = n
        self.min = np.minimum(self.min, np.where(ok, v, np.inf).min(axis=0))
        self.max = np.maximum(self.max, np.where(ok, v, -np.inf).max(axis=0))
        b = bin_index(v)
        cells = v.shape[1]
        flat = (b + NBINS * np.arange(cells)[None, :])[b >= 0]
        self.hist += np.bincount(flat, minlength=cells * NBINS).reshape(cells, NBINS)

    def quantile(self, q: float) -> F64:
        """Histogram estimate of the ``q`` quantile per cell (see the module note on accuracy)."""
        cum = np.cumsum(self.hist, axis=1)
        total = cum[:, -1]
        target = q * np.maximum(total - 1, 0)  # the same rank convention as numpy's "linear" method
        b = np.argmax(cum > target[:, None], axis=1)
        below = np.where(b > 0, cum[np.arange(b.size), np.maximum(b - 1, 0)], 0)
        inbin = self.hist[np.arange(b.size), b]
        frac = np.where(inbin > 0, (target - below + 0.5) / np.maximum(inbin, 1), 0.5)
        frac = np.clip(frac, 0.0, 1.0)
        lo, hi = _bin_bounds(b)
        # interpolate in log scale within a bin (a linear scale for the zero bin, which is a point)
        with np.errstate(divide="ignore", invalid="ignore"):
            pos = lo > 0
            neg = hi < 0
            val = np.where(
                pos,
                np.exp(np.log(np.where(pos, lo, 1.0)) * (1 - frac) + np.log(np.where(pos, hi, 1.0)) * frac),
                np.where(
                    neg,
                    -np.exp(np.log(np.where(neg, -lo, 1.0)) * (1 - frac) + np.log(np.where(neg, -hi, 1.0)) * frac),
                    0.0,
                ),
            )
        # never outside the exact range
        val = np.clip(val, self.min, self.max)
        return np.where(total > 0, val, np.nan)

    def result(self) -> F64:
        """Array of shape ``(len(STATS), *cell_shape)`` in the order of :data:`STATS`."""
        with np.errstate(invalid="ignore", divide="ignore"):
            std = np.where(self.count > 1, np.sqrt(self.m2 / np.maximum(self.count - 1, 1)), 0.0)
        empty = self.count == 0
        rows = [
            np.where(empty, np.nan, self.mean),
            np.where(empty, np.nan, std),
            np.where(empty, np.nan, self.min),
            np.where(empty, np.nan, self.max),
        ]
        rows += [self.quantile(q) for q in QUANTILES]
        return np.stack(rows).reshape(len(STATS), *self.cell_shape)


EPISODE_VARIABLES: dict[str, str] = {
    "ep_J_final": "cumulative regulation cost J_reg at the final step t = T-1",
    "ep_J_2s": "J_reg at t = 2 s (or the last step if earlier)",
    "ep_stage_after_4s": "sum of stage costs from t = 4 s to t = T-1",
    "ep_trSigma_T": "tr Sigma at t = T (after the last update)",
    "ep_E_par_T": "E_par at t = T",
    "ep_M_orc_mean": "time-mean of M_orc over t = 0..T-1",
    "ep_S_early_late": "mean S over the first max(1, T // 10) steps minus mean S over steps T // 2 .. T-1",
    "ep_G_early_late": "the same for G",
    "ep_S_rise_4s": "mean S over t in [3.5, 4.5) s minus mean S over t in [2, 3) s (NaN if a window is empty)",
    "ep_corr_S_trSigma": "Spearman rank correlation of S_t and tr Sigma_t over t = 0..T-1",
    "ep_corr_S_Morc": "Spearman rank correlation of S_t and M_orc_t over t = 0..T-1",
    "ep_sqp_iter_mean": "dual_horizon: mean SQP iterations per step (NaN for the other methods)",
    "ep_sqp_unconverged": "dual_horizon: steps whose SQP stopped before its residual reached tol (NaN for the others)",
    "ep_sqp_residual_max": "dual_horizon: largest first-order residual of the step's SQP answer (NaN for the others)",
}


def _window(t_seconds: F64, a: float, b: float) -> slice:
    idx = np.flatnonzero((t_seconds >= a - 1e-9) & (t_seconds < b - 1e-9))
    return slice(int(idx[0]), int(idx[-1]) + 1) if idx.size else slice(0, 0)


_RANK_COMPILED_SIZE = 1 << 18


def _rankdata(a: F64) -> F64:
    """Ranks along the last axis, ties given their average rank (``scipy.stats.rankdata``'s default).

    Rows holding a NaN get NaN ranks. Written here because importing ``scipy.stats`` costs
    about 0.5 s, a tenth of the whole ``dualmpc paper`` command. Arrays of at least
    ``_RANK_COMPILED_SIZE`` values are ranked compiled (:func:`dualmpc._numba.summary.rank_rows`,
    rows on threads) when numba is importable (smaller ones do not pay for importing numba);
    the ranks are exact, so both paths give the same numbers.
    """
    if a.size >= _RANK_COMPILED_SIZE and _compiled():
        from dualmpc._numba.summary import rank_rows
        from dualmpc._runtime import run_split, default_threads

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


def _spearman(a: F64, b: F64) -> F64:
    """Row-wise Spearman correlation along the last axis (NaN for a constant row)."""
    ra = _rankdata(a)
    rb = _rankdata(b)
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
        ``E_par_final`` (M, E).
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
        "ep_corr_S_trSigma": _spearman(S, learn["tr_Sigma"][..., :T]),
        "ep_corr_S_Morc": _spearman(S, learn["M_orc"]),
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
    return {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}
