"""Object clouds from RGB-D frames: occlusion boundary (fixed / compat), depth window, filters, typed skips (§6.2)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings, strategies as st

from thor2exp.camera import Intrinsics
from thor2exp.errors import ConfigError, EmptyMask, NoValidDepth, TooFewPoints
from thor2exp.geometry import (
    CloudParams,
    FrameInputError,
    ObjectCloud,
    largest_contour,
    object_cloud,
    occlusion_boundary_mask,
)

H, W = 12, 16


def _loop_boundary(labels, depth, k, compat):
    """Per-pixel oracle written from spec §6.2 step 2 (THOR's loop, Python negative indexing in compat)."""
    h, w = labels.shape
    raw = np.where(depth > 0, depth, 0.0)
    out = np.zeros(labels.shape, dtype=bool)
    for r, c in largest_contour(labels == k):
        if r == h - 1 or c == w - 1 or (not compat and (r == 0 or c == 0)):
            out[r, c] = True
            continue
        for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if not compat and not (0 <= rr < h and 0 <= cc < w):
                continue
            if labels[rr, cc] > 0 and labels[rr, cc] != k and raw[rr, cc] < raw[r, c]:
                out[r, c] = True
    return out


def _crafted():
    labels = np.zeros((H, W), dtype=np.uint8)
    depth = np.full((H, W), 2.0)
    labels[3:8, 3:8] = 1          # A, depth 1.0
    depth[3:8, 3:8] = 1.0
    labels[3:8, 8:11] = 2         # B right of A, nearer (0.8)
    depth[3:8, 8:11] = 0.8
    labels[0:2, 0:3] = 3          # C at the top-left corner, far (1.5)
    depth[0:2, 0:3] = 1.5
    labels[H - 2:, 0:5] = 4       # D along the bottom border, near (0.5): C's row-0 pixels wrap onto it in compat
    depth[H - 2:, 0:5] = 0.5
    labels[8, 4] = 5              # E: one pixel below A with invalid depth (counts as nearer, as raw uint16 0)
    depth[8, 4] = np.nan
    return labels, depth


@pytest.mark.parametrize("compat", [False, True])
def test_boundary_crafted_two_objects(compat):
    labels, depth = _crafted()
    a = occlusion_boundary_mask(labels, depth, 1, compat=compat)
    # A's right edge touches the nearer B -> flagged; the other edges are not (background / E only at (7, 4)).
    assert a[3:8, 7].all()
    assert a[7, 4]                  # E (invalid depth) below counts as nearer
    assert not a[3, 3:7].any() and not a[3:7, 3].any()
    assert a.sum() == 5 + 1
    b = occlusion_boundary_mask(labels, depth, 2, compat=compat)
    assert not b.any()              # B is in front of A: not occluded
    c = occlusion_boundary_mask(labels, depth, 3, compat=compat)
    d = occlusion_boundary_mask(labels, depth, 4, compat=compat)
    assert d[H - 1, 0:5].all()      # bottom border = cut in both modes
    if compat:
        # THOR: the top row wraps to the bottom row (D, nearer) -> flagged; left/top borders are no cuts.
        assert c[0, 0:3].all() and not c[1, 0]
        assert not d[H - 2, 0]
    else:
        assert c[0, 0:3].all() and c[1, 0]   # top and left borders are cuts
        assert d[H - 2, 0]                    # left border cut
    for k in (1, 2, 3, 4):
        np.testing.assert_array_equal(occlusion_boundary_mask(labels, depth, k, compat=compat),
                                      _loop_boundary(labels, depth, k, compat))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.booleans())
def test_boundary_vectorised_equals_loop(seed, compat):
    rng = np.random.default_rng(seed)
    labels = np.zeros((10, 13), dtype=np.uint16)
    depth = rng.uniform(0.3, 2.0, labels.shape)
    depth[rng.random(labels.shape) < 0.1] = np.nan
    depth[rng.random(labels.shape) < 0.05] = 0.0
    for k in range(1, 5):
        r0, c0 = rng.integers(0, 9), rng.integers(0, 12)
        labels[r0:r0 + rng.integers(1, 6), c0:c0 + rng.integers(1, 7)] = k
    for k in np.unique(labels[labels > 0]):
        np.testing.assert_array_equal(occlusion_boundary_mask(labels, depth, int(k), compat=compat),
                                      _loop_boundary(labels, depth, int(k), compat))


