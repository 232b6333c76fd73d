"""Ray casting (depth, colour, instances, barycentrics, lighting) and the view-sphere library on disk."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from thor2exp.camera import Intrinsics
from thor2exp.errors import ConfigError, DatasetError
from thor2exp.render import (
    Camera,
    Light,
    ObjectSpec,
    Renderer,
    TexturedMesh,
    ViewSphereParams,
    colour_temperature_rgb,
    object_pose,
    render,
    render_view_library,
    sphere_camera,
    view_grid,
    write_textured_obj,
)
from thor2exp.render.procedural import _box_faces, _lathe

K80 = Intrinsics.from_hfov(80, 60, 40.0)


def _solid_tex(rgb=(200, 100, 50)):
    t = np.zeros((2, 2, 3), np.uint8)
    t[:] = rgb
    return t


def _box(size=(0.2, 0.2, 0.2), centre=(0, 0, 0), tex=None) -> TexturedMesh:
    vs, ts, uvs = [], [], []
    off = 0
    for v, t, uv in _box_faces(size, centre):
        vs.append(v)
        ts.append(t + off)
        uvs.append(uv)
        off += 4
    return TexturedMesh(np.concatenate(vs), np.concatenate(ts), np.concatenate(uvs), _solid_tex() if tex is None else tex)


def _sphere(radius=0.1, n=96) -> TexturedMesh:
    th = np.linspace(0, math.pi, n // 2 + 1)
    prof = np.stack([radius * np.sin(th), -radius * np.cos(th)], 1)
    prof[0, 0] = prof[-1, 0] = 0
    v, t, uv = _lathe(prof, n)
    return TexturedMesh(v, t, uv, _solid_tex())


def _ray_box_depth(cam: Camera, lo, hi) -> np.ndarray:
    """Analytic z-depth (0 = miss) of every pixel's ray against an axis-aligned box (slab method)."""
    Kc = cam.intrinsics
    r, c = np.mgrid[0:Kc.height, 0:Kc.width]
    d_cam = np.stack([(c - Kc.cx) / Kc.fx, (r - Kc.cy) / Kc.fy, np.ones_like(c, float)], -1)
    d = d_cam @ cam.rotation  # world directions (rows), z-component in the camera frame is 1
    o = cam.position
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(lo) - o) / d
        t2 = (np.asarray(hi) - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, 0.0)


def test_cube_depth_is_analytic_z_depth():
    cube = _box()
    r = Renderer([(cube, np.eye(4), 1)], nthreads=1)
    # straight on: the front face is at y = -0.1, so every hit has z-depth 1.4 (NOT the ray length)
    res = r.render(sphere_camera(0, 90, 1.5, K80))
    hit = res.depth > 0
    assert hit.sum() > 50
    np.testing.assert_allclose(res.depth[hit], 1.4, atol=2e-6)
    # a generic view against the slab-method ground truth
    for a, b in [(30, 60), (200, 125)]:
        cam = sphere_camera(a, b, 1.5, K80)
        res = r.render(cam)
        ref = _ray_box_depth(cam, (-0.1, -0.1, -0.1), (0.1, 0.1, 0.1))
        both = (res.depth > 0) & (ref > 0)
        np.testing.assert_allclose(res.depth[both], ref[both], atol=1e-5)
        assert np.sum((res.depth > 0) != (ref > 0)) <= 0.02 * max(1, (ref > 0).sum())  # silhouette rays only


def test_roi_window_is_exact():
    # the renderer only casts rays inside the projected bounding box; casting the whole image must agree
    sph = _sphere(0.1, 32)
    r = Renderer([(sph, object_pose((10, 20, 30), 1.3, (0.05, -0.02, 0.03)), 1)])
    for a, b in [(0, 90), (75, 20), (300, 160)]:
        cam = sphere_camera(a, b, 1.5, K80)
        res = r.render(cam)
        full = r.cast(cam, window=(0, K80.height - 1, 0, K80.width - 1))
        ref = np.where(np.isfinite(full["t_hit"]), full["t_hit"], 0).astype(np.float32)
        assert (ref > 0).sum() > 20
        np.testing.assert_array_equal(res.depth, ref)


