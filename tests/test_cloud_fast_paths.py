"""Exact fast paths of the cloud stage: object_cloud's column back-projection and colour gathers, instance_boxes'
per-id scan and canonical_order's integer sort equal the plain NumPy / SciPy forms bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import ndimage

from thor2exp.camera import Intrinsics
from thor2exp.describe import DescribeParams, _stable_argsort, canonical_order
from thor2exp.geometry import (
    CloudParams,
    ObjectCloud,
    boundary_pixels,
    filter_object_points,
    instance_boxes,
    largest_contour,
    object_cloud,
)
from thor2exp.testing.geometry import demo_frame


def _row_major_cloud(rgb, depth, labels, k, K, params):
    """object_cloud as the plain pipeline: row-major pixel list, Intrinsics.backproject, flags per point."""
    mask = labels == k
    contour = largest_contour(mask)
    flags = boundary_pixels(labels, depth, k, contour, params.boundary_compat)
    valid = mask & (depth >= params.depth_min_m) & (depth <= params.depth_max_m)
    rr, cc = np.nonzero(valid)
    points = K.backproject(rr, cc, depth[rr, cc].astype(np.float64))
    bmask = np.zeros(labels.shape, dtype=bool)
    bmask[contour[flags, 0], contour[flags, 1]] = True
    return filter_object_points(points, rgb[rr, cc], bmask[rr, cc], params, k)


def _same(a: ObjectCloud, b: ObjectCloud) -> bool:
    return (a.points.tobytes() == b.points.tobytes() and a.colors.tobytes() == b.colors.tobytes()
            and a.boundary.tobytes() == b.boundary.tobytes() and a.instance_id == b.instance_id)


@pytest.mark.parametrize("seed, mm, variant", [(0, False, "plain"), (1, True, "plain"), (2, True, "float32"),
                                               (3, False, "strided_rgb"), (4, True, "no_filter")])
def test_object_cloud_equals_row_major_pipeline(seed, mm, variant):
    K = Intrinsics.uwis()
    rgb, depth, labels, _ = demo_frame(seed, K, noise_m=0.0005)
    if mm:
        depth = np.round(depth * 1000) / 1000
        depth[::37, ::41] = np.nan
    if variant == "float32":
        depth = depth.astype(np.float32)
    if variant == "strided_rgb":  # not packed (3, 1) pixels: the plain fancy-index colour gather
        rgb = np.ascontiguousarray(rgb[..., ::-1])[..., ::-1]
        assert rgb.strides[2] == -1
    params = CloudParams(filter_outliers=variant != "no_filter")
    boxes = instance_boxes(labels)
    for k in boxes:
        got = object_cloud(rgb, depth, labels, k, K, params, box=boxes[k], validate=False)
        assert _same(got, _row_major_cloud(rgb, depth, labels, k, K, params)), k


def _boxes_find_objects(labels):
    out = {}
    for i, s in enumerate(ndimage.find_objects(labels)):
        if s is not None:
            out[i + 1] = (s[0].start, s[0].stop, s[1].start, s[1].stop)
    return out


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(["uint8", "uint16", "int32", "int64"]), st.integers(0, 24),
       st.integers(1, 40), st.integers(1, 40))
def test_instance_boxes_equal_find_objects(seed, dtype, top, h, w):
    rng = np.random.default_rng(seed)
    labels = np.zeros((h, w), dtype=dtype)
    for _ in range(int(rng.integers(0, 8))):  # rectangles and single pixels, some at the borders, some ids missing
        r0, c0 = rng.integers(0, h), rng.integers(0, w)
        labels[r0:r0 + rng.integers(1, 6), c0:c0 + rng.integers(1, 6)] = rng.integers(0, top + 1)
    if dtype.startswith("int") and rng.random() < 0.5:
        labels[rng.random((h, w)) < 0.05] = -3  # negative ids are ignored
    got = instance_boxes(labels)
    ref = {} if labels.max() <= 0 else _boxes_find_objects(labels)
    assert got == ref and list(got) == list(ref)
    assert all(type(v) is int for b in got.values() for v in b) and all(type(k) is int for k in got)


def test_instance_boxes_demo_frame_and_fallback():
    K = Intrinsics.uwis()
    _, _, labels, _ = demo_frame(0, K)
    assert instance_boxes(labels) == _boxes_find_objects(labels)
    big = labels.astype(np.uint16) * 7  # ids up to 42: the find_objects path
    assert instance_boxes(big) == _boxes_find_objects(big)
    assert instance_boxes(np.zeros((4, 5), np.uint8)) == {} and instance_boxes(np.zeros((0, 0), np.uint8)) == {}


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2 ** 31), st.integers(0, 120), st.sampled_from(["normal", "few", "zeros", "ulp", "huge",
                                                                      "const", "nan"]))
def test_stable_argsort_equals_numpy(seed, n, kind):
    rng = np.random.default_rng(seed)
    x = {"normal": lambda: rng.normal(size=n),
         "few": lambda: rng.integers(-3, 3, n) * 0.5,
         "zeros": lambda: np.where(rng.random(n) < 0.5, 0.0, -0.0) + (rng.random(n) < 0.2),
         "ulp": lambda: 1.0 + rng.integers(0, 5, n) * np.spacing(1.0),  # distinct x sharing coarse keys
         "huge": lambda: rng.normal(size=n) * 1e307,  # span overflows
         "const": lambda: np.full(n, 3.0),
         "nan": lambda: np.where(rng.random(n) < 0.1, np.nan, rng.normal(size=n))}[kind]()
    x = np.asarray(x, dtype=np.float64)
    assert np.array_equal(_stable_argsort(x), np.argsort(x, kind="stable"))
    assert np.array_equal(_stable_argsort(x[::-1]), np.argsort(x[::-1], kind="stable"))  # strided input


def _canonical_reference(cloud):
    """The previous canonical_order: stable argsort by x, runs of equal x lexsorted, full 7-key sort on
    duplicate points."""
    p, c, b = cloud.points, cloud.colors, cloud.boundary
    order = np.argsort(p[:, 0], kind="stable")
    xs = p[order, 0]
    tie = xs[1:] == xs[:-1]
    if len(order) > 1 and tie.any():
        pos = np.flatnonzero(np.concatenate(([False], tie)) | np.concatenate((tie, [False])))
        sub = order[pos]
        sub = sub[np.lexsort((p[sub, 2], p[sub, 1], p[sub, 0]))]
        order[pos] = sub
        ps = p[sub]
        if (ps[1:] == ps[:-1]).all(axis=1).any():
            order = np.lexsort((c[:, 2], c[:, 1], c[:, 0], b, p[:, 2], p[:, 1], p[:, 0]))
    return p[order], c[order], b[order]


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2 ** 31), st.integers(1, 70), st.integers(0, 5))
def test_canonical_order_equals_reference(seed, n, kind):
    rng = np.random.default_rng(seed)
    p = rng.integers(0, 3, (n, 3)) * 0.5  # pairs, long runs and duplicates of equal coordinates
    if kind == 1:
        p = rng.normal(size=(n, 3))
    elif kind == 2:  # signed zeros compare equal
        p = np.where(rng.random((n, 3)) < 0.5, 0.0, -0.0) + rng.integers(0, 2, (n, 3))
    elif kind == 3:  # x one ulp apart
        p[:, 0] = 1.0 + rng.integers(0, 3, n) * np.spacing(1.0)
    elif kind == 4:  # only pairs of equal x
        p = rng.normal(size=(n, 3))
        p[1::2, 0] = p[::2, 0][:len(p[1::2])]
    c = rng.integers(0, 2, (n, 3)).astype(np.uint8)
    b = rng.random(n) < 0.5
    got = canonical_order(ObjectCloud(p, c, b, 3))
    for mine, ref in zip((got.points, got.colors, got.boundary), _canonical_reference(ObjectCloud(p, c, b, 3))):
        assert mine.tobytes() == ref.tobytes()
    assert got.instance_id == 3


def test_canonical_order_demo_clouds_equal_reference():
    K = Intrinsics.uwis()
    for seed, mm in ((0, False), (1, True)):
        rgb, depth, labels, _ = demo_frame(seed, K, noise_m=0.0005)
        if mm:
            depth = np.round(depth * 1000) / 1000
        boxes = instance_boxes(labels)
        for k in boxes:
            cloud = object_cloud(rgb, depth, labels, k, K, DescribeParams().cloud, box=boxes[k])
            got = canonical_order(cloud)
            for mine, ref in zip((got.points, got.colors, got.boundary), _canonical_reference(cloud)):
                assert mine.tobytes() == ref.tobytes()


def test_fast_built_clouds_are_proper_frozen_clouds():
    K = Intrinsics.uwis()
    rgb, depth, labels, _ = demo_frame(0, K, noise_m=0.0005)
    boxes = instance_boxes(labels)
    k = sorted(boxes)[0]
    cloud = object_cloud(rgb, depth, labels, k, K, box=boxes[k])
    for c in (cloud, canonical_order(cloud)):
        assert isinstance(c, ObjectCloud) and c.instance_id == k
        for a, dt in ((c.points, np.float64), (c.colors, np.uint8), (c.boundary, np.bool_)):
            assert a.dtype == dt and a.flags.c_contiguous and a.flags.owndata and not a.flags.writeable
        again = ObjectCloud(c.points, c.colors, c.boundary, c.instance_id)  # passes the checks, no copy
        assert again.points is c.points and again.colors is c.colors and again.boundary is c.boundary


def test_object_cloud_non_finite_points_fail_as_before():
    K = Intrinsics.uwis()
    rgb, depth, labels, _ = demo_frame(0, K)
    bad = Intrinsics(K.fx, K.fy, float("inf"), K.cy, K.width, K.height)  # absurd principal point: x = -inf
    k = sorted(instance_boxes(labels))[0]
    with pytest.raises(ValueError, match="NaN or inf"):
        object_cloud(rgb, depth, labels, k, bad, validate=False)