def _plate_frame(depth_value=1.0, size=(120, 160), box=(20, 100, 30, 130)):
    h, w = size
    K = Intrinsics(500.0, 500.0, w / 2.0, h / 2.0, w, h)
    labels = np.zeros(size, dtype=np.uint8)
    r0, r1, c0, c1 = box
    labels[r0:r1, c0:c1] = 7
    depth = np.zeros(size)
    rr, cc = np.mgrid[0:h, 0:w]
    depth[labels == 7] = depth_value + 0.0005 * (rr[labels == 7] - r0)  # a slightly tilted plate
    rgb = np.zeros(size + (3,), dtype=np.uint8)
    rgb[..., 0] = (cc * 2).astype(np.uint8)
    rgb[..., 1] = 100
    rgb[..., 2] = (rr * 2).astype(np.uint8)
    return rgb, depth, labels, K


def test_object_cloud_backprojection_and_order():
    rgb, depth, labels, K = _plate_frame()
    p = CloudParams(filter_outliers=False, voxel_size_m=1e-4)  # ~1 point per voxel: compare with pixels
    cloud = object_cloud(rgb, depth, labels, 7, K, p)
    assert isinstance(cloud, ObjectCloud) and cloud.instance_id == 7
    assert cloud.points.dtype == np.float64 and cloud.colors.dtype == np.uint8 and cloud.boundary.dtype == bool
    assert not cloud.boundary.any()  # no neighbour, not at the border
    rr, cc = np.nonzero(labels == 7)
    z = depth[rr, cc]
    expect = np.c_[(cc - K.cx) * z / K.fx, (rr - K.cy) * z / K.fy, z]
    order = np.lexsort(expect.T[::-1])
    got_order = np.lexsort(cloud.points.T[::-1])
    np.testing.assert_allclose(cloud.points[got_order], expect[order], atol=1e-12)
    np.testing.assert_array_equal(cloud.colors[got_order], rgb[rr, cc][order])
    with pytest.raises(ValueError):
        cloud.points[0, 0] = 1.0  # frozen arrays


def test_object_cloud_border_cut_points_are_last_and_unfiltered():
    rgb, depth, labels, K = _plate_frame(box=(0, 80, 30, 130))  # touches the top border
    cloud = object_cloud(rgb, depth, labels, 7, K, CloudParams())
    nb = int(cloud.boundary.sum())
    assert nb == 100  # the top-row pixels (cols 30..129) are kept raw
    assert cloud.boundary[-nb:].all() and not cloud.boundary[:-nb].any()
    compat = object_cloud(rgb, depth, labels, 7, K, CloudParams(boundary_compat=True))
    assert not compat.boundary.any()  # THOR: the top border is not a cut


def test_depth_window_and_nan():
    rgb, depth, labels, K = _plate_frame()
    depth2 = depth.copy()
    depth2[20:60] = np.nan
    c_all = object_cloud(rgb, depth, labels, 7, K, CloudParams(filter_outliers=False))
    c_half = object_cloud(rgb, depth2, labels, 7, K, CloudParams(filter_outliers=False))
    assert 0 < len(c_half) < len(c_all)
    assert np.nanmax(c_half.points[:, 2]) <= 2.5
    with pytest.raises(NoValidDepth):
        object_cloud(rgb, np.full_like(depth, np.nan), labels, 7, K)
    with pytest.raises(NoValidDepth):
        object_cloud(rgb, depth + 2.0, labels, 7, K)  # 3.0 m > 2.5 m window
    with pytest.raises(NoValidDepth):
        object_cloud(rgb, depth * 0.2, labels, 7, K)  # 0.2 m < 0.26 m
    # The window is inclusive at both ends.
    d = np.where(labels == 7, 2.5, 0.0)
    assert len(object_cloud(rgb, d, labels, 7, K, CloudParams(filter_outliers=False))) > 0


def test_typed_skips():
    rgb, depth, labels, K = _plate_frame()
    with pytest.raises(EmptyMask):
        object_cloud(rgb, depth, labels, 3, K)
    small = np.zeros_like(labels)
    small[50:54, 50:54] = 7  # 16 pixels: nothing survives the 220-neighbour filter
    with pytest.raises(TooFewPoints):
        object_cloud(rgb, depth, small, 7, K)


def test_input_validation():
    rgb, depth, labels, K = _plate_frame()
    with pytest.raises(FrameInputError, match="uint8"):
        object_cloud(rgb.astype(np.float32), depth, labels, 7, K)
    with pytest.raises(FrameInputError, match="millimetre"):
        object_cloud(rgb, (depth * 1000).astype(np.uint16), labels, 7, K)
    with pytest.raises(FrameInputError, match="intrinsics"):
        object_cloud(rgb, depth, labels, 7, Intrinsics(500, 500, 80, 60, 161, 120))
    with pytest.raises(FrameInputError, match="labels"):
        object_cloud(rgb, depth, labels[:, :-1], 7, K)
    with pytest.raises(ConfigError):
        CloudParams(depth_min_m=3.0)
    with pytest.raises(ConfigError):
        CloudParams(outlier_nb_points=0)


