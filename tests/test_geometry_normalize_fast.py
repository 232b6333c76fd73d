"""Bit-identity of the fast view-normalisation code with the literal implementation (tests/vn_reference.py).

Every speed rewrite in geometry/normalize.py and geometry/transforms.py must return the same bits as before:
these tests compare array bytes (not tolerances) on random, quantised, degenerate and adversarial inputs.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial import ConvexHull, QhullError

import vn_reference as ref
from thor2exp.errors import RasterOverflow
from thor2exp.geometry import ObjectCloud, ViewParams, align_object, need_to_flip, normalize_view, obb_axes
from thor2exp.geometry import normalize as nz
from thor2exp.testing.geometry import box_surface, random_rotation
from thor2exp.geometry.transforms import (add_cols, append_markers, mean_rows, rotate_about_centroid, rot_y,
                                          sub_cols, sub_cols_inplace, translate_to_origin)


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def _clouds(rng, n_clouds=12):
    """Object-like clouds: posed box surfaces (visible faces), noisy, millimetre-quantised, random blobs."""
    out = []
    for i in range(n_clouds):
        ext = rng.uniform(0.04, 0.3, 3)
        local = box_surface(tuple(ext), 0.005) - ext / 2
        pts = local @ random_rotation(rng).T + [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.7, 1.4)]
        pts = pts[pts[:, 2] < np.median(pts[:, 2])]  # roughly the camera-facing half
        if i % 3 == 1:
            pts = pts + rng.normal(0, 0.0005, pts.shape)
        elif i % 3 == 2:
            pts = np.round(pts, 3)
        out.append(np.ascontiguousarray(pts))
    out.append(rng.normal(size=(300, 3)) * [0.1, 0.05, 0.02] + [0, 0, 1])
    return out


def test_row_helpers_bit_identical(rng):
    cases = [rng.normal(size=(1, 3)), rng.normal(size=(5000, 3)) * 1e3 + 7, rng.normal(size=(77, 2)),
             np.round(rng.normal(size=(400, 3)), 2), np.full((9, 3), -0.0), np.zeros((3, 3)),
             rng.normal(size=(50, 3))[::2], rng.integers(-5, 5, (20, 3)), rng.normal(size=(30, 5)),
             rng.normal(size=(10, 1)), np.asfortranarray(rng.normal(size=(40, 3)))]
    for a in cases:
        assert same(mean_rows(a), a.mean(axis=0))
        v = rng.normal(size=a.shape[1])
        assert same(sub_cols(a, v), a - v)
        assert same(add_cols(np.array(a, dtype=np.float64), v), a + v)
        b = np.array(a, dtype=np.float64)
        assert same(sub_cols_inplace(b, v), a - v)
    z = np.full((4, 3), -0.0)
    assert same(mean_rows(z), z.mean(axis=0)) and math.copysign(1, mean_rows(z)[0]) == 1.0
    for _ in range(5):
        rows = rng.normal(size=(int(rng.integers(3, 3000)), 3)) * rng.uniform(0.01, 10)
        R = random_rotation(rng)
        assert same(rotate_about_centroid(rows, R), ref.rotate_about_centroid(rows, R))
        assert same(translate_to_origin(rows), ref.translate_to_origin(rows))
        assert same(translate_to_origin(rows, len(rows)), ref.translate_to_origin(rows, len(rows)))


def test_hull_vertices_equal_convexhull(rng, monkeypatch):
    for pts in _clouds(rng):
        assert same(np.asarray(nz._hull_vertices(pts), np.int64), ConvexHull(pts).vertices.astype(np.int64))
    monkeypatch.setattr(nz, "_QHULL_RUNNER", None)  # no private runner: the public ConvexHull
    pts = _clouds(rng, 1)[0]
    assert same(np.asarray(nz._hull_vertices(pts), np.int64), ConvexHull(pts).vertices.astype(np.int64))
    flat = np.c_[rng.uniform(size=(50, 2)), np.zeros(50)]
    with pytest.raises(QhullError):
        nz._hull_vertices(flat)


def test_obb_axes_bit_identical(rng):
    clouds = _clouds(rng)
    xs, ys = np.meshgrid(np.linspace(0, 0.3, 31), np.linspace(0, 0.1, 11))
    clouds.append(np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], 1) @ random_rotation(rng).T)  # planar
    for pts in clouds:
        mine, theirs = obb_axes(pts), ref.obb_axes(pts)
        assert same(mine, theirs) and mine.strides == theirs.strides  # layout too: later products see the same


def _footprint_cases(rng, n=250):
    for t in range(n):
        kind = t % 5
        m = int(rng.integers(5, 2500))
        if kind == 0:
            p = rng.uniform(0, rng.uniform(0.01, 0.95), (m, 2))
        elif kind == 1:  # clusters: several contours
            c = rng.uniform(0, 0.8, (int(rng.integers(2, 8)), 2))
            p = c[rng.integers(0, len(c), m)] + rng.normal(0, 0.01, (m, 2))
        elif kind == 2:  # v beyond the raster (rows saturate), u up to the limit
            p = np.c_[rng.uniform(0, 0.8999, m), rng.uniform(0, 1.5, m)]
        elif kind == 3:  # a ring: a hole
            a = rng.uniform(0, 2 * np.pi, m)
            r = rng.uniform(0.2, 0.25, m)
            p = np.c_[r * np.cos(a), r * np.sin(a)] + 0.3
        else:  # a lattice
            p = np.round(rng.uniform(0, 0.5, (m, 2)), 2) * rng.uniform(0.5, 1.7)
        p = p @ np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]).T + rng.normal(0, 3, 2)
        params = ViewParams(erode_size=int(rng.choice([1, 2, 5, 11, 12, 20])),
                            raster_size=int(rng.choice([8, 50, 224, 300])), threshold=int(rng.choice([0, 127, 254])))
        yield p[:, 0].copy(), p[:, 1].copy(), params


def _outcome(f, *args):
    try:
        return f(*args)
    except RasterOverflow:
        return "overflow"


def test_footprint_angle_equals_full_raster(rng):
    for u, v, params in _footprint_cases(rng):
        assert _outcome(nz.footprint_angle, u, v, params) == _outcome(ref.footprint_angle, u, v, params)


def test_window_contours_equal_full_raster_contours(rng):
    """The contour list itself (points and order), not only the angle, for windows touching the raster edges."""
    for u, v, params in _footprint_cases(rng, 120):
        n = params.raster_size
        k, kmin, kmax, _ = nz._raster_counts(np.stack([u, v]), params)
        if kmax[0] >= n:
            continue
        full = np.zeros((n, n), np.uint8)
        full[n - k[1], k[0]] = 255
        kernel = np.ones((params.erode_size,) * 2, np.uint8)
        want, _ = cv2.findContours(cv2.dilate(full, kernel), cv2.RETR_TREE, cv2.CHAIN_APPROX_NONE)
        m = params.erode_size + 1
        r0, r1 = max(n - kmax[1] - m, 0), min(n - kmin[1] + m + 1, n)
        c0, c1 = max(kmin[0] - m, 0), min(kmax[0] + m + 1, n)
        got, _ = cv2.findContours(cv2.dilate(np.ascontiguousarray(full[r0:r1, c0:c1]), kernel), cv2.RETR_TREE,
                                  cv2.CHAIN_APPROX_NONE, offset=(c0, r0))
        assert len(got) == len(want) and all(same(a, b) for a, b in zip(got, want))


def test_raster_counts_equal_digitize_near_grid_lines(rng):
    """Values on, next to and a few 1e-12 steps off the grid lines: the guess path and the exact path."""
    params = ViewParams()
    n = params.raster_size
    for _ in range(40):
        lo = rng.uniform(-3, 3, 2)
        g = [np.linspace(lo[i] - 0.1, lo[i] + 0.9, n) for i in range(2)]
        rows = []
        for i in range(2):
            base = rng.uniform(lo[i], lo[i] + 0.85, 300)
            pick = g[i][rng.integers(1, n, 60)]
            cand = [base, pick, np.nextafter(pick, np.inf), np.nextafter(pick, -np.inf),
                    pick + (g[i][1] - g[i][0]) * rng.choice([-1, 1], 60) * 10.0 ** rng.uniform(-13, -9, 60)]
            x = np.concatenate(cand)
            rows.append(np.concatenate([[lo[i]], x[x >= lo[i]]]))
        m = min(len(r) for r in rows)
        uv = np.stack([rows[0][:m], rows[1][:m]])
        k, kmin, kmax, _ = nz._raster_counts(uv, params)
        for i in range(2):
            want = np.digitize(uv[i], np.linspace(uv[i].min() - 0.1, uv[i].min() + 0.9, n))
            assert same(k[i], want.astype(np.int64)) and (kmin[i], kmax[i]) == (want.min(), want.max())
    # generic values (the guess path)
    uv = rng.uniform(0, 0.8, (2, 4000))
    k = nz._raster_counts(uv, params)[0]
    for i in range(2):
        assert same(k[i], np.digitize(uv[i], np.linspace(uv[i].min() - 0.1, uv[i].min() + 0.9, n)).astype(np.int64))


def test_need_to_flip_equals_literal(rng):
    for t in range(300):
        m = int(rng.integers(1, 400))
        ext = [0.0, 0.004, 0.01, 0.015, 0.02, rng.uniform(0, 2)][t % 6]
        x = rng.uniform(0, 1, m) * ext + rng.normal() * 3
        if t % 4 == 0:
            x = np.round(x, 2)
        if t % 5 == 0:  # values exactly on the window edges
            x = np.concatenate([x, x.min() + np.array([0.01, 0.02, 0.005]), [x.max() - 0.01]])
        b = rng.uniform(size=len(x)) < rng.uniform(0, 1)
        pts = np.c_[x, np.zeros_like(x), np.zeros_like(x)]
        for step in (0.01, 0.005):
            assert need_to_flip(pts, b, step) == ref.need_to_flip(pts, b, step)
            assert need_to_flip(pts[:, :1], b, step) == ref.need_to_flip(pts[:, :1], b, step)


@pytest.mark.parametrize("order", ["code", "scale_first"])
def test_align_object_bit_identical(rng, order):
    params = ViewParams(order=order)
    for i, pts in enumerate(_clouds(rng, 9)):
        flags = np.zeros(len(pts), bool)
        if i % 2:
            axis = np.linalg.svd(pts - pts.mean(0))[2][0]
            s = (pts - pts.mean(0)) @ axis * rng.choice([-1, 1])
            flags = s > np.quantile(s, 0.95)
        if order == "scale_first":
            pts = pts * 0.35 + [0, 0, 0.5]  # keep the ×2.5 footprint inside the raster
        cloud = ObjectCloud(pts, rng.integers(0, 255, (len(pts), 3), dtype=np.uint8), flags)
        a, b = align_object(cloud, params), ref.align_object(cloud, params)
        assert same(a.points, b.points) and same(a.flat, b.flat)
        assert (a.need_to_flip, a.flip_counts) == (b.need_to_flip, b.flip_counts)
        rows = append_markers(pts)
        assert same(normalize_view(rows, params), ref.normalize_view(rows, params))
    long_box = np.c_[np.linspace(0, 1.2, 400), rng.normal(0, 0.02, 400), rng.normal(1, 0.02, 400)]
    cloud = ObjectCloud(long_box, np.zeros((400, 3), np.uint8), np.zeros(400, bool))
    for f in (align_object, ref.align_object):
        with pytest.raises(RasterOverflow):
            f(cloud, params)


def test_tilt_products_keep_layout(rng):
    pts = _clouds(rng, 1)[0]
    a = align_object(ObjectCloud(pts, np.zeros((len(pts), 3), np.uint8), np.zeros(len(pts), bool)))
    assert a.points.flags.c_contiguous and a.flat.flags.c_contiguous and not a.points.flags.writeable
    again = translate_to_origin(rotate_about_centroid(a.flat, rot_y(-math.pi / 4)))[:-2]
    np.testing.assert_allclose(again, a.points, atol=1e-12)
