"""Compiled update of :class:`dualmpc.results.running.RunningSummary` (numba).

One pass over a chunk for the counts, sums, minima and maxima, a second for the chunk's sum of
squared deviations, a third for the histogram bins, then Chan et al.'s merge, all in the order
of the numpy path (:meth:`RunningSummary._update_numpy`): sums run over episodes in increasing
order, so the moments are the same numbers; the bins are the ones the edge values define (here
from a first guess from the bits of the value and a walk along the edges, in numpy from
``log10`` and one comparison each way). Also the average ranks of :func:`dualmpc.results.running._rankdata`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_DECADE_LO = -12.0
_PER_DECADE = 40.0
_NSIDE = 960
_LOG10_2 = math.log10(2.0)


_BLOCK = 8  # cells per histogram pass: one 64-byte line of a row of v, and 8 histogram rows that stay in cache
_LOG2_MANT = np.log2(1.0 + (np.arange(1024) + 0.5) / 1024.0)  # log2 of the mantissa, by its top 10 bits


@njit(cache=True, nogil=True)
def summary_update(v, vi, lo, hi, edges, count, mean, m2, vmin, vmax, hist):
    """Merge cells ``lo .. hi-1`` of the chunk ``v`` (groups, e, inner) into the running arrays in place.

    Cell ``c = g * inner + i`` is ``v[g, :, i]`` over the chunk's ``e`` episodes (a chunk shaped
    (e, cells) is passed as (1, e, cells)), so a study's (methods, episodes, time, ...) output is
    read where it lies, with no copy. ``vi`` is ``v`` viewed as int64 (its bits). Cells are
    independent, so disjoint cell ranges can run on different threads (nogil).

    The moments run episode by episode over contiguous cells without branches (NaN entries add
    0, as ``np.where`` does in the numpy path); the histogram takes blocks of ``_BLOCK``
    neighbouring cells of one group. A value's bin is first guessed from its binary exponent
    and the top 10 bits of its mantissa (log2 to within 0.0007, a thirtieth of a bin), then
    moved to the bin the edges define (at most one step in practice, hence no mispredicted
    branches); its sign picks the side without a branch.
    """  # pragma: no cover - compiled
    e = v.shape[1]
    inner = v.shape[2]
    width = hi - lo
    n_b = np.zeros(width)
    s = np.zeros(width)
    cmin = np.full(width, np.inf)
    cmax = np.full(width, -np.inf)
    mean_b = np.zeros(width)
    m2_b = np.zeros(width)
    for g in range(lo // inner, (hi - 1) // inner + 1):
        a0 = max(lo, g * inner) - g * inner
        a1 = min(hi, (g + 1) * inner) - g * inner
        off = g * inner - lo
        for r in range(e):
            for i in range(a0, a1):
                x = v[g, r, i]
                ok = x == x
                j = off + i
                n_b[j] += 1.0 if ok else 0.0
                s[j] += x if ok else 0.0
                cmin[j] = x if x < cmin[j] else cmin[j]
                cmax[j] = x if x > cmax[j] else cmax[j]
    for j in range(width):
        mean_b[j] = s[j] / max(n_b[j], 1.0) if n_b[j] > 0 else 0.0
    for g in range(lo // inner, (hi - 1) // inner + 1):
        a0 = max(lo, g * inner) - g * inner
        a1 = min(hi, (g + 1) * inner) - g * inner
        off = g * inner - lo
        for r in range(e):
            for i in range(a0, a1):
                x = v[g, r, i]
                d = x - mean_b[off + i]
                m2_b[off + i] += d * d if x == x else 0.0
    c0 = lo
    while c0 < hi:
        g = c0 // inner
        i0 = c0 - g * inner
        nb = min(_BLOCK, hi - c0, inner - i0)
        for r in range(e):
            for b in range(nb):
                x = v[g, r, i0 + b]
                if x != x:
                    continue
                a = abs(x)
                bits = vi[g, r, i0 + b] & 0x7FFFFFFFFFFFFFFF
                lg = (float((bits >> 52) - 1023) + _LOG2_MANT[(bits >> 42) & 1023]) * _LOG10_2
                k = int(math.floor((lg - _DECADE_LO) * _PER_DECADE))  # noqa: RUF046 (an int under numba too)
                k = min(max(k, 0), _NSIDE - 1)  # 0 and subnormals land low, +-inf at the top: both exact
                while k > 0 and a < edges[k]:
                    k -= 1
                while k < _NSIDE - 1 and a >= edges[k + 1]:
                    k += 1
                sgn = int(x > 0.0) - int(x < 0.0)  # 0 goes to the zero bin
                hist[c0 + b, _NSIDE + sgn * (k + 1)] += 1
        c0 += nb
    for jj in range(width):
        j = lo + jj
        n_a = count[j]
        n = n_a + n_b[jj]
        delta = mean_b[jj] - mean[j]
        frac = n_b[jj] / max(n, 1.0) if n > 0 else 0.0
        mean[j] = mean[j] + delta * frac
        m2[j] = m2[j] + m2_b[jj] + delta * delta * n_a * frac
        count[j] = n
        vmin[j] = min(vmin[j], cmin[jj])
        vmax[j] = max(vmax[j], cmax[jj])


@njit(cache=True, nogil=True)
def rank_rows(a, lo, hi, out):
    """Average ranks (1-based, ties given their mean rank) of rows ``lo .. hi-1`` of ``a`` (rows, n) into ``out``.

    A row holding a NaN gets NaN ranks. Ranks are exact (integers and halves), so these are the
    numbers of :func:`dualmpc.results.running._rankdata`'s numpy path, bit for bit.
    """  # pragma: no cover - compiled
    n = a.shape[1]
    for r in range(lo, hi):
        row = a[r]
        has_nan = False
        for j in range(n):
            if math.isnan(row[j]):
                has_nan = True
                break
        if has_nan:
            for j in range(n):
                out[r, j] = np.nan
            continue
        order = np.argsort(row, kind="mergesort")
        j = 0
        while j < n:
            t = j
            while t + 1 < n and row[order[t + 1]] == row[order[j]]:
                t += 1
            rank = 0.5 * (j + t) + 1.0
            for q in range(j, t + 1):
                out[r, order[q]] = rank
            j = t + 1