def test_cropped_contour_equals_full_image(rng):
    labels = np.zeros((40, 50), dtype=np.uint8)
    labels[0:15, 5:20] = 1
    labels[20:40, 30:50] = 1  # a second, larger component at the bottom-right corner
    labels[25:30, 35:40] = 0  # with a hole
    depth = rng.uniform(0.5, 1.0, labels.shape)
    rgb = np.zeros(labels.shape + (3,), dtype=np.uint8)
    K = Intrinsics(50.0, 50.0, 25.0, 20.0, 50, 40)
    full = occlusion_boundary_mask(labels, depth, 1)
    cloud = object_cloud(rgb, depth, labels, 1, K, CloudParams(filter_outliers=False, voxel_size_m=1e-5,
                                                              min_interior_points=0))
    # boundary points = the flagged contour pixels of the LARGEST component (bottom / right border cuts)
    assert int(cloud.boundary.sum()) == int(full.sum()) > 0
    assert not full[0:15, 5:20].any()  # the smaller component's border pixels are not on the largest contour


def test_canonical_order_run_local_sort_equals_full_lexsort():
    # describe.canonical_order only re-sorts the runs of equal x; it must equal the full (x, y, z) lexsort,
    # and the full 7-key sort when points repeat.
    from thor2exp.describe import canonical_order

    rng = np.random.default_rng(5)
    for t in range(150):
        n = int(rng.integers(1, 60))
        p = rng.integers(0, 4, (n, 3)).astype(float) * 0.5
        if t % 3 == 0:
            p = rng.normal(size=(n, 3))
            p[rng.random(n) < 0.3, 0] = 0.25
        c = rng.integers(0, 3, (n, 3)).astype(np.uint8)
        b = rng.random(n) < 0.5
        o = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))
        if (np.diff(p[o], axis=0) == 0).all(axis=1).any():
            o = np.lexsort((c[:, 2], c[:, 1], c[:, 0], b, p[:, 2], p[:, 1], p[:, 0]))
        r = canonical_order(ObjectCloud(p, c, b, 1))
        assert np.array_equal(r.points, p[o]) and np.array_equal(r.colors, c[o]) and np.array_equal(r.boundary, b[o])


def test_voxel_order_open3d_is_open3ds_own_output_order():
    """cloud.voxel_order=open3d: the down-sampled points in the order of Open3D's own voxel_down_sample +
    remove_radius_outlier on the non-boundary points in pixel order (THOR's cloud, spec §6.2 steps 4-8)."""
    rgb, depth, labels, K = _plate_frame(box=(0, 80, 30, 130))  # the top row is a cut: boundary points
    rr, cc = np.mgrid[0:labels.shape[0], 0:labels.shape[1]]
    depth = np.where(labels == 7, depth + 0.02 * np.sin(cc / 9.0) * np.cos(rr / 11.0), 0.0)  # a curved surface
    a = object_cloud(rgb, depth, labels, 7, K, CloudParams())
    b = object_cloud(rgb, depth, labels, 7, K, CloudParams(voxel_order="open3d"))
    nb = int(b.boundary.sum())
    assert nb == 100 and b.boundary[-nb:].all() and not b.boundary[:-nb].any()
    np.testing.assert_array_equal(a.points[-nb:], b.points[-nb:])  # boundary points: pixel order in both
    black = ~occlusion_boundary_mask(labels, depth, 7) & (labels == 7)
    r, c = np.nonzero(black)  # row-major pixel order
    z = depth[r, c]
    pts = np.c_[((c - K.cx) * z) / K.fx, ((r - K.cy) * z) / K.fy, z]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(0.003)
    ref = np.asarray(pc.remove_radius_outlier(220, 0.05)[0].points)
    assert len(ref) == len(b) - nb > 500
    np.testing.assert_array_equal(b.points[:-nb], ref)
    # the same points and colours as the default cloud, only in another order
    assert not np.array_equal(a.points[:-nb], b.points[:-nb])
    oa, ob = np.lexsort(a.points.T[::-1]), np.lexsort(b.points.T[::-1])
    np.testing.assert_array_equal(a.points[oa], b.points[ob])
    np.testing.assert_array_equal(a.colors[oa], b.colors[ob])
    with pytest.raises(ConfigError, match="voxel_order"):
        CloudParams(voxel_order="hash")
