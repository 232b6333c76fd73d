"""References of the flow rule for test_geometry_facts.py: a literal copy of its curvature statistic before the
speed work (two-pass ball sums) and of the line gradients, and THOR's curvature written point by point as the spec
describes it (ball query, ``np.cov``, ``np.linalg.eig``). Only the arithmetic that feeds the output is kept, in its
original order; do not "improve" it."""

from __future__ import annotations

import warnings

import numpy as np


def face_curvature_reference(pts: np.ndarray, radius: float, compat: bool) -> np.ndarray:
    from scipy.spatial import cKDTree

    n = len(pts)
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    owner = np.concatenate([np.arange(n), pairs[:, 0], pairs[:, 1]])
    other = np.concatenate([np.arange(n), pairs[:, 1], pairs[:, 0]])
    order = np.lexsort((other, owner))
    owner, other = owner[order], other[order]
    lens = np.bincount(owner, minlength=n)
    q = pts[other]
    mean = np.stack([np.bincount(owner, q[:, i], n) for i in range(3)], axis=1) / lens[:, None]
    d = q - mean[owner]
    cov = np.zeros((n, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            s = np.bincount(owner, d[:, i] * d[:, j], n)
            cov[:, i, j] = s
            cov[:, j, i] = s
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = cov / (lens - 1)[:, None, None]
    cov = np.nan_to_num(cov, nan=0.0, posinf=0.0, neginf=0.0)
    if compat:
        ev = np.linalg.eig(cov)[0].real
        third = ev[:, 2]
    else:
        ev = np.linalg.eigvalsh(cov)
        third = ev[:, 0]
    total = ev.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total != 0, third / np.where(total != 0, total, 1.0), 0.0)


def face_curvature_thor(pts: np.ndarray, radius: float) -> np.ndarray:
    """THOR's ``getCurvatureKDTreeFaceWGrad`` curvature, one point at a time (spec §6.4 step 21)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(pts)
    out = np.zeros(len(pts))
    for k, p in enumerate(pts):
        ball = pts[tree.query_ball_point(p, radius)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a one-point ball: np.cov divides by zero -> NaN -> 0
            cov = np.nan_to_num(np.cov(ball.T))
        ev = np.linalg.eig(cov)[0].real
        out[k] = ev[2] / ev.sum() if ev.sum() != 0 else 0.0
    return out


def line_gradients_reference(pts: np.ndarray, keys: np.ndarray, curv: np.ndarray, u_axis: int, w_axis: int
                             ) -> np.ndarray:
    """The flow rule's per-line gradient loop (compat=True: each line in array order), as it was before the
    vectorised form."""
    g = np.zeros(len(pts))
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    bounds = np.flatnonzero(np.diff(ks) != 0) + 1
    for grp in np.split(order, bounds):
        if len(grp) < 2:
            continue
        u, w, c = pts[grp, u_axis], pts[grp, w_axis], curv[grp]
        du = np.diff(u)
        du = np.append(du, du[-1])
        dw = np.diff(w)
        dw = np.append(dw, dw[-1])
        with np.errstate(invalid="ignore", divide="ignore"):
            val = np.gradient(c, u) * (du / dw)
        g[grp] = val
    return g
