"""Exact, faster forms of small reductions (speed only; results are bit-identical): column min / max of (N, k)
row arrays, and ``np.gradient`` / last-repeated differences of many line segments in one pass.

NumPy reduces ``a.min(axis=0)`` of a C-ordered (N, 3) array with an inner loop of length 3, which is ~8x slower
than reducing each contiguous-strided column on its own. min / max are exact, so the per-column form returns the
same values (NaN propagates the same way). Sums and means are NOT rewritten this way: their rounding depends
on the summation order.
"""

from __future__ import annotations

import numpy as np

__all__ = ["col_min", "col_max", "segment_gradient", "segment_diff_last"]


def col_min(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=0)`` of a 2-D array (N, k), N >= 1: (k,) of ``a.dtype``, bit-identical."""
    return np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)


def col_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=0)`` of a 2-D array (N, k), N >= 1: (k,) of ``a.dtype``, bit-identical."""
    return np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)


def segment_gradient(f: np.ndarray, x: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """``np.gradient(f[s:e], x[s:e])`` of every segment ``[starts[i], starts[i + 1])`` (the last one ends at
    ``len(f)``), concatenated, in one vectorised pass: bit-identical, segments of length >= 2.

    It reproduces NumPy's formulas (``edge_order=1``) with their evaluation order: first-order one-sided edges;
    in the interior ``(f[i+1] - f[i-1]) / (2 dx)`` when every spacing of the segment equals its first (NumPy's
    "uniform" shortcut) and else the second-order non-uniform stencil ``a f[i-1] + b f[i] + c f[i+1]``. Division by a
    zero spacing gives inf / NaN exactly as NumPy does (callers silence the warnings).
    """
    f = np.asarray(f, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    n = len(f)
    starts = np.asarray(starts, dtype=np.int64)
    if n == 0:
        return np.zeros(0)
    seg = np.zeros(n, dtype=np.int64)
    seg[starts[1:]] = 1
    seg = np.cumsum(seg)  # segment id of every element
    ends = np.append(starts[1:], n)
    if np.any(ends - starts < 2):
        raise ValueError("segment_gradient: every segment needs at least 2 elements")
    first = np.zeros(n, dtype=bool)
    first[starts] = True
    last = np.zeros(n, dtype=bool)
    last[ends - 1] = True
    dx = np.diff(x)                                  # dx[i] = x[i+1] - x[i] (across segment ends: unused)
    # uniform segment: every within-segment spacing equals the segment's first one
    inner = ~last[:-1]                               # dx[i] lies inside a segment
    dx0 = dx[starts]                                 # first spacing of each segment
    differs = np.zeros(n - 1, dtype=bool)
    differs[inner] = dx[inner] != dx0[seg[:-1][inner]]
    uniform = np.bincount(seg[:-1], differs, minlength=len(starts)) == 0
    out = np.empty(n)
    df = np.diff(f)
    i = np.flatnonzero(first)
    out[i] = df[i] / dx[i]                           # (f[1] - f[0]) / dx_0
    i = np.flatnonzero(last)
    out[i] = df[i - 1] / dx[i - 1]                   # (f[-1] - f[-2]) / dx_n (== dx_0 when uniform)
    mid = ~(first | last)
    u = mid & uniform[seg]
    i = np.flatnonzero(u)
    out[i] = (f[i + 1] - f[i - 1]) / (2.0 * dx0[seg[i]])
    i = np.flatnonzero(mid & ~u)
    dx1, dx2 = dx[i - 1], dx[i]
    a = -(dx2) / (dx1 * (dx1 + dx2))
    b = (dx2 - dx1) / (dx1 * dx2)
    c = dx1 / (dx2 * (dx1 + dx2))
    out[i] = a * f[i - 1] + b * f[i] + c * f[i + 1]
    return out


def segment_diff_last(x: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per segment (as :func:`segment_gradient`, length >= 2): ``np.append(np.diff(x), np.diff(x)[-1])``,
    concatenated."""
    x = np.asarray(x)
    n = len(x)
    out = np.empty(n, dtype=np.result_type(x.dtype, np.float64) if x.dtype.kind != "f" else x.dtype)
    if n == 0:
        return out
    ends = np.append(np.asarray(starts, dtype=np.int64)[1:], n)
    dx = np.diff(x)
    out[:-1] = dx
    out[ends - 1] = dx[ends - 2]
    return out
