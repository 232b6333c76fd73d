"""View normalisation (§3.2), need-to-flip (§6.3 step 11), object unity and the Open3D conventions (§0.2)."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings, strategies as st

from thor2exp.descriptors import DescriptorParams, compute_descriptors
from thor2exp.errors import DegenerateGeometry, RasterOverflow, TooFewPoints
from thor2exp.geometry import (
    ObjectCloud,
    ViewParams,
    align_object,
    append_markers,
    digitize_uniform,
    footprint_angle,
    need_to_flip,
    normalize_view,
    obb_axes,
    orient_cam_bottom,
    rot_x,
    rot_y,
    rot_z,
    rotate_about_centroid,
    translate_to_origin,
)
from thor2exp.testing.geometry import box_surface, random_rotation



def _posed_box(rng, extent, step=0.006, distance=1.0):
    """Box surface (metres) at a random rotation, centred ~distance in front of the camera; also box coords."""
    local = box_surface(extent, step) - np.asarray(extent) / 2.0
    R = random_rotation(rng)
    centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), distance])
    return local @ R.T + centre, local + np.asarray(extent) / 2.0


def test_rotations_match_open3d(rng):
    for t in rng.uniform(-3, 3, 4):
        np.testing.assert_allclose(rot_x(t), o3d.geometry.get_rotation_matrix_from_xyz([t, 0, 0]), atol=1e-15)
        np.testing.assert_allclose(rot_y(t), o3d.geometry.get_rotation_matrix_from_xyz([0, t, 0]), atol=1e-15)
        np.testing.assert_allclose(rot_z(t), o3d.geometry.get_rotation_matrix_from_xyz([0, 0, t]), atol=1e-15)
    pts = rng.normal(size=(50, 3)) + 3.0
    R = random_rotation(rng)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.rotate(R)  # no centre: about the mean of ALL points (spec §0.2)
    np.testing.assert_allclose(rotate_about_centroid(pts, R), np.asarray(pc.points), atol=1e-12)


def test_translate_and_orient_cam_bottom():
    rows = append_markers(np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 5.0], [1.5, 3.0, 4.0], [1.2, 2.5, 3.5]]))
    t = translate_to_origin(rows)
    np.testing.assert_allclose(t[:-2].min(axis=0), 0.0)
    np.testing.assert_allclose(t[-1], -np.array([1.0, 2.0, 3.0]))  # markers move with the cloud
    # cam2.z = -3 < min z = 0: camera below, nothing to do; move it above and it flips
    assert np.array_equal(orient_cam_bottom(t), t)
    up = t.copy()
    up[-1, 2] = 5.0
    flipped = orient_cam_bottom(up)
    assert flipped[-1, 2] - flipped[:-2, 2].min() <= 0


def test_obb_fixed_matches_open3d_axes(rng):
    pts = rng.normal(size=(400, 3)) * [3.0, 2.0, 1.0] @ random_rotation(rng).T + 5.0
    mine = obb_axes(pts, "fixed")
    ref = obb_axes(pts, "open3d")
    assert math.isclose(np.linalg.det(mine), 1.0, abs_tol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(mine * ref, axis=0)), 1.0, atol=1e-9)  # same axes up to sign
    # deterministic and order-independent signs
    np.testing.assert_allclose(obb_axes(pts[rng.permutation(len(pts))], "fixed"), mine, atol=1e-12)
    with pytest.raises(TooFewPoints):
        obb_axes(pts[:3])
    plate = np.c_[rng.uniform(size=(50, 2)), np.zeros(50)]
    with pytest.raises(DegenerateGeometry):
        obb_axes(plate, "open3d")          # Open3D's OBB fails on coplanar points (compat mode keeps that)
    assert abs(obb_axes(plate)[2, 2]) == pytest.approx(1.0)   # fixed mode: 2-D hull, the normal becomes z
    stick = np.outer(rng.uniform(size=50), [0.3, 0.2, 0.1])
    with pytest.raises(DegenerateGeometry):
        obb_axes(stick)


@pytest.mark.parametrize("angle", [0.0, 17.0, 45.0, 79.7, 100.3, 135.0, 170.0])
def test_footprint_angle_aligns_long_side_with_u(angle):
    # A filled 0.5 x 0.15 rectangle rotated by `angle`: rotating by the returned theta makes it long in u.
    g = np.arange(0, 0.5, 0.004)
    h = np.arange(0, 0.15, 0.004)
    u, v = np.meshgrid(g, h)
    pts = np.c_[u.ravel(), v.ravel()]
    a = math.radians(angle)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    p = pts @ rot.T
    theta = math.radians(footprint_angle(p[:, 0], p[:, 1]))
    back = p @ np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]).T
    ext = back.max(axis=0) - back.min(axis=0)
    assert ext[0] > 0.49 and ext[1] < 0.17, (angle, ext)


def _visible_faces(rng, extent, distance=1.0, jitter=0.001):
    """Only the camera-facing faces of a posed box, jittered: the hull-PCA axes are then NOT the box axes."""
    ext = np.asarray(extent)
    local = box_surface(extent, 0.004) - ext / 2.0
    R = random_rotation(rng)
    centre = np.array([0.0, 0.0, distance])
    world = local @ R.T + centre
    visible = np.zeros(len(local), bool)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            on = np.isclose(local[:, axis], sign * ext[axis] / 2.0)
            normal = sign * R[:, axis]
            visible |= on & ((world - 0.0) @ normal < 0)  # faces whose outward normal points at the camera
    return world[visible] + rng.normal(0, jitter, (int(visible.sum()), 3))


@pytest.mark.parametrize("order", ["code", "scale_first"])
def test_vn_visible_faces_random_poses_sorted_extents(rng, order):
    params = ViewParams(order=order)
    for extent in ((0.30, 0.15, 0.06), (0.24, 0.12, 0.04)):
        for _ in range(3):
            pts = _visible_faces(rng, extent)
            rows = append_markers(pts) * (2.5 if order == "scale_first" else 1.0)
            ext = np.ptp(normalize_view(rows, params)[:-2], axis=0) / (2.5 if order == "scale_first" else 1.0)
            assert ext[0] >= ext[1] >= ext[2], ext
            # VN never corrects a residual tilt about y (its raster steps turn about z and x only), so a partial
            # view's thin extent can grow by a few centimetres; the long extent stays close.
            assert abs(ext[0] - extent[0]) < 0.02 and ext[2] < extent[2] + 0.035, ext


@pytest.mark.parametrize("order,obb", [("code", "fixed"), ("scale_first", "fixed"), ("code", "open3d")])
def test_vn_boxes_random_poses_sorted_extents(rng, order, obb):
    params = ViewParams(order=order, obb=obb)
    for extent in ((0.30, 0.17, 0.07), (0.22, 0.12, 0.05), (0.15, 0.10, 0.04)):
        for _ in range(2):
            pts, _ = _posed_box(rng, extent)
            rows = append_markers(pts)
            if order == "scale_first":
                rows = rows * 2.5
            out = normalize_view(rows, params)
            ext = np.ptp(out[:-2], axis=0) / (2.5 if order == "scale_first" else 1.0)
            assert ext[0] >= ext[1] >= ext[2], ext
            np.testing.assert_allclose(ext, extent, atol=0.006)  # raster angle quantisation


def test_raster_overflow(rng):
    long_box, _ = _posed_box(rng, (0.95, 0.1, 0.05))
    cloud = ObjectCloud(long_box, np.zeros((len(long_box), 3), np.uint8), np.zeros(len(long_box), bool))
    with pytest.raises(RasterOverflow):
        align_object(cloud)
    mid, _ = _posed_box(rng, (0.45, 0.1, 0.05))
    cloud = ObjectCloud(mid, np.zeros((len(mid), 3), np.uint8), np.zeros(len(mid), bool))
    align_object(cloud)  # 0.45 m fits the 1 m metric raster ...
    with pytest.raises(RasterOverflow):
        align_object(cloud, ViewParams(order="scale_first"))  # ... but not the 0.4 m-equivalent scaled one


def test_need_to_flip_bar():
    x = np.arange(0, 0.6, 0.005)
    bar = np.c_[x, np.zeros_like(x), np.zeros_like(x)] + [3.0, 1.0, 2.0]  # any offset: x is re-zeroed
    low = x <= 0.004
    high = x >= x.max() - 0.004
    assert need_to_flip(bar, low) == (True, int(low.sum()), 0)
    assert need_to_flip(bar, high)[0] is False
    assert need_to_flip(bar, low | high)[0] is False  # equal counts: strict '>'
    assert need_to_flip(bar, np.zeros_like(low))[0] is False
    # the low window is x in [0, 0.01] (first two bins of the 0.01 ceiling grid)
    just_out = np.isclose(x, 0.015)
    assert need_to_flip(bar, just_out)[1] == 0


def _unity_pair(rng, cut_low_end):
    """An unoccluded box view and the same view with one end cut away (boundary points at the cut)."""
    extent = (0.32, 0.10, 0.06)
    pts, local = _posed_box(rng, extent, step=0.004, distance=0.9)
    colors = np.zeros((len(pts), 3), np.uint8)
    full = ObjectCloud(pts, colors, np.zeros(len(pts), bool))
    a = align_object(full)
    # which end of the box (local u = 0 or u = 0.32) ends at low x in the unoccluded result?
    s = np.sign(np.corrcoef(a.points[:, 0], local[:, 0])[0, 1])
    u = local[:, 0] if s > 0 else extent[0] - local[:, 0]  # u grows with the final x
    if cut_low_end:
        keep = u >= 0.10
        flag = keep & (u < 0.10 + 0.004)
    else:
        keep = u <= 0.22
        flag = keep & (u > 0.22 - 0.004)
    cut = ObjectCloud(pts[keep], colors[keep], flag[keep])
    return a, align_object(cut), full


def _first_slices(aligned, n):
    d = compute_descriptors(aligned.points, None, None, DescriptorParams(), test_time=True)
    return d.images[:n]


def test_object_unity_cut_at_high_end(rng):
    a, b, _ = _unity_pair(rng, cut_low_end=False)
    assert not a.need_to_flip and not b.need_to_flip
    bx = b.points[:, 0]
    assert bx[b.boundary].mean() > bx.mean()  # the cut ends at high x
    np.testing.assert_allclose(_first_slices(a, 2), _first_slices(b, 2), atol=1e-9)


def test_object_unity_cut_at_low_end_is_flipped(rng):
    a, c, full = _unity_pair(rng, cut_low_end=True)
    assert c.need_to_flip and c.flip_counts[0] > c.flip_counts[1]
    cx = c.points[:, 0]
    assert cx[c.boundary].mean() > cx.mean()  # Rz(pi) moved the occluded end to high x
    # The reference: the unoccluded view with the same Rz(pi) flip forced after VN and scaling.
    p = ViewParams()
    rows = normalize_view(append_markers(full.points), p) * p.scale
    rows = orient_cam_bottom(translate_to_origin(rotate_about_centroid(rows, rot_z(math.pi))))
    ref = translate_to_origin(rotate_about_centroid(rows, rot_y(p.tilt)))[:-2]
    d_ref = compute_descriptors(ref, None, None, DescriptorParams(), test_time=True).images[:2]
    np.testing.assert_allclose(_first_slices(c, 2), d_ref, atol=1e-9)


def test_align_object_outputs(rng):
    pts, _ = _posed_box(rng, (0.2, 0.1, 0.05))
    cloud = ObjectCloud(pts, np.zeros((len(pts), 3), np.uint8), np.zeros(len(pts), bool))
    a = align_object(cloud)
    np.testing.assert_allclose(a.points.min(axis=0), 0.0, atol=1e-15)
    assert a.flat.shape == (len(pts) + 2, 3)
    np.testing.assert_allclose(a.flat[:-2].min(axis=0), 0.0, atol=1e-15)
    # flat -> points is exactly the tilt about the centroid of all rows followed by T
    again = translate_to_origin(rotate_about_centroid(a.flat, rot_y(-math.pi / 4)))[:-2]
    np.testing.assert_allclose(again, a.points, atol=1e-12)
    # the camera ends below the object (orientCamBottom) in the flat frame
    assert a.flat[-1, 2] <= 0.0
    b = align_object(cloud)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.flat, b.flat)


def _vn_steps(rows, params):
    """Spec §3.2 literally: each rotation about the mean of the current rows (Open3D rotate)."""
    rows = rotate_about_centroid(rows, obb_axes(rows[:-2], params.obb).T)
    rows = rotate_about_centroid(rows, rot_z(math.radians(footprint_angle(rows[:-2, 0], rows[:-2, 1], params))))
    rows = rotate_about_centroid(rows, rot_x(math.radians(footprint_angle(rows[:-2, 1], rows[:-2, 2], params))))
    if rows[-1, 2] > 0:
        rows = rotate_about_centroid(rows, rot_x(math.pi))
    return rows


def _align_steps(cloud, params):
    """Spec §6.3 steps 9-14 literally."""
    rows = append_markers(cloud.points)
    rows = _vn_steps(rows, params) * params.scale
    flip = need_to_flip(rows[:-2], cloud.boundary, params.flip_step)[0]
    if flip:
        rows = rotate_about_centroid(rows, rot_z(math.pi))
    rows = orient_cam_bottom(translate_to_origin(rows))
    flat = translate_to_origin(rows)
    final = translate_to_origin(rotate_about_centroid(rows, rot_y(params.tilt)))[:-2]
    return flat, final, flip


@pytest.mark.parametrize("cut", [False, True])
def test_composed_alignment_equals_step_by_step(rng, cut):
    p = ViewParams()
    for _ in range(3):
        pts = _visible_faces(rng, (0.25, 0.12, 0.05))
        flags = np.zeros(len(pts), bool)
        if cut:  # boundary points at one random end of the long axis
            axis = np.linalg.svd(pts - pts.mean(0))[2][0]
            s = (pts - pts.mean(0)) @ axis * rng.choice([-1, 1])
            flags = s > np.quantile(s, 0.97)
        cloud = ObjectCloud(pts, np.zeros((len(pts), 3), np.uint8), flags)
        a = align_object(cloud, p)
        flat, final, flip = _align_steps(cloud, p)
        assert a.need_to_flip == flip
        np.testing.assert_allclose(a.flat, flat, atol=1e-12)
        np.testing.assert_allclose(a.points, final, atol=1e-12)
        np.testing.assert_allclose(normalize_view(append_markers(pts), p), _vn_steps(append_markers(pts), p),
                                   atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.booleans(), st.sampled_from(["linspace", "arange"]))
def test_digitize_uniform_equals_numpy(seed, right, kind):
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-2, 2)
    if kind == "linspace":
        grid = np.linspace(lo - 0.1, lo + 0.9, 224)
    else:
        grid = np.arange(0, rng.uniform(0.01, 1.5) + 0.015, 0.01)
    x = np.concatenate([rng.uniform(grid[0] - 0.2, grid[-1] + 0.2, 500), grid, np.nextafter(grid, np.inf),
                        np.nextafter(grid, -np.inf), np.round(rng.uniform(0, 1, 200), 2)])
    np.testing.assert_array_equal(digitize_uniform(x, grid, right), np.digitize(x, grid, right=right))


def test_col_min_max_bit_identical(rng):
    from thor2exp.geometry.reductions import col_max, col_min

    for a in (rng.normal(size=(1, 3)), rng.normal(size=(500, 3)), rng.integers(-9, 9, (77, 3)),
              np.asfortranarray(rng.normal(size=(40, 2))), rng.normal(size=(30, 5))[::2, 1:4]):
        for mine, ref in ((col_min(a), a.min(axis=0)), (col_max(a), a.max(axis=0))):
            assert mine.dtype == ref.dtype and mine.shape == ref.shape and mine.tobytes() == ref.tobytes()
    b = np.array([[1.0, np.nan], [0.0, 2.0]])
    assert np.array_equal(col_min(b), b.min(axis=0), equal_nan=True)


def test_planar_clouds_get_a_2d_hull_obb(rng):
    """A box face seen head-on is exactly planar in metric data: the OBB comes from its 2-D hull, not a skip."""
    from thor2exp.errors import DegenerateGeometry
    from thor2exp.geometry import obb_axes

    xs, ys = np.meshgrid(np.linspace(0, 0.3, 31), np.linspace(0, 0.1, 11))
    flat = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], 1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.linalg.det(q))
    pts = flat @ q.T + rng.normal(size=3)
    r = obb_axes(pts)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(r) - 1) < 1e-12
    aligned = (pts - pts.mean(0)) @ r
    ext = aligned.max(0) - aligned.min(0)
    np.testing.assert_allclose(ext, [0.3, 0.1, 0.0], atol=1e-9)  # long side -> x, short -> y, normal -> z
    line = np.outer(np.linspace(0, 1, 20), [1.0, 2.0, 3.0])
    with pytest.raises(DegenerateGeometry):
        obb_axes(line)
