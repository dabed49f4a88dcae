"""numpy's answers for the 3- and 4-vectors of a 1 kHz tick, without numpy's call overhead.

For arrays this small a numpy function spends microseconds dispatching and nanoseconds
computing (``np.all(np.isfinite(v))`` about 4 µs on a 2-core host, ``np.linalg.norm(v)`` 1.5 µs,
``np.clip`` 3 µs). Each function here computes the same result bit for bit — the same
arithmetic in the same order — for 1-D float64 arrays, and is tested to against numpy itself
(``tests/test_small.py``).
"""

from __future__ import annotations

import math

import numpy as np


def all_finite(v: np.ndarray) -> bool:
    """``bool(np.all(np.isfinite(v)))`` for a float array of any shape."""
    return all(map(math.isfinite, v.ravel().tolist()))


def norm(v: np.ndarray) -> float:
    """``float(np.linalg.norm(v))`` for a 1-D float64 array: numpy's is sqrt(v·v), the same dot."""
    return math.sqrt(v.dot(v))


def clip(v: np.ndarray, lo, hi) -> np.ndarray:
    """``np.clip(v, lo, hi)`` for ``lo <= hi`` (scalars or arrays that broadcast against v); NaN
    stays NaN. Without ``np.clip``'s wrapper, which costs more than the arithmetic on small arrays."""
    return np.minimum(np.maximum(v, lo), hi)
