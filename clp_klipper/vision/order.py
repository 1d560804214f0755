"""Order statistics of small 1-D float arrays: the numbers np.median and np.percentile give, without
their general machinery (axes, NaN handling, weights), which costs more than the partition itself
on the few hundred to few thousand values detection asks about. Inputs: 1-D float arrays, non-empty,
no NaN (tests/test_vision_order.py checks them against numpy)."""
from __future__ import annotations

import math

import numpy as np


def median(a: np.ndarray):
    """np.median(a): the middle value, or the mean of the two middle ones in a's own precision."""
    n = a.size
    h = n // 2
    if n % 2:
        return np.partition(a, h)[h]
    p = np.partition(a, (h - 1, h))
    return (p[h - 1] + p[h]) / 2


def percentile(a: np.ndarray, q: float):
    """np.percentile(a, q) with its default ("linear") method: between the two values at rank
    (n - 1) q / 100, in a's own precision, as numpy's _lerp computes it."""
    n = a.size
    v = (n - 1) * (q / 100)
    if v >= n - 1:
        return np.partition(a, n - 1)[n - 1]          # the largest (numpy's index -1 for both)
    lo = math.floor(v)
    p = np.partition(a, (lo, lo + 1))
    x, y = p[lo], p[lo + 1]
    t = v - lo
    d = y - x
    return y - d * (1 - t) if t >= 0.5 else x + d * t
