"""Surface normals from depth (geometry/surface_normals.py): plane and sphere vs analytic normals, hole filling."""

import numpy as np
import pytest

from thor2exp.camera import Intrinsics
from thor2exp.errors import ConfigError
from thor2exp.geometry.surface_normals import (NormalsParams, fill_holes, normals_to_uint8, surface_normal_image,
                                               surface_normals)

INTR = Intrinsics(525.0, 530.0, 160.3, 118.7, 320, 240)


def _rays(intr, H, W, origin=(0, 0)):
    r, c = np.mgrid[origin[0]:origin[0] + H, origin[1]:origin[1] + W].astype(np.float64)
    return np.stack([(c - intr.cx) / intr.fx, (r - intr.cy) / intr.fy, np.ones_like(r)], axis=-1)


def _plane_depth(n0, d, intr, H=None, W=None, origin=(0, 0)):
    q = _rays(intr, H or intr.height, W or intr.width, origin)
    return d / (q @ n0)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


@pytest.mark.parametrize("n_raw", [(0.0, 0.0, -1.0), (0.3, -0.2, -1.0), (-0.6, 0.4, -0.7)])
def test_plane_normals_match_analytic(n_raw):
    n0 = np.asarray(n_raw) / np.linalg.norm(n_raw)
    d = float(n0 @ np.array([0.0, 0.0, 1.2]))  # the plane passes through (0, 0, 1.2)
    depth = _plane_depth(n0, d, INTR)
    assert (depth > 0).all()
    n, ok = surface_normals(depth.astype(np.float32), INTR)
    assert ok.all()
    assert _angle_deg(n, n0).max() < 0.05  # float32 depth; a plane has exact finite differences
    # the analytic normal points towards the camera; a flipped plane equation gives the same image
    n2, _ = surface_normals(depth, INTR, NormalsParams(fill_iterations=0))
    assert _angle_deg(n2, n0).max() < 1e-4


def test_window_origin_uses_frame_intrinsics():
    n0 = np.array([0.5, 0.1, -0.8]); n0 /= np.linalg.norm(n0)
    d = float(n0 @ np.array([0.0, 0.0, 1.0]))
    full = _plane_depth(n0, d, INTR)
    win = full[50:90, 200:260]
    n, ok = surface_normals(win, INTR, origin=(50, 200))
    assert ok.all() and _angle_deg(n, n0).max() < 1e-4
    n_wrong, _ = surface_normals(win, INTR, origin=(0, 0))  # the window's own origin is wrong
    assert _angle_deg(n_wrong, n0).max() > 1.0


def test_sphere_normals_match_analytic():
    C, R = np.array([0.03, -0.02, 0.8]), 0.15
    q = _rays(INTR, INTR.height, INTR.width)
    qq, qc = np.sum(q * q, -1), q @ C
    disc = qc ** 2 - qq * (C @ C - R * R)
    hit = disc > 0
    t = np.where(hit, (qc - np.sqrt(np.where(hit, disc, 0))) / qq, 0.0)
    depth = np.where(hit, t, 0.0)  # z = t because q_z = 1; background = 0 (invalid)
    P = q * t[..., None]
    n_true = (P - C) / R
    n, ok = surface_normals(depth, INTR, NormalsParams(fill_iterations=0))
    # interior pixels whose 3x3 neighbourhood is on the sphere, away from grazing angles
    from scipy.ndimage import binary_erosion

    inner = binary_erosion(hit, iterations=2) & (n_true[..., 2] < -0.5)
    assert inner.sum() > 5000
    err = _angle_deg(n[inner], n_true[inner])
    assert np.median(err) < 0.05 and err.max() < 1.0
    assert (n[inner, 2] < 0).all()  # oriented towards the camera
    assert not ok[~np.pad(hit, 1)[1:-1, 1:-1]].any()  # background pixels get no normal


def test_hole_filling_median_and_growth():
    d = np.full((7, 7), 2.0)
    d[3, 3] = 0.0
    d[2, 2], d[2, 3], d[2, 4] = 1.0, 1.0, 5.0  # neighbours of (3,3): 1, 1, 5, 2, 2, 2, 2, 2 -> median 2
    out, ok = fill_holes(d, 1)
    assert ok.all() and out[3, 3] == 2.0
    d2 = np.full((5, 5), 1.0)
    d2[[0, 0], [1, 3]] = 3.0
    d2[1, 2] = np.nan
    out, _ = fill_holes(d2, 1)  # neighbours 1,3,1,3? -> (0,1)=3,(0,2)=1,(0,3)=3, row1: 1,1, row2: 1,1,1
    assert out[1, 2] == 1.0

    # a 5x5 hole in a plane needs 3 passes; the filled values stay on the plane
    n0 = np.array([0.2, -0.1, -1.0]); n0 /= np.linalg.norm(n0)
    depth = _plane_depth(n0, float(n0 @ [0, 0, 1.0]), INTR)
    holed = depth.copy()
    holed[100:105, 150:155] = 0.0
    rng = np.random.default_rng(0)
    holed[rng.random(holed.shape) < 0.05] = np.nan
    f1, ok1 = fill_holes(holed, 1)
    assert not ok1[102, 152] and ok1[100, 150]
    f3, ok3 = fill_holes(holed, 3)
    assert ok3.all()
    assert np.abs(f3 - depth).max() < 2e-3  # metres; the median of a smooth surface's neighbours
    n, ok = surface_normals(holed, INTR, NormalsParams(fill_iterations=3))
    assert ok.all() and np.median(_angle_deg(n, n0)) < 0.5
    # without filling the holes have no normal
    _, ok0 = surface_normals(holed, INTR, NormalsParams(fill_iterations=0))
    assert not ok0[102, 152]


def test_uint8_mapping_and_validation():
    n = np.array([[[0.0, 0.0, -1.0], [1.0, -1.0, 0.0]]])
    img = normals_to_uint8(n, np.array([[True, False]]))
    assert img.dtype == np.uint8 and img[0, 0].tolist() == [128, 128, 0] and img[0, 1].tolist() == [0, 0, 0]
    depth = np.full((10, 12), 1.0, np.float32)
    img = surface_normal_image(depth, INTR)
    assert img.shape == (10, 12, 3) and img.dtype == np.uint8
    with pytest.raises(ConfigError, match="fill_iterations"):
        NormalsParams(fill_iterations=-1)
