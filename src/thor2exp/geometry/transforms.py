"""Rigid-motion idioms of the reference code, in Open3D >= 0.10 semantics (spec §0.1-0.2).

A working cloud is an (N + 2, 3) float64 array of "rows": N object rows followed by the two camera markers
``cam1 = (0, 0, -0.1)`` and ``cam2 = (0, 0, 0)`` (cam2 last). Rotations turn about the mean of ALL rows
(markers included), exactly as Open3D's ``rotate(R)`` without a centre; measurements use the object rows only.

``mean_rows``, ``sub_cols``, ``add_cols`` and ``sub_cols_inplace`` are bit-identical, faster forms of
``a.mean(axis=0)``, ``a - v``, ``a + v`` and ``a -= v`` on (N, k) float64 rows (speed only; see their docstrings
for why they are exact).
"""

from __future__ import annotations

import math

import numpy as np

from .reductions import col_min

__all__ = [
    "CAM1",
    "CAM2",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotate_about_centroid",
    "translate_to_origin",
    "append_markers",
    "orient_cam_bottom",
    "mean_rows",
    "sub_cols",
    "add_cols",
    "sub_cols_inplace",
]

CAM1 = (0.0, 0.0, -0.1)
CAM2 = (0.0, 0.0, 0.0)


def rot_x(t: float) -> np.ndarray:
    """Rx(t) = [[1,0,0],[0,c,-s],[0,s,c]] (right-handed, column vectors)."""
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(t: float) -> np.ndarray:
    """Ry(t) = [[c,0,s],[0,1,0],[-s,0,c]]."""
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(t: float) -> np.ndarray:
    """Rz(t) = [[c,-s,0],[s,c,0],[0,0,1]]."""
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _is_rows(a, v=None) -> bool:
    """A C-ordered 2-D float64 ndarray with at least one row (and, if given, a float64 ndarray ``v`` of shape (k,)):
    where the fast forms below apply."""
    return (type(a) is np.ndarray and a.ndim == 2 and a.dtype == np.float64 and a.shape[0] > 0
            and a.flags.c_contiguous
            and (v is None or (type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (a.shape[1],))))


def _groups(a: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Column views of C-ordered (N, k) float64 rows: each adjacent pair (j, j + 1) as ONE complex128 column (the
    two doubles of a row are adjacent), an odd last column as float64. NumPy's complex add / subtract works on
    the real and imaginary parts separately (one IEEE operation each), so a pair costs one strided pass."""
    k = a.shape[1]
    out = [(j, a[:, j:j + 2].view(np.complex128)[:, 0]) for j in range(0, k - 1, 2)]
    if k % 2:
        out.append((k - 1, a[:, k - 1]))
    return out


def _scalar(v: np.ndarray, j: int, col: np.ndarray):
    return complex(v[j], v[j + 1]) if col.dtype == np.complex128 else v[j]


def mean_rows(a: np.ndarray) -> np.ndarray:
    """``a.mean(axis=0)`` of (N, k) rows, bit for bit: (k,) float64.

    NumPy reduces axis 0 of a C-ordered (N, k) array row by row (``s += a[i]`` with an inner loop of length k,
    starting from the identity +0.0), i.e. a plain sequential sum per column, slowly. ``np.add.accumulate`` on
    each column performs the same sequential additions (starting from ``a[0]`` instead of ``+0.0 + a[0]``, which
    can only differ in the sign of an all-zero partial sum; the final ``+ 0.0`` makes a −0.0 total +0.0 as NumPy
    has it and leaves every other value unchanged); the division by N is the same. Two columns at a time as
    complex numbers (:func:`_groups`). Other inputs: ``a.mean(axis=0)``.
    """
    if not _is_rows(a):
        return a.mean(axis=0)
    n, k = a.shape
    s = np.empty(k)
    for j, col in _groups(a):
        last = np.add.accumulate(col)[-1]
        if col.dtype == np.complex128:
            s[j], s[j + 1] = last.real, last.imag
        else:
            s[j] = last
    s += 0.0
    s /= n
    return s


def sub_cols(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``a - v`` for (N, k) rows and a (k,) vector, column by column (the same element-wise subtractions; NumPy's
    broadcast loop over rows of length k is ~3x slower). New C-ordered array; other inputs: ``a - v``."""
    if not _is_rows(a, v):
        return a - v
    out = np.empty_like(a)
    for (j, src), (_, dst) in zip(_groups(a), _groups(out)):
        np.subtract(src, _scalar(v, j, src), out=dst)
    return out


def add_cols(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``a + v`` for (N, k) rows and a (k,) vector, IN PLACE when ``a`` is C-ordered float64 (returns ``a``);
    otherwise returns the new array ``a + v``. Element-wise the same additions, column by column."""
    if not _is_rows(a, v) or not a.flags.writeable:
        return a + v
    for j, col in _groups(a):
        col += _scalar(v, j, col)
    return a


def sub_cols_inplace(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``a -= v`` column by column for C-ordered float64 (N, k) rows and a float64 (k,) vector (else ``a -= v``)."""
    if not _is_rows(a, v) or not a.flags.writeable:
        a -= v
        return a
    for j, col in _groups(a):
        col -= _scalar(v, j, col)
    return a


def rotate_about_centroid(rows: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``p <- R (p - c) + c`` with c the mean of ALL rows (Open3D ``rotate(R)``, spec §0.2). (M, 3) -> (M, 3)."""
    c = mean_rows(rows)
    return add_cols(sub_cols(rows, c) @ R.T, c)


def translate_to_origin(rows: np.ndarray, n_measure: int | None = None) -> np.ndarray:
    """THOR's ``T``: subtract the per-axis minimum over the first ``n_measure`` rows from all rows.

    ``n_measure`` defaults to all rows but the two markers (``rows[:-2]``, spec §0.2). The training-path
    compat bug (§4.1 step 5) passes ``len(rows) - 2`` after the markers were dropped.
    """
    n = len(rows) - 2 if n_measure is None else n_measure
    return sub_cols(rows, col_min(rows[:n]))


_MARKERS = np.array([CAM1, CAM2])
_MARKERS.setflags(write=False)


def append_markers(points: np.ndarray) -> np.ndarray:
    """(N, 3) object points -> (N + 2, 3) rows with cam1 and cam2 appended (spec §0.1)."""
    return np.concatenate([np.asarray(points, dtype=np.float64), _MARKERS])


def orient_cam_bottom(rows: np.ndarray) -> np.ndarray:
    """THOR's ``orientCamBottom``: if cam2 lies above the object's lowest point, ``rotate(Rx(pi))`` (§4.1, §6.3).

    The test is relative: ``cam2.z - min(object z) > 0``.
    """
    if rows[-1, 2] - rows[:-2, 2].min() > 0:
        return rotate_about_centroid(rows, rot_x(math.pi))
    return rows
