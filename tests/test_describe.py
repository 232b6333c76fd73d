"""The one-call API: describe_frame / describe_cloud / describe_synthetic_view (spec §2-§6.4)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from thor2exp.camera import Intrinsics
from thor2exp.config import build_params, params_to_dict
from thor2exp.describe import (
    DescribeParams,
    FrameResult,
    ObjectDescriptor,
    canonical_order,
    describe_cloud,
    describe_frame,
    describe_synthetic_view,
)
from thor2exp.descriptors import DescriptorParams, tops2_vector, tops_vector
from thor2exp.testing.descriptors import FakePalette
from thor2exp.errors import (
    ConfigError,
    DegenerateGeometry,
    EmptyMask,
    ExtentOverflow,
    NoValidDepth,
    ObjectSkip,
    RasterOverflow,
    SkipCounter,
    TooFewPoints,
)
from thor2exp.geometry import (
    FrameInputError,
    ObjectCloud,
    SyntheticParams,
    ViewParams,
    synthetic_points,
    voxel_down_sample,
)
from thor2exp.testing.geometry import Box, box_surface, demo_frame, random_rotation, render_scene

REPO = Path(__file__).resolve().parents[1]
U = Intrinsics.uwis()
SMALL = Intrinsics(U.fx / 2, U.fy / 2, U.cx / 2, U.cy / 2, 640, 360)


@pytest.fixture(scope="module")
def small_frame():
    return demo_frame(0, SMALL, noise_m=0.0005)


@pytest.fixture(scope="module")
def small_result(small_frame):
    rgb, depth, labels, _ = small_frame
    return describe_frame(rgb, depth, labels, SMALL)


def test_describe_frame_objects(small_frame, small_result):
    _, _, labels, _ = small_frame
    res = small_result
    assert isinstance(res, FrameResult) and not res.skipped
    assert [d.instance_id for d in res.objects] == sorted(int(k) for k in np.unique(labels) if k > 0)
    for d in res.objects:
        assert isinstance(d, ObjectDescriptor)
        assert d.images.shape == (7, 32, 32) and d.images.dtype == np.float64 and d.embeddings is None
        assert 1 <= d.n_layers
        assert np.all(d.images[min(d.n_layers, 7):] == 1.0)  # ones padding
        assert np.all(d.images >= 0)
        v = d.view
        assert v is not None and v.need_to_flip == d.need_to_flip and v.n_layers == d.n_layers
        assert v.return_code in (0, 11, 12, 21, 22, 31, 32, 4)
        assert v.layers == (min(d.n_layers, 7) if d.need_to_flip else 7)  # THOR: l + 1
        assert v.face_counts is None or sum(v.face_counts) > 0
    assert any(d.need_to_flip for d in res.objects)  # the demo frame has objects occluded at their low-x end


def test_describe_frame_deterministic(small_frame, small_result):
    rgb, depth, labels, _ = small_frame
    again = describe_frame(rgb.copy(), depth.copy(), labels.copy(), SMALL)
    for a, b in zip(small_result.objects, again.objects):
        assert np.array_equal(a.images, b.images)
        np.testing.assert_equal(a.view.to_dict(), b.view.to_dict())  # NaN-aware (compat flows may be NaN)
        assert a.n_layers == b.n_layers and a.need_to_flip == b.need_to_flip


def test_describe_frame_tops2_and_vectors(small_frame):
    rgb, depth, labels, _ = small_frame
    pal = FakePalette.random(5, seed=1)
    res = describe_frame(rgb, depth, labels, SMALL, palette=pal, instance_ids=[1, 2])
    assert [d.instance_id for d in res.objects] == [1, 2]
    for d in res.objects:
        assert d.embeddings.shape == (7, 5, 31)
        n = min(d.n_layers, 7)
        assert np.all(d.embeddings[n:] == 0.0) and np.any(d.embeddings[:n] != 0.0)
        assert d.tops().shape == (7168,)
        np.testing.assert_array_equal(d.tops(3), tops_vector(d.images[:n], 3))
        np.testing.assert_array_equal(d.tops2(), tops2_vector(d.images[:n], d.embeddings[:n], 7))
        assert d.tops2(2).shape == (2 * (1024 + 5 * 31),)


def _cloud_from_frame(frame, k):
    from thor2exp.geometry import object_cloud

    rgb, depth, labels, _ = frame
    return object_cloud(rgb, depth, labels, k, SMALL)


def test_describe_cloud_point_order_invariant(small_frame, rng):
    cloud = _cloud_from_frame(small_frame, 4)
    assert cloud.boundary.any()
    perm = rng.permutation(len(cloud))
    shuffled = ObjectCloud(cloud.points[perm], cloud.colors[perm], cloud.boundary[perm], cloud.instance_id)
    pal = FakePalette.random(4, seed=2)
    a = describe_cloud(cloud, palette=pal)
    b = describe_cloud(shuffled, palette=pal)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.embeddings, b.embeddings)
    np.testing.assert_equal(a.view.to_dict(), b.view.to_dict())
    assert a.need_to_flip == b.need_to_flip
    assert np.array_equal(canonical_order(shuffled).points, canonical_order(cloud).points)


def _cloud(points):
    n = len(points)
    return ObjectCloud(points, np.full((n, 3), 128, np.uint8), np.zeros(n, bool))


def _posed(rng, extent, distance=1.0):
    local = box_surface(extent, 0.005) - np.asarray(extent) / 2.0
    return local @ random_rotation(rng).T + [0.0, 0.0, distance]


def test_describe_cloud_failures(rng):
    with pytest.raises(RasterOverflow):
        describe_cloud(_cloud(_posed(rng, (0.95, 0.1, 0.05))))
    with pytest.raises(ExtentOverflow):
        describe_cloud(_cloud(_posed(rng, (0.5, 0.1, 0.05))))  # 1.25 scaled units: longer than the 0.75 columns
    plate = np.c_[rng.uniform(-0.1, 0.1, (300, 2)), np.full(300, 1.0)]
    assert describe_cloud(_cloud(plate)).n_layers >= 1  # planar: the OBB comes from the 2-D hull
    stick = np.c_[np.linspace(-0.1, 0.1, 300), np.zeros(300), np.full(300, 1.0)]
    with pytest.raises(DegenerateGeometry):
        describe_cloud(_cloud(stick))
    with pytest.raises(TooFewPoints):
        describe_cloud(_cloud(plate[:3]))
    with pytest.raises(FrameInputError):
        describe_cloud(plate)


def test_describe_frame_collects_typed_skips():
    # Five instances at 2 m in a 640 x 360 frame: a 1 m bar (raster overflow), a 0.5 m bar (extent overflow),
    # a fine box, a box whose depth is all NaN, a speck too small for the outlier filter; and an absent id.
    objs = [
        Box((-0.55, -0.3, 2.0), np.eye(3), (0.5, 0.05, 0.05), np.full((6, 3), 200, np.uint8)),
        Box((0.4, -0.3, 2.0), np.eye(3), (0.25, 0.05, 0.05), np.full((6, 3), 150, np.uint8)),
        Box((0.0, 0.25, 1.2), random_rotation(np.random.default_rng(0)), (0.09, 0.06, 0.04),
            np.arange(18, dtype=np.uint8).reshape(6, 3) * 13),
        Box((-0.6, 0.3, 2.0), np.eye(3), (0.1, 0.1, 0.1), np.full((6, 3), 90, np.uint8)),
        Box((0.7, 0.35, 2.0), np.eye(3), (0.01, 0.01, 0.01), np.full((6, 3), 30, np.uint8)),
    ]
    rgb, depth, labels = render_scene(objs, SMALL)
    depth[labels == 4] = np.nan
    res = describe_frame(rgb, depth, labels, SMALL, instance_ids=[1, 2, 3, 4, 5, 9])
    reasons = {k: s.reason for k, s in res.skipped}
    assert reasons == {1: "raster_overflow", 2: "extent_overflow", 4: "no_valid_depth", 5: "too_few_points",
                       9: "empty_mask"}
    assert [d.instance_id for d in res.objects] == [3]
    assert all(isinstance(s, ObjectSkip) for _, s in res.skipped)
    counter = SkipCounter()
    for _, s in res.skipped:
        counter.add(s)
    assert counter.total == 5
    assert isinstance(dict(res.skipped)[9], EmptyMask) and isinstance(dict(res.skipped)[4], NoValidDepth)


def test_describe_frame_validation(small_frame):
    rgb, depth, labels, _ = small_frame
    with pytest.raises(FrameInputError):
        describe_frame(rgb, depth, labels, U)  # intrinsics of another image size
    with pytest.raises(FrameInputError):
        describe_frame(rgb, depth, labels, SMALL, instance_ids=[0])
    with pytest.raises(FrameInputError):
        describe_frame(rgb[..., :2], depth, labels, SMALL)


def _synthetic_view(seed=0):
    K = Intrinsics.from_hfov(800, 600, 40.0)
    rng = np.random.default_rng(seed)
    box = Box((0.0, 0.0, 1.5), random_rotation(rng), (0.09, 0.05, 0.03), rng.integers(0, 256, (6, 3)).astype(np.uint8))
    rgb, depth, _ = render_scene([box], K)
    return rgb, depth, K


def test_describe_synthetic_view():
    rgb, depth, K = _synthetic_view()
    pal = FakePalette.random(3, seed=0)
    out = describe_synthetic_view(rgb, depth, K, DescribeParams(), palette=pal)
    assert [d.augmentation for d in out] == [0, 1, 2, 3]
    for d in out:
        assert d.images.shape == (7, 32, 32) and d.embeddings.shape == (7, 3, 31)
        assert d.view is None and d.need_to_flip is False and d.instance_id == 0 and d.n_layers >= 1
    # flipX mirrors the object along x: after the tilt it is sliced differently
    assert not np.array_equal(out[0].images, out[1].images)
    again = describe_synthetic_view(rgb, depth, K, DescribeParams(), palette=pal)
    assert all(np.array_equal(a.images, b.images) and np.array_equal(a.embeddings, b.embeddings)
               for a, b in zip(out, again))
    only = describe_synthetic_view(rgb, depth, K, build_params(DescribeParams, {"synthetic": {"augmentations": [2]}}))
    assert [d.augmentation for d in only] == [2] and np.array_equal(only[0].images, out[2].images)
    compat_p = build_params(DescribeParams, {"synthetic": {"translate_compat": True}})
    compat = describe_synthetic_view(rgb, depth, K, compat_p)
    assert len(compat) == 4
    with pytest.raises(NoValidDepth):
        describe_synthetic_view(rgb, np.zeros_like(depth), K)


def test_synthetic_points_metric_and_authors():
    rgb, depth, K = _synthetic_view(1)
    pts, cols = synthetic_points(rgb, depth, K, SyntheticParams(), 2.5)
    assert pts.dtype == np.float64 and cols.dtype == np.uint8 and len(pts) == len(cols) > 100
    assert abs(np.median(pts[:, 2]) / 2.5 - 1.5) < 0.12  # metric depth, scaled by 2.5
    # = metric back-projection of the depth > 0 pixels, x2.5, voxel 0.01 scaled units (spec §2.3, §3.1)
    rr, cc = np.nonzero(depth > 0)
    raw = K.backproject(rr, cc, depth[rr, cc]) * 2.5
    np.testing.assert_array_equal(pts, voxel_down_sample(raw, 0.01)[0])
    assert len(pts) < len(raw)
    # authors mode, spec §2.1: ray slopes (not multiplied by depth) and the raw depth-buffer value
    buf = np.ones((600, 800))
    buf[300, 400], buf[310, 390], buf[0, 0], buf[599, 799] = 0.2, 0.4, 0.6, 0.8
    a, _ = synthetic_points(np.zeros((600, 800, 3), np.uint8), buf, None,
                            SyntheticParams(backprojection="authors", voxel_size=1e-6), 1.0)
    expect = np.array([[300 / 1099, -400 / 1099, 0.6], [0.0, 0.0, 0.2], [-10 / 1099, -10 / 1099, 0.4],
                       [-299 / 1099, 399 / 1099, 0.8]])
    np.testing.assert_allclose(a[np.lexsort(a.T[::-1])], expect[np.lexsort(expect.T[::-1])], atol=1e-12)


def test_describe_synthetic_view_authors_renders():
    rgb, depth, K = _synthetic_view(2)
    # Panda3D's depth buffer for near 1, far 2.5: d = (5/3)(1 - 1/Z), background 1.0 (spec §1.4)
    buf = np.where(depth > 0, (5.0 / 3.0) * (1.0 - 1.0 / np.where(depth > 0, depth, 1.0)), 1.0)
    p = build_params(DescribeParams, {"synthetic": {"backprojection": "authors"}})
    assert p.synthetic.apply_rz
    out = describe_synthetic_view(rgb, buf, None, p)
    assert len(out) == 4 and all(d.n_layers >= 1 for d in out)


def test_config_group_is_the_reference():
    cfg = yaml.safe_load((REPO / "conf" / "descriptor" / "default.yaml").read_text())
    params = build_params(DescribeParams, cfg, "descriptor")
    assert params == DescribeParams()
    assert params_to_dict(params) == params_to_dict(DescribeParams())
    assert math.isclose(params.view.tilt, -math.pi / 4)
    assert params.cloud.outlier_nb_points == 220 and params.view.scale == 2.5 and params.max_layers == 7
    with pytest.raises(ConfigError, match="voxel_size"):
        build_params(DescribeParams, {"cloud": {"voxel_size": 0.003}})
    with pytest.raises(ConfigError):
        build_params(DescribeParams, {"descriptors": {"max_layers": None}})
    with pytest.raises(ConfigError):
        build_params(DescribeParams, {"view": {"order": "paper"}})
    p = build_params(DescribeParams, {"view": {"order": "scale_first"}, "cloud": {"boundary_compat": True}})
    assert p.view == ViewParams(order="scale_first") and p.cloud.boundary_compat


def test_config_group_composes_with_hydra():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base=None):
        cfg = compose(config_name=None, overrides=["+descriptor=default", "descriptor.view.obb=open3d"])
    params = build_params(DescribeParams, cfg.descriptor, "descriptor")
    assert params.view.obb == "open3d" and params.descriptors == DescriptorParams()


def test_compute_facts_off(small_frame):
    rgb, depth, labels, _ = small_frame
    res = describe_frame(rgb, depth, labels, SMALL, build_params(DescribeParams, {"compute_facts": False}),
                         instance_ids=[2])
    assert res.objects[0].view is None


@pytest.mark.slow
def test_describe_with_the_real_small_colour_network(small_frame, tmp_path):
    from thor2exp.testing.color import small_network

    net = small_network(tmp_path)
    rgb, depth, labels, _ = small_frame
    res = describe_frame(rgb, depth, labels, SMALL, palette=net)
    assert res.objects and not res.skipped
    for d in res.objects:
        assert d.embeddings.shape == (7, net.n_regions, 31)
        assert np.all(d.embeddings[min(d.n_layers, 7):] == 0) and np.isfinite(d.embeddings).all()
    views = describe_synthetic_view(*_synthetic_view(3), palette=net)
    assert all(v.embeddings.shape == (7, net.n_regions, 31) for v in views)


def test_occlusion_flip_switch(small_frame, small_result):
    """view.occlusion_flip=false (the no_object_unity ablation): the need-to-flip test still runs and is reported
    (the layer rule reads it), but the cloud is never turned by Rz(pi), so an occluded object's descriptors are
    those of the same cloud without occlusion flags; an unflipped object's descriptors do not change."""
    from dataclasses import replace

    from thor2exp.hashing import canonical_json, stable_hash

    off = DescribeParams(view=ViewParams(occlusion_flip=False))
    pal = FakePalette.random(4, seed=2)
    flipped = [d.instance_id for d in small_result.objects if d.need_to_flip]
    kept = [d.instance_id for d in small_result.objects if not d.need_to_flip]
    assert flipped and kept
    for k in (flipped[0], kept[0]):
        cloud = _cloud_from_frame(small_frame, k)
        on_d, off_d = describe_cloud(cloud, palette=pal), describe_cloud(cloud, off, palette=pal)
        plain = describe_cloud(replace(cloud, boundary=np.zeros_like(cloud.boundary)), palette=pal)
        assert not plain.need_to_flip and off_d.need_to_flip == on_d.need_to_flip
        # the layer rule still reads the test (its half of the ablation is eval.layer_source=max)
        assert off_d.view.layers == (min(off_d.n_layers, 7) if off_d.need_to_flip else 7)
        assert np.array_equal(off_d.images, plain.images) and np.array_equal(off_d.embeddings, plain.embeddings)
        assert np.array_equal(on_d.images, plain.images) == (k in kept)
    with pytest.raises(ConfigError, match="occlusion_flip"):
        ViewParams(occlusion_flip="no")
    # the default leaves every existing cache key as it was; the switch gives new keys
    assert "occlusion_flip" not in canonical_json(DescribeParams())
    assert stable_hash(off) != stable_hash(DescribeParams())
