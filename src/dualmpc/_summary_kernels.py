"""Compiled update of :class:`dualmpc.summary.RunningSummary` (numba).

One pass over a chunk for the counts, sums, minima, maxima and histogram bins, a second for
the chunk's sum of squared deviations, then Chan et al.'s merge, all in the order of the numpy
path (:meth:`RunningSummary._update_numpy`): sums run over episodes in increasing order, so
the moments are the same numbers; the bins are the ones the edge values define (here from a cheap first guess from the binary
exponent and a walk along the edges, in numpy from ``log10`` and one comparison each way).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_DECADE_LO = -12.0
_PER_DECADE = 40.0
_NSIDE = 960
_LOG10_2 = math.log10(2.0)


@njit(cache=True, nogil=True)
def summary_update(v, lo, hi, edges, count, mean, m2, vmin, vmax, hist):  # type: ignore[no-untyped-def]
    """Merge columns ``lo .. hi-1`` of the chunk ``v`` (e, cells) into the running arrays in place.

    Cells are independent, so disjoint column ranges can run on different threads (nogil).
    """  # pragma: no cover - compiled
    e, cells = v.shape
    n_b = np.zeros(cells)
    s = np.zeros(cells)
    cmin = np.full(cells, np.inf)
    cmax = np.full(cells, -np.inf)
    for i in range(e):
        for j in range(lo, hi):
            x = v[i, j]
            if math.isnan(x):
                continue
            n_b[j] += 1.0
            s[j] += x
            if x < cmin[j]:
                cmin[j] = x
            if x > cmax[j]:
                cmax[j] = x
            a = abs(x)
            if a > 0.0 and a < np.inf:
                # a first guess from the binary exponent (log2 a ~ exponent - 1 + 2 (mantissa - 1/2),
                # within 0.09 of log2 a, about one bin), then walk to the bin the edges define
                mant, ex = math.frexp(a)
                lg = (ex - 1.0 + 2.0 * (mant - 0.5)) * _LOG10_2
                k = int(math.floor((lg - _DECADE_LO) * _PER_DECADE))  # noqa: RUF046 (an int under numba too)
                k = min(max(k, 0), _NSIDE - 1)
                while k > 0 and a < edges[k]:
                    k -= 1
                while k < _NSIDE - 1 and a >= edges[k + 1]:
                    k += 1
            else:
                k = _NSIDE - 1  # +-inf (0 goes to the zero bin below)
            if x > 0.0:
                hist[j, _NSIDE + 1 + k] += 1
            elif x < 0.0:
                hist[j, _NSIDE - 1 - k] += 1
            else:
                hist[j, _NSIDE] += 1
    mean_b = np.zeros(cells)
    for j in range(lo, hi):
        if n_b[j] > 0:
            mean_b[j] = s[j] / max(n_b[j], 1.0)
    m2_b = np.zeros(cells)
    for i in range(e):
        for j in range(lo, hi):
            x = v[i, j]
            if not math.isnan(x):
                d = x - mean_b[j]
                m2_b[j] += d * d
    for j in range(lo, hi):
        n_a = count[j]
        n = n_a + n_b[j]
        delta = mean_b[j] - mean[j]
        frac = n_b[j] / max(n, 1.0) if n > 0 else 0.0
        mean[j] = mean[j] + delta * frac
        m2[j] = m2[j] + m2_b[j] + delta * delta * n_a * frac
        count[j] = n
        vmin[j] = min(vmin[j], cmin[j])
        vmax[j] = max(vmax[j], cmax[j])
