"""Paired tests that survive heavy tails, and the one rule that turns them into a verdict (D-CLAIM-STATS).

A paired per-episode statistic ``d_e`` (the same noise drives both methods of an episode) is
tested against a claimed direction (``"<"`` or ``">"``) and a ``threshold`` on
``d_e - threshold``:

* the mean with a 95% Student-t interval (:func:`t_interval`);
* the **sign test**: exact binomial p-value, one-sided, ties (``d_e == threshold``) dropped
  and counted (:func:`sign_test`);
* the **Wilcoxon signed-rank test**: zeros dropped (Wilcoxon's own handling), exact p-value from
  the null distribution of the rank sum (dynamic programming over the ranks) when at most
  :data:`WILCOXON_EXACT_MAX` differences remain and no two absolute differences tie, else the
  normal approximation with the tie correction of the variance and no continuity correction
  (:func:`wilcoxon_test`);
* **percentile bootstrap** 95% intervals of the mean and of the median, :data:`BOOTSTRAP_RESAMPLES`
  resamples drawn from ``numpy.random.SeedSequence([BOOTSTRAP_SEED, *sha256(name)])``, so each
  statistic's draws depend on its name only (:func:`bootstrap_intervals`).

:func:`paired_verdict` applies the rule:

* **claimed**: both location tests reject at ``alpha`` (one-sided, claimed side) and the
  bootstrap interval of the median lies entirely on the claimed side, unless the mean's
  t-interval lies entirely on the other side (then **mixed**);
* **opposite**: the same on the other side;
* **mixed**: the mean's t-interval lies on one side and the location on the other: either the
  location tests reject there (above) or, without a location verdict, most episodes lie there;
* **inconclusive**: everything else (fewer than 2 finite values included).

No ``scipy.stats`` here: importing it costs about 0.5 s of a 4 s command; ``scipy.special``
gives the binomial, normal and Student-t distribution functions.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.special

from dualmpc import _validate as v
from dualmpc.exceptions import InvalidTypeError, OutOfRangeError, ShapeError
from dualmpc.results.episodes import rankdata

__all__ = [
    "ALPHA",
    "BOOTSTRAP_MAX_N",
    "BOOTSTRAP_RESAMPLES",
    "BOOTSTRAP_SEED",
    "CLAIMED",
    "INCONCLUSIVE",
    "MIXED",
    "OPPOSITE",
    "WILCOXON_EXACT_MAX",
    "WILSON_Z",
    "PairedTest",
    "bootstrap_intervals",
    "bootstrap_seed",
    "cvar",
    "paired_verdict",
    "sign_test",
    "t_interval",
    "wilcoxon_test",
    "wilson_interval",
]

ALPHA = 0.05
"""One-sided level of the location tests (per statistic, no correction for the number of claims)."""

BOOTSTRAP_RESAMPLES = 2000
"""Bootstrap resamples per statistic (percentile intervals; the 2.5% quantile rests on 50 of them)."""

BOOTSTRAP_SEED = 20261218
"""Root entropy of every bootstrap draw; the statistic's name adds the rest (:func:`bootstrap_seed`)."""

BOOTSTRAP_MAX_N = 5000
"""Above this many values, no resampling: the t-interval stands for the mean's and the distribution-free
order-statistic interval (exact binomial coverage) for the median's (:func:`bootstrap_intervals`)."""

WILCOXON_EXACT_MAX = 50
"""Up to this many non-zero differences without ties, the Wilcoxon p-value is exact."""

CONFIDENCE = 0.95
"""Level of the t-interval and of the bootstrap intervals."""

CLAIMED = "claimed"
OPPOSITE = "opposite"
MIXED = "mixed"
INCONCLUSIVE = "inconclusive"

_CHUNK_VALUES = 1 << 21  # resampled values held at once (16 MiB of float64)


