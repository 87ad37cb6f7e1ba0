"""The estimator's order statistics: median, percentile and the robust σ, by partial sorting.

``np.median`` and ``np.percentile`` sort (or partition) through several layers of checks whose cost is most of
a call on the few hundred values a fit step has; these give the same values with one ``np.partition``.
"""

from __future__ import annotations

import math

import numpy as np

#: arrays at least this long take :func:`median`'s one-point partition
ONE_POINT_MEDIAN_FROM = 1000
#: the MAD of normally distributed values times this is their σ
MAD_TO_SIGMA = 1.4826


def percentile(vals: np.ndarray, q: float) -> float:
    """``np.percentile(vals, q)`` (linear interpolation) by partial sorting: several times faster on small arrays.
    Its interpolation is a + (b − a)·t throughout, numpy's within a rounding (numpy's is b − (b − a)·(1 − t) from
    t = 0.5 on; :func:`percentiles` is that, exactly)."""
    pos = (vals.size - 1) * q / 100.0
    lo = math.floor(pos)
    hi = min(lo + 1, vals.size - 1)
    part = np.partition(vals, (lo, hi)) if hi != lo else np.partition(vals, lo)
    return float(part[lo] + (part[hi] - part[lo]) * (pos - lo))


def percentiles(vals: np.ndarray, q: tuple[float, ...]) -> np.ndarray:
    """``np.percentile(vals, q)`` of a 1-d array, bit for bit (its 'linear' method: the same virtual index, the
    same interpolation either side of t = 0.5, the same dtype), on one partition: without np.percentile's generic
    machinery, which costs more than the partition on the few thousand values of a front-view plane or a beam's
    band."""
    n = vals.size
    vi = (n - 1) * (np.asarray(q, dtype=np.float64) / 100.0)
    prev = np.floor(vi).astype(np.intp)
    nxt = np.minimum(prev + 1, n - 1)
    part = np.partition(vals, np.unique(np.concatenate([prev, nxt])))
    a, b = part[prev], part[nxt]
    t = vi - prev
    diff = b - a
    return np.where(t >= 0.5, b - diff * (1 - t), a + diff * t)


def median(vals: np.ndarray) -> float:
    """``np.median`` (of a non-empty array without NaNs) by partial sorting; the same value, without the overhead.

    For an even count the two middle values come from a partition at both points on small arrays, and on large
    ones (the face fit's thousands of residuals) from one at the upper point and the largest value before it,
    whichever is the quicker at that size (``ONE_POINT_MEDIAN_FROM``, docs/tuning.md)."""
    k = vals.size // 2
    if vals.size % 2:
        return float(np.partition(vals, k)[k])
    if vals.size < ONE_POINT_MEDIAN_FROM:
        part = np.partition(vals, (k - 1, k))
        return float(part[k - 1] + part[k]) / 2.0
    part = np.partition(vals, k)
    return float(part[:k].max() + part[k]) / 2.0


def robust_sigma(vals: np.ndarray, k: float = 1.0) -> float:
    """``k`` robust σ of ``vals`` (non-empty, no NaNs): ``k · 1.4826 · median(|vals − median(vals)|)``.

    Evaluated left to right, ``(k · 1.4826) · MAD``, so that a band of ``k`` σ is the very value the fits wrote
    out before (and with k = 1 it is ``1.4826 · MAD`` exactly)."""
    return k * MAD_TO_SIGMA * median(np.abs(vals - median(vals)))
