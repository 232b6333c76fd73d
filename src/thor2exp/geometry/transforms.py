"""Rigid-motion idioms of the reference code, in Open3D >= 0.10 semantics (spec §0.1-0.2).

A working cloud is an (N + 2, 3) float64 array of "rows": N object rows followed by the two camera markers
``cam1 = (0, 0, -0.1)`` and ``cam2 = (0, 0, 0)`` (cam2 last). Rotations turn about the mean of ALL rows
(markers included), exactly as Open3D's ``rotate(R)`` without a centre; measurements use the object rows only.
"""

from __future__ import annotations

import math

import numpy as np

from ._fast import col_min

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


def rotate_about_centroid(rows: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``p <- R (p - c) + c`` with c the mean of ALL rows (Open3D ``rotate(R)``, spec §0.2). (M, 3) -> (M, 3)."""
    c = rows.mean(axis=0)
    return (rows - c) @ R.T + c


def translate_to_origin(rows: np.ndarray, n_measure: int | None = None) -> np.ndarray:
    """THOR's ``T``: subtract the per-axis minimum over the first ``n_measure`` rows from all rows.

    ``n_measure`` defaults to all rows but the two markers (``rows[:-2]``, spec §0.2). The training-path
    compat bug (§4.1 step 5) passes ``len(rows) - 2`` after the markers were dropped.
    """
    n = len(rows) - 2 if n_measure is None else n_measure
    return rows - col_min(rows[:n])


def append_markers(points: np.ndarray) -> np.ndarray:
    """(N, 3) object points -> (N + 2, 3) rows with cam1 and cam2 appended (spec §0.1)."""
    return np.concatenate([np.asarray(points, dtype=np.float64), np.array([CAM1, CAM2])])


def orient_cam_bottom(rows: np.ndarray) -> np.ndarray:
    """THOR's ``orientCamBottom``: if cam2 lies above the object's lowest point, ``rotate(Rx(pi))`` (§4.1, §6.3).

    The test is relative: ``cam2.z - min(object z) > 0``.
    """
    if rows[-1, 2] - rows[:-2, 2].min() > 0:
        return rotate_about_centroid(rows, rot_x(math.pi))
    return rows