@dataclass(frozen=True)
class PairedTest:
    """Every statistic of one paired sample and the verdict of :func:`paired_verdict`.

    The p-values are one-sided: ``p_sign`` and ``p_wilcoxon`` for the claimed side,
    ``p_sign_opposite`` and ``p_wilcoxon_opposite`` for the other one. ``wins`` and ``losses``
    count the finite values strictly on the claimed and the other side of the threshold,
    ``ties`` those equal to it (dropped by both location tests).
    """

    name: str
    direction: str
    threshold: float
    n: int
    wins: int
    losses: int
    ties: int
    mean: float
    ci_low: float
    ci_high: float
    median: float
    p_sign: float
    p_sign_opposite: float
    p_wilcoxon: float
    p_wilcoxon_opposite: float
    wilcoxon_exact: bool
    boot_mean_low: float
    boot_mean_high: float
    boot_median_low: float
    boot_median_high: float
    resamples: int
    alpha: float
    verdict: str

    def as_dict(self) -> dict[str, Any]:
        """Plain mapping (for JSON or tables)."""
        return dict(self.__dict__)


def _sample(d: Any, what: str = "d") -> np.ndarray:
    try:
        a = np.asarray(d, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidTypeError(f"{what}: expected a 1-D array of numbers, found {type(d).__name__}") from exc
    if a.ndim != 1:
        raise ShapeError(f"{what}: expected a 1-D array, found shape {a.shape}")
    return a[np.isfinite(a)]


def _direction(direction: str) -> None:
    if direction not in ("<", ">"):
        raise OutOfRangeError(f"direction: expected '<' or '>', found {direction!r}")


def t_interval(d: Any) -> tuple[float, float, float]:
    """Mean of the finite values of ``d`` and its 95% Student-t interval.

    Parameters
    ----------
    d : array_like, shape (n,)
        The sample; non-finite values are left out.

    Returns
    -------
    mean, low, high : float
        ``nan`` for the interval below 2 finite values (and for the mean without any).
    """
    d = _sample(d)
    mean = float(np.mean(d)) if d.size else float("nan")
    if d.size < 2:
        return mean, float("nan"), float("nan")
    # the Student-t quantile (what scipy.stats.t.ppf computes; scipy.special alone imports in a third of the time)
    q = scipy.special.stdtrit(d.size - 1, 0.5 + CONFIDENCE / 2)
    half = float(q * np.std(d, ddof=1) / np.sqrt(d.size))
    return mean, mean - half, mean + half


def sign_test(d: Any, direction: str, threshold: float = 0.0) -> tuple[float, float, int, int, int]:
    """One-sided exact sign test of ``d - threshold``, in both directions.

    Parameters
    ----------
    d : array_like, shape (n,)
        The paired sample; non-finite values are left out.
    direction : {"<", ">"}
        The claimed side: ``"<"`` claims that ``d`` lies below ``threshold`` in most episodes.
    threshold : float
        The value tested against.

    Returns
    -------
    p, p_opposite : float
        ``P(K >= k)`` for ``K ~ Binomial(m, 1/2)`` with ``k`` the values on the claimed side
        (respectively the other side) and ``m`` the values not equal to ``threshold``; ``nan``
        when ``m = 0``. Equal to ``scipy.stats.binomtest(k, m, 0.5, alternative="greater").pvalue``.
    wins, losses, ties : int
        Values on the claimed side, on the other side, and equal to ``threshold`` (dropped).
    """
    _direction(direction)
    x = _sample(d) - float(threshold)
    above, below = int(np.sum(x > 0)), int(np.sum(x < 0))
    wins, losses = (below, above) if direction == "<" else (above, below)
    ties = int(x.size - above - below)
    m = wins + losses
    if m == 0:
        return float("nan"), float("nan"), wins, losses, ties

    def upper(k: int) -> float:  # P(K >= k)
        return 1.0 if k <= 0 else float(scipy.special.bdtrc(k - 1, m, 0.5))

    return min(1.0, upper(wins)), min(1.0, upper(losses)), wins, losses, ties


def _signed_rank_counts(n: int) -> np.ndarray:
    """Number of subsets of ``{1..n}`` with each sum ``0 .. n(n+1)/2`` (exact below 2^53, i.e. n <= 52)."""
    c = np.zeros(n * (n + 1) // 2 + 1)
    c[0] = 1.0
    top = 0
    for r in range(1, n + 1):
        c[r : top + r + 1] += c[: top + 1].copy()
        top += r
    return c


def wilcoxon_test(d: Any, direction: str, threshold: float = 0.0) -> tuple[float, float, bool]:
    """One-sided Wilcoxon signed-rank test of ``d - threshold``, in both directions.

    Differences equal to ``threshold`` are dropped (Wilcoxon's handling, scipy's
    ``zero_method="wilcox"``); the others are ranked by absolute value, ties given their average
    rank, and ``W+`` is the rank sum of the positive ones.

    Parameters
    ----------
    d : array_like, shape (n,)
        The paired sample; non-finite values are left out.
    direction : {"<", ">"}
        The claimed side (``"<"``: small ``W+`` supports the claim).
    threshold : float
        The value tested against.

    Returns
    -------
    p, p_opposite : float
        The one-sided p-values for the claimed and the other side; ``nan`` without a non-zero
        difference.
    exact : bool
        True when the p-values come from the exact null distribution of ``W+`` (at most
        :data:`WILCOXON_EXACT_MAX` non-zero differences and no ties among their absolute values),
        computed by dynamic programming over the ranks; otherwise the normal approximation with
        the tie-corrected variance ``n(n+1)(2n+1)/24 - sum(t^3 - t)/48`` and no continuity
        correction (scipy's ``method="approx", correction=False``).
    """
    _direction(direction)
    x = _sample(d) - float(threshold)
    x = x[x != 0]
    m = x.size
    if m == 0:
        return float("nan"), float("nan"), False
    r = rankdata(np.abs(x))
    w_plus = float(np.sum(r[x > 0]))
    _, counts = np.unique(np.abs(x), return_counts=True)
    ties = bool(np.any(counts > 1))
    if m <= WILCOXON_EXACT_MAX and not ties:
        c = _signed_rank_counts(m)
        total = float(2.0**m)
        w = round(w_plus)
        p_low = float(np.sum(c[: w + 1]) / total)  # P(W+ <= w)
        p_high = float(np.sum(c[w:]) / total)  # P(W+ >= w)
        exact = True
    else:
        mean = m * (m + 1) / 4.0
        var = m * (m + 1) * (2 * m + 1) / 24.0 - float(np.sum(counts**3 - counts)) / 48.0
        z = (w_plus - mean) / np.sqrt(var) if var > 0 else 0.0
        p_low, p_high = float(scipy.special.ndtr(z)), float(scipy.special.ndtr(-z))
        exact = False
    p_low, p_high = min(1.0, p_low), min(1.0, p_high)
    return (p_low, p_high, exact) if direction == "<" else (p_high, p_low, exact)


def _t_at(x: np.ndarray, confidence: float) -> tuple[float, float, float]:
    """Mean and Student-t interval of ``x`` (finite, n >= 2) at another ``confidence``."""
    mean = float(np.mean(x))
    half = float(scipy.special.stdtrit(x.size - 1, 0.5 + confidence / 2.0) * np.std(x, ddof=1) / np.sqrt(x.size))
    return mean, mean - half, mean + half


def bootstrap_seed(name: str) -> np.random.SeedSequence:
    """The seed sequence of a statistic's bootstrap: ``SeedSequence([BOOTSTRAP_SEED, *words])``.

    ``words`` are the eight little-endian 32-bit words of ``sha256(name.encode("utf-8"))``, so
    the draws of one statistic depend on its name only, not on which statistics were computed
    before it or in which order.

    Parameters
    ----------
    name : str
        The statistic's name (a claim's key, a comparison's label).

    Returns
    -------
    numpy.random.SeedSequence
    """
    if not isinstance(name, str):
        raise InvalidTypeError(f"name: expected a str, found {type(name).__name__}")
    digest = hashlib.sha256(name.encode("utf-8")).digest()
    words = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 32, 4)]
    return np.random.SeedSequence([BOOTSTRAP_SEED, *words])