def test_backprojected_sphere_points_lie_on_the_sphere():
    R = 0.1
    sph = _sphere(R)
    cam = sphere_camera(40, 70, 1.5, K80)
    res = Renderer([(sph, np.eye(4), 1)]).render(cam)
    rows, cols = np.nonzero(res.depth > 0)
    pts_cam = K80.backproject(rows, cols, res.depth[rows, cols])
    pts = pts_cam @ cam.rotation + cam.position  # camera -> world
    dist = np.linalg.norm(pts, axis=1)
    assert len(dist) > 100
    # tessellation sag of a 96-gon is r (1 - cos(pi / 48)) = 2.1e-4 m; a ray-length depth would be off by mm
    assert np.all(np.abs(dist - R) < 3e-4)


def test_texture_colours_arrive_and_v_points_up():
    # a quad facing a camera on -Y; left half red, right half blue; top rows green only on a thin band
    v = np.array([[-0.1, 0, -0.1], [0.1, 0, -0.1], [0.1, 0, 0.1], [-0.1, 0, 0.1]])
    t = np.array([[0, 1, 2], [0, 2, 3]])
    st = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4] = (255, 0, 0)
    tex[:, 4:] = (0, 0, 255)
    tex[0, :] = (0, 255, 0)  # texture row 0 = top of the image = v near 1 = world +Z (image top)
    m = TexturedMesh(v, t, st[t], tex)
    res = render([(m, np.eye(4), 1)], sphere_camera(0, 90, 1.0, Intrinsics.from_hfov(160, 120, 40.0)))
    hit = res.instance == 1
    rr, cc = np.nonzero(hit)
    mid = (rr.min() + rr.max()) // 2
    left = res.rgb[mid, cc.min() + 2: (cc.min() + cc.max()) // 2 - 4]
    right = res.rgb[mid, (cc.min() + cc.max()) // 2 + 4: cc.max() - 2]
    assert np.all(left == (255, 0, 0)) and np.all(right == (0, 0, 255))
    top = res.rgb[rr.min(), cc.min() + 2: cc.max() - 2]
    bottom = res.rgb[rr.max(), cc.min() + 2: cc.max() - 2]
    assert np.all(top[:, 1] > 100) and np.all(bottom[:, 1] == 0)


def test_barycentric_convention_matches_uv_interpolation():
    # gradient texture: R = column, G = row, so the colour reveals the sampled uv exactly
    W = H = 256
    tex = np.zeros((H, W, 3), np.uint8)
    tex[:, :, 0] = np.arange(W)[None, :]
    tex[:, :, 1] = np.arange(H)[:, None]
    P = np.array([[-0.1, 0, -0.08], [0.12, 0, -0.1], [0.0, 0, 0.11]])
    corner_uv = np.array([[[0.1, 0.2], [0.9, 0.3], [0.4, 0.85]]], np.float32)
    m = TexturedMesh(P, np.array([[0, 1, 2]]), corner_uv, tex)
    cam = sphere_camera(0, 90, 1.0, Intrinsics.from_hfov(120, 90, 40.0))
    res = render([(m, np.eye(4), 1)], cam)
    rows, cols = np.nonzero(res.depth > 0)
    K = cam.intrinsics
    pts = K.backproject(rows, cols, res.depth[rows, cols]) @ cam.rotation + cam.position
    # barycentric weights of each world hit point w.r.t. P0, P1, P2 (independent of Open3D)
    A = np.stack([P[1] - P[0], P[2] - P[0]], 1)  # (3, 2)
    wv, *_ = np.linalg.lstsq(A, (pts - P[0]).T, rcond=None)
    w1, w2 = wv
    uv = (1 - w1 - w2)[:, None] * corner_uv[0, 0] + w1[:, None] * corner_uv[0, 1] + w2[:, None] * corner_uv[0, 2]
    exp_col = uv[:, 0] * W - 0.5
    exp_row = (1 - uv[:, 1]) * H - 0.5
    inside = (w1 > 0.02) & (w2 > 0.02) & (w1 + w2 < 0.98)
    assert inside.sum() > 100
    got = res.rgb[rows, cols].astype(float)
    assert np.abs(got[inside, 0] - exp_col[inside]).max() <= 1.0
    assert np.abs(got[inside, 1] - exp_row[inside]).max() <= 1.0


def test_instance_ids_are_exact_for_two_meshes():
    a = _box((0.2, 0.2, 0.2), (0.0, 0.0, 0.0))
    b = _box((0.1, 0.1, 0.3), (0.08, -0.2, 0.05))  # partly in front of a for this camera
    cam = sphere_camera(20, 80, 1.5, K80)
    res = Renderer([(a, np.eye(4), 3), (b, np.eye(4), 7)]).render(cam)
    da = _ray_box_depth(cam, (-0.1, -0.1, -0.1), (0.1, 0.1, 0.1))
    db = _ray_box_depth(cam, (0.03, -0.25, -0.1), (0.13, -0.15, 0.2))
    label = np.zeros(da.shape, int)
    label[da > 0] = 3
    label[(db > 0) & ((da == 0) | (db < da))] = 7
    assert set(np.unique(res.instance)) == {0, 3, 7} and set(np.unique(label)) == {0, 3, 7}
    pad = np.pad(label, 1, mode="edge")
    interior = np.ones(label.shape, bool)
    for dr, dc in ((0, 1), (2, 1), (1, 0), (1, 2)):
        interior &= pad[dr:dr + label.shape[0], dc:dc + label.shape[1]] == label
    assert np.array_equal(res.instance[interior], label[interior])
    assert np.mean(res.instance != label) < 0.02
    assert res.instance.dtype == np.int32 and res.depth.dtype == np.float32 and res.rgb.dtype == np.uint8
    assert np.all((res.depth > 0) == (res.instance > 0))


def test_sphere_camera_looks_at_origin_with_z_up():
    p = ViewSphereParams()
    K = p.intrinsics
    assert K.fx == pytest.approx(400 / math.tan(math.radians(20))) and (K.cx, K.cy) == (400, 300)
    assert p.n_views == 72 * 33 and view_grid(p)[0] == (10, 0) and view_grid(p)[-1] == (170, 355)
    for a, b in [(0, 90), (35, 10), (350, 170), (123, 0), (77, 180)]:
        cam = sphere_camera(a, b, 1.5, K)
        ar, br = math.radians(a), math.radians(b)
        exp = 1.5 * np.array([math.sin(br) * math.sin(ar), -math.sin(br) * math.cos(ar), math.cos(br)])
        np.testing.assert_allclose(cam.position, exp, atol=1e-12)
        pc = cam.world_to_camera @ [0, 0, 0, 1]
        assert pc[2] == pytest.approx(1.5) and abs(pc[0]) < 1e-12 and abs(pc[1]) < 1e-12
        up_img = cam.rotation @ [0, 0, 1]  # image y points down: world +Z must have y <= 0
        if 0 < b < 180:
            assert up_img[1] < 0 and abs(up_img[0]) < 1e-12
        else:  # poles: image-up is the horizontal cos(b) (-sin a, cos a, 0) (the limit of the 0 < b < 180 case)
            up_h = math.cos(br) * np.array([-math.sin(ar), math.cos(ar), 0])
            np.testing.assert_allclose(cam.rotation @ up_h, [0, -1, 0], atol=1e-12)
            near = sphere_camera(a, b + (1e-4 if b == 0 else -1e-4), 1.5, K)
            np.testing.assert_allclose(near.rotation, cam.rotation, atol=1e-5)


def test_lambert_light_and_colour_temperature():
    sph = _sphere(0.1, 48)
    cam = sphere_camera(0, 90, 1.5, K80)
    r = Renderer([(sph, np.eye(4), 1)])
    unlit = r.render(cam)
    lit = r.render(cam, Light(direction=(0, 0, -1), intensity=1.0, ambient=0.1), with_normals=True)
    hit = unlit.depth > 0
    assert np.all(unlit.rgb[hit] == (200, 100, 50))  # unlit = texture colour exactly
    rows = np.nonzero(hit.any(1))[0]
    top, bot = rows.min() + 2, rows.max() - 2
    assert lit.rgb[top][hit[top]].astype(int).sum() > 2 * lit.rgb[bot][hit[bot]].astype(int).sum()
    n = lit.normals[hit]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.all(n[:, 2] < 1e-6)  # camera frame normals face the camera (z forward)
    warm, cold = colour_temperature_rgb(3000), colour_temperature_rgb(10000)
    assert warm[0] == 1.0 and warm[2] < 0.6 and cold[2] == 1.0 and cold[0] < 0.9
    with pytest.raises(ConfigError):
        Light(direction=(0, 0, 0))


# ----------------------------------------------------------------------------------------------------------------------
# The library on disk

SMALL = dict(width=80, height=60, azimuth_step_deg=120, polar_start_deg=30, polar_stop_deg=150, polar_step_deg=60)


def _objects():
    can = _lathe(np.array([(0, 0), (0.04, 0), (0.04, 0.12), (0, 0.12)]), 24)
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[:2] = (250, 20, 20)
    tex[2:] = (20, 20, 250)
    m1 = TexturedMesh(can[0] - [0, 0, 0.06], can[1], can[2], tex, "can")
    return [ObjectSpec("can_a", "food", m1), ObjectSpec("box_b", "food", _box((0.1, 0.05, 0.15)), hpr=(30, 0, 0))]


def _tree_hashes(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_library_layout_determinism_and_resume(tmp_path):
    params = ViewSphereParams(**SMALL)
    s1 = render_view_library(_objects(), tmp_path / "a", params, workers=1, progress=False)
    assert (s1.rendered, s1.skipped, s1.n_views_total) == (18, 0, 18)
    root = tmp_path / "a"
    lib = json.loads((root / "library.json").read_text())
    assert lib["format"] == "thor2exp.synthetic-views" and lib["version"] == 1
    assert lib["azimuths_deg"] == [0, 120, 240] and lib["polars_deg"] == [30, 90, 150]
    assert [o["name"] for o in lib["objects"]] == ["can_a", "box_b"] and lib["objects"][1]["class_id"] == 1
    assert lib["objects"][0]["mesh"] == "meshes/can_a/textured.obj" and lib["lighting"] == {"mode": "unlit"}
    assert lib["camera"]["fx"] == pytest.approx(40 / math.tan(math.radians(20)))
    # each object's extent in the pose it was rendered in (metres): the can as modelled, the box turned by h = 30°
    c30, s30 = math.cos(math.radians(30)), math.sin(math.radians(30))
    assert lib["objects"][0]["extent_m"] == pytest.approx([0.08, 0.08, 0.12], abs=2e-3)  # 24-gon: within 1 mm
    assert lib["objects"][1]["extent_m"] == pytest.approx([0.1 * c30 + 0.05 * s30, 0.1 * s30 + 0.05 * c30, 0.15],
                                                          abs=1e-6)
    from thor2exp.data.synthetic import SyntheticLibrary

    assert SyntheticLibrary(root).extents == {o["name"]: tuple(o["extent_m"]) for o in lib["objects"]}
    for o in ("can_a", "box_b"):
        assert json.loads((root / "views" / o / "COMPLETE").read_text())["n_views"] == 9
    import cv2

    d = cv2.imread(str(root / "views/can_a/p090/a000_depth.png"), cv2.IMREAD_UNCHANGED)
    rgb = cv2.imread(str(root / "views/can_a/p090/a000_rgb.png"), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (60, 80) and rgb.shape == (60, 80, 3)
    assert 1.44 * 1e4 <= d[d > 0].min() and d.max() <= 1.5 * 1e4  # 0.1 mm units: the can's front ~1.46 m
    # same config -> identical bytes
    render_view_library(_objects(), tmp_path / "b", params, workers=1, progress=False)
    ha, hb = _tree_hashes(root), _tree_hashes(tmp_path / "b")
    assert ha == hb and len(ha) > 36
    # a re-run is a no-op: nothing rendered, no file rewritten
    mt = {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}
    s2 = render_view_library(_objects(), root, params, workers=1, progress=False)
    assert (s2.rendered, s2.skipped) == (0, 18)
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()} == mt
    # resume: delete one view, only that one is rendered again (identical bytes)
    victim = root / "views/box_b/p150/a240_rgb.png"
    victim.unlink()
    s3 = render_view_library(_objects(), root, params, workers=1, progress=False)
    assert s3.rendered == 1 and s3.per_object["box_b"]["rendered"] == 1
    assert _tree_hashes(root) == ha
    changed = [p for p in root.rglob("*") if p.is_file() and p.stat().st_mtime_ns != mt.get(p)]
    assert sorted(p.name for p in changed) == ["COMPLETE", "a240_rgb.png"]  # COMPLETE: removed, then rewritten


def test_library_stale_object_and_param_mismatch(tmp_path):
    params = ViewSphereParams(**SMALL)
    objs = _objects()
    render_view_library(objs, tmp_path, params, workers=1, progress=False)
    moved = [objs[0], ObjectSpec("box_b", "food", objs[1].mesh, hpr=(60, 0, 0))]
    s = render_view_library(moved, tmp_path, params, workers=1, progress=False)
    assert s.per_object["can_a"]["rendered"] == 0 and s.per_object["box_b"]["rendered"] == 9
    assert s.per_object["box_b"]["stale_removed"] == 18
    with pytest.raises(ConfigError, match="other parameters"):
        render_view_library(objs, tmp_path, ViewSphereParams(**{**SMALL, "width": 96}), workers=1, progress=False)


def test_library_missing_or_corrupt_mesh_raises_dataset_error(tmp_path):
    obj = write_textured_obj(_box(), tmp_path / "m" / "box")
    (tmp_path / "m" / "box" / "texture_map.png").write_bytes(b"garbage")
    with pytest.raises(DatasetError) as ei:
        render_view_library([ObjectSpec("box", "x", path=obj)], tmp_path / "lib", ViewSphereParams(**SMALL),
                            progress=False)
    assert ei.value.path.endswith("texture_map.png")
    with pytest.raises(DatasetError) as ei:
        render_view_library([ObjectSpec("gone", "x", path=tmp_path / "nope" / "textured.obj")], tmp_path / "lib",
                            ViewSphereParams(**SMALL), progress=False)
    assert "nope" in ei.value.path


def test_library_process_pool_gives_identical_files(tmp_path):
    params = ViewSphereParams(**SMALL)
    render_view_library(_objects(), tmp_path / "one", params, workers=1, progress=False)
    s = render_view_library(_objects(), tmp_path / "two", params, workers=2, progress=False, chunk_views=4)
    assert s.rendered == 18
    assert _tree_hashes(tmp_path / "one") == _tree_hashes(tmp_path / "two")


def test_conf_files_build_params():
    from pathlib import Path

    import yaml

    from thor2exp.config import build_params
    from thor2exp.render import ObjectSetParams

    conf = Path(__file__).resolve().parents[1] / "conf" / "render"
    p = build_params(ViewSphereParams, yaml.safe_load((conf / "views.yaml").read_text()), "render.views")
    assert p == ViewSphereParams() and p.n_views == 2376
    for f in sorted((conf / "objects").glob("*.yaml")):
        d = yaml.safe_load(f.read_text())
        if d.get("manifest") == "???":
            d["manifest"] = "some/manifest.yaml"
        build_params(ObjectSetParams, d, f"render.objects ({f.name})")


def test_view_params_validation():
    with pytest.raises(ConfigError, match="integer"):
        ViewSphereParams(azimuth_step_deg=2.5)
    with pytest.raises(ConfigError, match="polar"):
        ViewSphereParams(polar_stop_deg=190)
    with pytest.raises(ConfigError, match="depth_scale"):
        ViewSphereParams(depth_scale=100000)
    with pytest.raises(ConfigError, match="lighting.mode"):
        ViewSphereParams(lighting={"mode": "phong"})


def test_worker_reports_dataset_errors_as_data(tmp_path):
    from thor2exp.render.library import _render_task, _Task

    task = _Task(str(tmp_path / "gone" / "textured.obj"), "k", (0.0, 0.0, 0.0), 1.0, ViewSphereParams(**SMALL),
                 str(tmp_path / "views" / "gone"), ((30, 0),), 1)
    n, err = _render_task(task)
    assert n == 0 and err[0].endswith("gone/textured.obj") and "missing" in err[1]


def test_library_reader_checks_the_recorded_extents(tmp_path):
    from thor2exp.data.synthetic import SyntheticLibrary
    from thor2exp.errors import DatasetError

    root = tmp_path / "a"
    render_view_library(_objects(), root, ViewSphereParams(**SMALL), workers=1, progress=False)
    lib = json.loads((root / "library.json").read_text())
    lib["objects"][1]["extent_m"] = [0.1, -0.05, 0.15]
    (root / "library.json").write_text(json.dumps(lib))
    with pytest.raises(DatasetError, match=r"objects\[1\].extent_m is \[0.1, -0.05, 0.15\]; expected three positive"):
        SyntheticLibrary(root)
    for o in lib["objects"]:  # a library rendered before the extents were recorded: none, not an error
        del o["extent_m"]
    (root / "library.json").write_text(json.dumps(lib))
    assert SyntheticLibrary(root).extents == {}
