"""Exact, faster forms of small reductions on (N, k) row arrays (speed only; results are bit-identical).

NumPy reduces ``a.min(axis=0)`` of a C-ordered (N, 3) array with an inner loop of length 3, which is ~8x slower
than reducing each contiguous-strided column on its own. min / max are exact, so the per-column form returns the
same values (NaN propagates the same way). Sums and means are NOT rewritten this way: their rounding depends
on the summation order.
"""

from __future__ import annotations

import numpy as np

__all__ = ["col_min", "col_max"]


def col_min(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=0)`` of a 2-D array (N, k), N >= 1: (k,) of ``a.dtype``, bit-identical."""
    return np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)


def col_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=0)`` of a 2-D array (N, k), N >= 1: (k,) of ``a.dtype``, bit-identical."""
    return np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)