def bootstrap_intervals(
    d: Any, *, name: str, resamples: int = BOOTSTRAP_RESAMPLES, confidence: float = CONFIDENCE
) -> tuple[float, float, float, float]:
    """Percentile bootstrap intervals of the mean and of the median of the finite values of ``d``.

    Each resample draws ``n`` indices with replacement (``Generator.integers``, PCG64 seeded by
    :func:`bootstrap_seed` of ``name``) into the sorted sample; the mean and the median are taken of
    the same resamples,
    and the interval runs between their ``(1 - confidence) / 2`` and ``(1 + confidence) / 2``
    quantiles (``numpy.quantile``'s default linear interpolation), as
    ``scipy.stats.bootstrap(..., method="percentile")`` does.

    Parameters
    ----------
    d : array_like, shape (n,)
        The sample; non-finite values are left out.
    name : str
        Names the statistic and so seeds its draws.
    resamples : int
        Number of bootstrap resamples (at least 100).
    confidence : float
        Level of the intervals, in (0, 1).

    Returns
    -------
    mean_low, mean_high, median_low, median_high : float
        ``nan`` below 2 finite values.

    Notes
    -----
    Resampling costs ``resamples * n`` draws, seconds per statistic at ``n = 10^5``. Above
    :data:`BOOTSTRAP_MAX_N` values nothing is resampled: the mean's interval is the Student-t one
    (:func:`t_interval`; the central limit theorem makes the bootstrap's the same there) and the
    median's is the distribution-free order-statistic interval ``[x_(l), x_(n+1-l)]`` with the largest
    ``l`` such that ``P(Binomial(n, 1/2) < l) <= (1 - confidence) / 2`` (coverage at least
    ``confidence`` for any continuous distribution).
    """
    if isinstance(resamples, bool) or not isinstance(resamples, (int, np.integer)) or resamples < 100:
        raise OutOfRangeError(f"resamples: expected an integer >= 100, found {resamples!r}")
    if not 0.0 < confidence < 1.0:
        raise OutOfRangeError(f"confidence: expected a number in (0, 1), found {confidence!r}")
    x = _sample(d)
    rng = np.random.Generator(np.random.PCG64(bootstrap_seed(name)))
    n = x.size
    if n < 2:
        nan = float("nan")
        return nan, nan, nan, nan
    xs = np.sort(x)
    if n > BOOTSTRAP_MAX_N:
        _mean, t_lo, t_hi = t_interval(x) if confidence == CONFIDENCE else _t_at(x, confidence)
        tail = (1.0 - confidence) / 2.0
        # P(Binomial(n, 1/2) <= l - 1) for l = 1 .. n // 2; the largest l whose value is <= tail
        cdf = scipy.special.bdtr(np.arange(n // 2), n, 0.5)
        ok = np.flatnonzero(cdf <= tail)
        lo_i = int(ok[-1]) if ok.size else 0  # 0-based index of x_(l)
        return float(t_lo), float(t_hi), float(xs[lo_i]), float(xs[n - 1 - lo_i])
    k = n // 2
    means = np.empty(int(resamples))
    medians = np.empty(int(resamples))
    rows = max(1, _CHUNK_VALUES // n)
    for lo in range(0, int(resamples), rows):
        hi = min(int(resamples), lo + rows)
        idx = rng.integers(0, n, size=(hi - lo, n), dtype=np.int32 if n < 2**31 else np.int64)
        means[lo:hi] = xs[idx].mean(axis=1)
        # xs is sorted, so the resample's order statistics are xs at its indices' order statistics
        # (a partition of integers is about twice as fast as np.median of the values)
        part = np.partition(idx, [k - 1, k] if n % 2 == 0 else [k], axis=1)
        medians[lo:hi] = xs[part[:, k]] if n % 2 else 0.5 * (xs[part[:, k - 1]] + xs[part[:, k]])
    q = [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0]
    ml, mh = np.quantile(means, q)
    dl, dh = np.quantile(medians, q)
    return float(ml), float(mh), float(dl), float(dh)


def _side(low: float, high: float, direction: str, threshold: float) -> int:
    """+1: the interval lies strictly on the claimed side, -1: on the other side, 0: otherwise."""
    if not (np.isfinite(low) and np.isfinite(high)):
        return 0
    if high < threshold:
        return 1 if direction == "<" else -1
    if low > threshold:
        return 1 if direction == ">" else -1
    return 0


def paired_verdict(
    d: Any,
    direction: str,
    threshold: float = 0.0,
    *,
    name: str,
    alpha: float = ALPHA,
    resamples: int = BOOTSTRAP_RESAMPLES,
) -> PairedTest:
    """Test a paired sample against a claimed direction and give the verdict of the rule (D-CLAIM-STATS).

    Parameters
    ----------
    d : array_like, shape (n,)
        Paired per-episode differences (or any per-episode statistic); non-finite values are
        left out.
    direction : {"<", ">"}
        The claim: ``d`` lies below (``"<"``) or above (``">"``) ``threshold``.
    threshold : float
        The value the claim is tested against.
    name : str
        The statistic's name; seeds its bootstrap draws (:func:`bootstrap_seed`).
    alpha : float
        One-sided level of the sign and Wilcoxon tests, in (0, 0.5). Pass ``alpha / k`` for a
        Bonferroni correction over ``k`` statistics.
    resamples : int
        Bootstrap resamples.

    Returns
    -------
    PairedTest
        Every statistic and ``verdict``, one of :data:`CLAIMED`, :data:`OPPOSITE`, :data:`MIXED`,
        :data:`INCONCLUSIVE`:

        * location side: claimed (opposite) when the sign test and the Wilcoxon test both have
          one-sided p < ``alpha`` on that side and the 95% bootstrap interval of the median lies
          strictly on that side of ``threshold``; else none;
        * mean side: the side on which the whole 95% Student-t interval of the mean lies, if any;
        * verdict: the location side, unless the mean lies on the other one (then mixed); without a
          location side, mixed when the mean lies on one side and most non-tied episodes on the
          other, else inconclusive. Fewer than 2 finite values: inconclusive.
    """
    _direction(direction)
    if not (isinstance(threshold, (int, float, np.floating, np.integer)) and np.isfinite(threshold)):
        raise OutOfRangeError(f"threshold: expected a finite number, found {threshold!r}")
    if not (isinstance(alpha, (int, float, np.floating)) and 0.0 < alpha < 0.5):
        raise OutOfRangeError(f"alpha: expected a number in (0, 0.5), found {alpha!r}")
    x = _sample(d)
    thr = float(threshold)
    mean, lo, hi = t_interval(x)
    p_s, p_so, wins, losses, ties = sign_test(x, direction, thr)
    p_w, p_wo, exact = wilcoxon_test(x, direction, thr)
    bml, bmh, bdl, bdh = bootstrap_intervals(x, name=name, resamples=resamples)
    median = float(np.median(x)) if x.size else float("nan")

    median_side = _side(bdl, bdh, direction, thr)
    location = 0
    if p_s < alpha and p_w < alpha and median_side == 1:
        location = 1
    elif p_so < alpha and p_wo < alpha and median_side == -1:
        location = -1
    mean_side = _side(lo, hi, direction, thr)
    majority = int(np.sign(wins - losses))
    if x.size < 2:
        verdict = INCONCLUSIVE
    elif location != 0:
        verdict = MIXED if mean_side == -location else (CLAIMED if location == 1 else OPPOSITE)
    elif mean_side != 0 and majority == -mean_side:
        verdict = MIXED
    else:
        verdict = INCONCLUSIVE
    return PairedTest(
        name=name,
        direction=direction,
        threshold=thr,
        n=int(x.size),
        wins=wins,
        losses=losses,
        ties=ties,
        mean=mean,
        ci_low=lo,
        ci_high=hi,
        median=median,
        p_sign=p_s,
        p_sign_opposite=p_so,
        p_wilcoxon=p_w,
        p_wilcoxon_opposite=p_wo,
        wilcoxon_exact=exact,
        boot_mean_low=bml,
        boot_mean_high=bmh,
        boot_median_low=bdl,
        boot_median_high=bdh,
        resamples=int(resamples),
        alpha=float(alpha),
        verdict=verdict,
    )


# ---- shares and tails over episodes ------------------------------------------------------------

WILSON_Z = 1.959963984540054
"""The standard normal 0.975 quantile: the Wilson intervals of :func:`wilson_interval` are 95%."""


def wilson_interval(successes: int, trials: int, *, z: float = WILSON_Z) -> tuple[float, float]:
    """The Wilson score interval of a binomial share ``successes / trials`` (95% by default).

    ``(c - h, c + h)`` with ``c = (x + z^2 / 2) / (K + z^2)`` and
    ``h = z sqrt(x (K - x) / K + z^2 / 4) / (K + z^2)``; within [0, 1], and ``(nan, nan)`` for ``K = 0``.

    Parameters
    ----------
    successes : int
        ``x``, with ``0 <= x <= trials``.
    trials : int
        ``K >= 0``.
    z : float
        The normal quantile of the interval's level (> 0).

    Returns
    -------
    (float, float)
    """
    K = v.integer("trials", trials, low=0)
    x = v.integer("successes", successes, low=0)
    if x > K:
        raise OutOfRangeError(f"successes: expected a value <= trials = {K}, found {x}")
    zz = v.scalar("z", z, low=0.0, low_open=True)
    if K == 0:
        return float("nan"), float("nan")
    c = (x + zz**2 / 2) / (K + zz**2)
    h = zz * np.sqrt(x * (K - x) / K + zz**2 / 4) / (K + zz**2)
    return max(0.0, float(c - h)), min(1.0, float(c + h))


def cvar(values: Any, level: float = 0.9) -> float:
    """The conditional value at risk ``CVaR_level`` of the empirical distribution of ``values`` (upper tail).

    Rockafellar and Uryasev's definition,
    ``CVaR_b(X) = min_c { c + E[(X - c)_+] / (1 - b) }``, with the expectation over the empirical
    distribution of the ``K`` finite values (each of weight ``1 / K``). The minimum is attained at
    ``c = VaR_b``, the lower ``b``-quantile ``x_(ceil(b K))`` of the sorted values
    ``x_(1) <= ... <= x_(K)``, so ``CVaR_b = x_(j) + sum_i (x_i - x_(j))_+ / ((1 - b) K)`` with
    ``j = ceil(b K)``: the mean of the worst ``(1 - b)`` share of the values, the value ``x_(j)``
    weighted by the fraction of it that falls in that share. ``CVaR_b >= VaR_b`` and
    ``mean <= CVaR_b <= max``; with ``b K`` an integer it is the mean of the ``(1 - b) K`` largest
    values (at ``b = 0.9`` and ``K = 20``: the mean of the two largest).

    Parameters
    ----------
    values : array_like
        The sample (NaN entries are left out).
    level : float
        ``b`` in ``[0, 1)``.

    Returns
    -------
    float
        NaN when no value is finite.
    """
    b = v.scalar("level", level, low=0.0, high=1.0, high_open=True)
    x = np.sort(np.asarray(values, dtype=float).ravel())
    x = x[np.isfinite(x)]
    K = x.size
    if K == 0:
        return float("nan")
    j = max(1, int(np.ceil(b * K - 1e-12)))  # the 1-based index of VaR_b (tolerates b K = integer rounding)
    c = x[j - 1]
    return float(c + np.sum(np.maximum(x - c, 0.0)) / ((1.0 - b) * K))
