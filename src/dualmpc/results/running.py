"""Bounded-memory statistics over episodes, merged chunk by chunk (the summary form, decision D-SUMMARY-FORM).

:class:`RunningSummary` keeps, per (method, time[, state | input]) cell, count, mean and standard
deviation (exact, Chan et al.'s pairwise update), min and max (exact), and the 5, 25, 50, 75 and 95%
quantiles estimated from a histogram with 40 logarithmic bins per decade on each sign over
``1e-12 <= |v| <= 1e12`` plus a zero bin (linear interpolation of the empirical distribution within a
bin in log scale; relative error within one bin, about 6%, and exact for values that are exactly 0;
decision D-SUMMARY-QUANTILES). Memory does not grow with the number of episodes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from dualmpc._runtime import numba_available
from dualmpc.exceptions import OutOfRangeError, ShapeError
from dualmpc.results.schema import QUANTILES, STATS

__all__ = ["NBINS", "RunningSummary", "bin_index"]

F64 = NDArray[np.float64]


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

        Notes
        -----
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
        if numba_available():
            from dualmpc._numba.summary import summary_update
            from dualmpc._runtime import default_threads, run_split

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
