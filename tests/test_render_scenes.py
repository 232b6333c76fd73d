"""Cluttered test scenes: occlusion levels, the exact UW-IS layout, determinism, resumability, atomic frames."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from thor2exp.config import build_params
from thor2exp.data import uwis
from thor2exp.errors import ConfigError
from thor2exp.render import Renderer, TexturedMesh, procedural_objects
from thor2exp.render.scenes import (
    CameraParams,
    OcclusionLevels,
    OcclusionTargetMissed,
    PlacementParams,
    SceneParams,
    frame_complete,
    generate_frame,
    generate_scenes,
    plan_videos,
    polygons_overlap,
    prepare_objects,
    resting_rotations,
    sample_camera,
    scene_intrinsics,
    uwis_video_id,
    write_uwis_frame,
)
from thor2exp.render.mesh import transform_points
from thor2exp.render.sensor import SensorParams

REPO = Path(__file__).resolve().parents[1]
SUFFIXES = ("rgb.png", "depth.png", "labels.png", "poses.yaml")


def small_params(**kw) -> SceneParams:
    """320 x 180 scenes (UW-IS intrinsics x 0.25), small textures, few objects: fast enough for unit tests."""
    tex = dict(resolution=64)
    base = SceneParams()
    envs = {}
    for name in ("warehouse", "lounge"):
        e = base.environment(name)
        envs[name] = dataclasses.replace(e, table=dataclasses.replace(e.table, **tex),
                                         wall=dataclasses.replace(e.wall, **tex),
                                         floor=dataclasses.replace(e.floor, **tex))
    defaults = dict(
        environments=("warehouse", "lounge"), lights=(1,), levels=(1,), categories=("kitchen",),
        videos_per_condition=1, frames_per_video=2,
        camera=CameraParams(image_scale=0.25),
        placement=PlacementParams(n_objects=(3, 4)),
        sensor=SensorParams(focal_px=160.0, hole_size_px=2.0, edge_width_px=1),
        **envs,
    )
    defaults.update(kw)
    return SceneParams(**defaults)


@pytest.fixture(scope="module")
def objects():
    return procedural_objects(0)


@pytest.fixture(scope="module")
def scene_objects(objects):
    return prepare_objects(objects)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, objects):
    """A generated dataset: 2 videos (warehouse + lounge, kitchen, light 1, level 1) x 2 frames at 320 x 180."""
    root = tmp_path_factory.mktemp("scenes") / "ds"
    params = small_params()
    summary = generate_scenes(objects, root, params, progress=False)
    return root, params, summary


# ----------------------------------------------------------------------------------------------------------------------
# Pure parts


def test_video_ids_follow_the_spec_table():
    assert uwis_video_id("warehouse", 1, 1, "kitchen", 0) == 41
    assert uwis_video_id("warehouse", 1, 3, "kitchen", 1) == 48  # 47 does not exist
    assert uwis_video_id("lounge", 2, 3, "food", 1) == 219
    ids = {uwis_video_id(e, l, v, c, i) for e in ("warehouse", "lounge") for l in (1, 2) for v in (1, 2, 3)
           for c in ("kitchen", "food", "tools") for i in (0, 1)}
    assert len(ids) == 72 and 47 not in ids
    assert all((v < 167) == (v <= 84) for v in ids)
    with pytest.raises(ConfigError):
        uwis_video_id("garage", 1, 1, "kitchen")
    with pytest.raises(ConfigError):
        uwis_video_id("lounge", 3, 1, "kitchen")


def test_video_ids_decode_with_the_uwis_reader():
    for e in ("warehouse", "lounge"):
        for light in (1, 2):
            for level in (1, 2, 3):
                for cat in ("kitchen", "food", "tools"):
                    for i in (0, 1):
                        c = uwis.decode_video(uwis_video_id(e, light, level, cat, i))
                        assert (c.environment, c.light, c.occlusion, c.category) == (e, light, level, cat)


def test_occlusion_level_thresholds():
    lv = OcclusionLevels()
    assert lv.level(1.0) == 1 and lv.level(0.95) == 1
    assert lv.level(0.9499) == 2 and lv.level(0.6) == 2
    assert lv.level(0.5999) == 3 and lv.level(0.15) == 3
    assert lv.level(0.1499) is None
    assert [lv.instance_level(x) for x in (0.97, 0.7, 0.3)] == ["none", "low", "high"]
    with pytest.raises(ConfigError):
        OcclusionLevels(none_min=0.5, low_min=0.6)


def test_default_yaml_equals_code_defaults():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose(config_name="render_app")
        small = compose(config_name="render_app", overrides=["render@render.scenes=scenes_small"])
    assert build_params(SceneParams, cfg.render.scenes, "scenes") == SceneParams()
    p = build_params(SceneParams, small.render.scenes, "scenes")
    assert p.camera.image_scale == 0.25 and p.lounge.light2 == SceneParams().lounge.light2


def test_scene_params_reject_bad_values():
    with pytest.raises(ConfigError):
        SceneParams(levels=(1, 4))
    with pytest.raises(ConfigError):
        SceneParams(videos_per_condition=3)
    with pytest.raises(ConfigError):
        build_params(SceneParams, {"camera": {"distanse_m": [1, 2]}}, "scenes")
    assert SceneParams(levels=("none", "high")).levels == (1, 3)


def test_scaled_intrinsics_keep_the_field_of_view():
    K, k4 = scene_intrinsics(1.0), scene_intrinsics(0.25)
    assert (K.width, K.height) == (1280, 720) and (k4.width, k4.height) == (320, 180)
    assert math.atan(K.width / 2 / K.fx) == pytest.approx(math.atan(k4.width / 2 / k4.fx), rel=1e-9)
    assert (k4.cx + 0.5) * 4 == pytest.approx(K.cx + 0.5)


def test_polygon_overlap_separating_axis():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert polygons_overlap(sq, sq + 0.5)
    assert not polygons_overlap(sq, sq + [1.2, 0])
    assert polygons_overlap(sq, sq + [1.2, 0], gap=0.3)  # closer than the gap
    diamond = np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], float) * 0.7 + [1.9, 1.9]
    assert not polygons_overlap(sq, diamond)  # bounding boxes overlap, polygons do not


def _box(size) -> TexturedMesh:
    from thor2exp.render.procedural import _box_faces

    vs, ts, uvs, off = [], [], [], 0
    for v, t, uv in _box_faces(size):
        vs.append(v)
        ts.append(t + off)
        uvs.append(uv)
        off += 4
    return TexturedMesh(np.concatenate(vs), np.concatenate(ts), np.concatenate(uvs), np.full((2, 2, 3), 128, np.uint8))


def test_resting_rotations_stability(objects):
    box = resting_rotations(_box((0.1, 0.06, 0.04)), upright_prob=0.7)
    assert len(box) == 6 and box[0][1] == pytest.approx(0.7) and sum(w for _, w in box) == pytest.approx(1.0)
    plate = next(o for o in objects if o.name == "plate_cream")
    rest = resting_rotations(plate.load())
    assert len(rest) == 2  # flat or upside down, never on its rim
    for R, _ in rest:
        assert abs(abs((R @ [0, 0, 1.0])[2]) - 1) < 1e-9


def test_camera_looks_down_at_the_table_from_the_configured_range():
    p = CameraParams()
    K = scene_intrinsics(0.25)
    rng = np.random.default_rng(3)
    for _ in range(20):
        cam, info = sample_camera(p, K, rng)
        tgt = np.asarray(info["target_m"])
        d = np.linalg.norm(cam.position - tgt)
        assert p.distance_m[0] <= d <= p.distance_m[1]
        height = cam.position[2]
        assert math.degrees(math.asin(height / d)) == pytest.approx(info["elevation_deg"])
        pc = cam.world_to_camera @ np.append(tgt, 1.0)
        assert pc[2] == pytest.approx(d)  # the look-at point lies on the optical axis
        assert abs(pc[0]) < 1e-9 and abs(pc[1]) < 1e-9


def test_video_plans_are_seeded_and_suffix_duplicates(scene_objects):
    p = small_params(categories=("tools",), placement=PlacementParams(n_objects=(6, 6)))
    plans = plan_videos(scene_objects, p)
    assert [pl.video for pl in plans] == [50, 185]
    for pl in plans:
        names = [o.name for o in pl.objects]
        assert len(names) == 6 and len(set(names)) == 6  # tools has 4 objects -> 2 duplicates, suffixed
        assert all(o.category == "tools" for o in pl.objects)
        for o in pl.objects:
            assert o.name == o.class_name or (o.name.startswith(o.class_name + "_") and o.name[-1].isdigit())
    assert [[o.name for o in a.objects] for a in plans] == \
        [[o.name for o in b.objects] for b in plan_videos(scene_objects, p)]
    no_dup = plan_videos(scene_objects, dataclasses.replace(p, placement=PlacementParams(n_objects=(6, 6),
                                                                                         duplicates=False)))
    assert all(len(pl.objects) == 4 for pl in no_dup)


def test_categories_auto_are_the_object_sets_and_every_object_needs_one(scene_objects):
    from thor2exp.render.scenes import scene_categories

    p = small_params(categories="auto")
    assert p.categories == "auto" and scene_categories(scene_objects, p) == ("kitchen", "food", "tools")
    tools = [o for o in scene_objects if o.category == "tools"]
    assert [pl.video for pl in plan_videos(tools, p)] == [50, 185]   # only tools videos: the set has no other
    odd = dataclasses.replace(tools[0], category="user")
    with pytest.raises(ConfigError, match=r"scenes.categories=auto: object\(s\) \[\"ball_orange \('user'\)\"\] have no "
                                          r"UW-IS category.*`category:` in the mesh manifest"):
        plan_videos(tools[1:] + [odd], p)
    with pytest.raises(ConfigError, match=r"scenes.categories='kitchen': a list of values among .* or auto"):
        small_params(categories="kitchen")


# ----------------------------------------------------------------------------------------------------------------------
# Occlusion levels hold for the recorded fractions


@pytest.mark.parametrize("level", [1, 2, 3])
def test_generated_frames_honour_their_occlusion_level(scene_objects, level):
    params = small_params(placement=PlacementParams(n_objects=(4, 5)))
    lv = params.occlusion
    plan = plan_videos(scene_objects, dataclasses.replace(params, levels=(level,)))[0]
    env = params.environment(plan.environment)
    K = scene_intrinsics(params.camera.image_scale)
    for i in range(2):
        fr = generate_frame(plan.objects, env, plan.light_params, level, params,
                            np.random.default_rng([7, level, i]))
        frac = fr.visible_fraction
        assert fr.level == level and lv.level(float(frac.min())) == level
        assert (frac >= lv.floor).all() and (frac <= 1.0).all()
        if level == 1:
            assert (frac >= lv.none_min).all()
        elif level == 2:
            assert lv.low_min <= frac.min() < lv.none_min
        else:
            assert frac.min() < lv.low_min
        assert fr.labels.shape == (K.height, K.width) and fr.labels.dtype == np.uint8
        # independent re-measurement: visible = label pixels; alone = pixels of the object rendered by itself
        for k, p in enumerate(fr.placed):
            assert fr.visible[k] == int((fr.labels == k + 1).sum())
            alone = Renderer([(p.obj.mesh, p.pose, 1)]).render(fr.camera).instance
            assert fr.alone[k] == int((alone == 1).sum())
            assert (alone[fr.labels == k + 1] == 1).all()  # visible pixels are a subset of the alone silhouette
            # objects rest on the table and never interpenetrate it
            zmin = transform_points(p.pose, p.obj.mesh.vertices)[:, 2].min()
            assert abs(zmin) < 1e-9
        poses = fr.poses_yaml(lv)
        assert [e["label"] for e in poses.values()] == list(range(1, len(fr.placed) + 1))


def test_impossible_target_raises(scene_objects):
    params = small_params(occlusion=OcclusionLevels(none_min=1.0, low_min=0.999, floor=0.998),
                          placement=PlacementParams(n_objects=(3, 3), max_attempts=2, max_moves=1))
    plan = plan_videos(scene_objects, dataclasses.replace(params, levels=(3,)))[0]
    with pytest.raises(OcclusionTargetMissed, match="occlusion level 3"):
        generate_frame(plan.objects, params.environment(plan.environment), plan.light_params, 3, params,
                       np.random.default_rng(0))


# ----------------------------------------------------------------------------------------------------------------------
# The UW-IS layout on disk


def test_scene_folder_is_in_the_exact_uwis_layout(dataset, objects):
    root, params, summary = dataset
    assert summary.rendered == 4 and summary.skipped == 0 and not summary.failed
    assert sorted(p.name for p in root.iterdir()) == ["176", "41", "dataset.yaml"]
    K = scene_intrinsics(0.25)
    meta = yaml.safe_load((root / "dataset.yaml").read_text())
    assert meta["classes"] == [o.name for o in objects]
    assert meta["intrinsics"] == K.to_dict() and meta["depth_units_per_m"] == 1000
    assert meta["generator"]["seed"] == 0 and meta["generator"]["params"]["camera"]["image_scale"] == 0.25
    assert set(meta) <= {"format", "version", "classes", "ignored_classes", "intrinsics", "depth_units_per_m",
                         "generator", "videos"}
    assert meta["videos"][41]["environment"] == "warehouse" and meta["videos"][176]["environment"] == "lounge"
    for vid in (41, 176):
        v = meta["videos"][vid]
        assert (v["light"], v["occlusion_level"], v["category"]) == (1, 1, "kitchen")
        images = root / str(vid) / "images"
        assert sorted(p.name for p in (root / str(vid)).iterdir()) == ["images"]
        names = sorted(p.name for p in images.iterdir())
        assert names == sorted(f"{fid}_{s}" for fid in ("000000", "000001") for s in SUFFIXES)
        for fid in ("000000", "000001"):
            rgb = cv2.imread(str(images / f"{fid}_rgb.png"), cv2.IMREAD_UNCHANGED)
            depth = cv2.imread(str(images / f"{fid}_depth.png"), cv2.IMREAD_UNCHANGED)
            labels = cv2.imread(str(images / f"{fid}_labels.png"), cv2.IMREAD_UNCHANGED)
            assert rgb.dtype == np.uint8 and rgb.shape == (180, 320, 3)
            assert depth.dtype == np.uint16 and depth.shape == (180, 320)
            assert labels.dtype == np.uint8 and labels.shape == (180, 320)
            valid = depth[depth > 0]
            assert 0.8 < (depth > 0).mean() < 1.0  # holes and dropouts, but mostly valid
            assert 300 < np.median(valid) < 3000  # millimetres, a table 0.8-1.4 m away
            poses = yaml.safe_load((images / f"{fid}_poses.yaml").read_text())
            ks = [e["label"] for e in poses.values()]
            assert sorted(ks) == list(range(1, len(ks) + 1))
            assert set(np.unique(labels)) - {0} == set(ks)
            assert meta["videos"][vid]["objects"] == list(poses)  # instance k = k-th object of the video
            for name, e in poses.items():
                assert e["class"] in meta["classes"] and meta["classes"].index(e["class"]) == e["class_id"]
                assert e["visible_pixels"] == int((labels == e["label"]).sum())
                assert e["visible_fraction"] == pytest.approx(e["visible_pixels"] / e["full_pixels"], abs=1e-6)
                assert e["visible_fraction"] >= params.occlusion.none_min  # level 1 videos
                assert e["occlusion"] == "none"
                c2o = np.array(e["camera_from_object"])
                assert c2o.shape == (4, 4) and np.allclose(c2o[:3, :3] @ c2o[:3, :3].T, np.eye(3), atol=1e-6)
                assert 0.3 < c2o[2, 3] < 2.0  # the object is in front of the camera


def test_generated_folder_passes_the_uwis_reader(dataset):
    root, params, _ = dataset
    reader = uwis.UWISReader(root, strict=True)
    assert len(reader) == 4
    assert reader.intrinsics == scene_intrinsics(0.25)
    for fr in reader:
        assert fr.tags["environment"] == ("warehouse" if fr.tags["video"] == 41 else "lounge")
        assert fr.tags["occlusion"] == "none" and fr.tags["category"] == "kitchen" and fr.tags["light"] == 1
        assert fr.rgb.shape == (180, 320, 3) and fr.depth_m.dtype == np.float32
        assert fr.instances  # every annotated object is an evaluated class of dataset.yaml
        assert set(fr.instances) == set(np.unique(fr.labels)) - {0}
        vid, fid = fr.frame_id.split("/")
        mm = cv2.imread(str(root / vid / "images" / f"{fid}_depth.png"), cv2.IMREAD_UNCHANGED)
        assert np.allclose(fr.depth_m, mm / 1000.0, atol=1e-6)
        assert 0.3 < float(np.median(fr.depth_m[fr.labels > 0])) < 2.0


def test_duplicated_objects_read_back_as_their_base_class(objects, tmp_path):
    params = small_params(environments=("warehouse",), categories=("tools",), frames_per_video=1,
                          placement=PlacementParams(n_objects=(6, 6)))
    generate_scenes(objects, tmp_path / "dup", params, progress=False)
    poses = yaml.safe_load((tmp_path / "dup" / "50" / "images" / "000000_poses.yaml").read_text())
    dups = {n: e["class"] for n, e in poses.items() if n != e["class"]}
    assert len(poses) == 6 and len(dups) == 2  # 4 tools -> 2 repeats, suffixed
    fr = next(iter(uwis.UWISReader(tmp_path / "dup", strict=True)))
    assert sorted(fr.instances.values()) == sorted(e["class"] for e in poses.values())


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files(dataset, objects, tmp_path):
    root, params, _ = dataset
    generate_scenes(objects, tmp_path / "again", params, progress=False)
    a, b = _files(root), _files(tmp_path / "again")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    other = dataclasses.replace(params, seed=1, environments=("warehouse",), frames_per_video=1)
    generate_scenes(objects, tmp_path / "seed1", other, progress=False)
    c = _files(tmp_path / "seed1")
    assert c["41/images/000000_rgb.png"] != a["41/images/000000_rgb.png"]


def test_rerun_skips_finished_frames_and_redoes_missing_ones(dataset, objects, tmp_path):
    import shutil

    root, params, _ = dataset
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    before = _files(copy)
    (copy / "176" / "images" / "000001_rgb.png").unlink()
    (copy / "176" / "images" / "000001_poses.yaml").unlink()
    s = generate_scenes(objects, copy, params, progress=False)
    assert (s.rendered, s.skipped) == (1, 3)
    assert _files(copy) == before
    s = generate_scenes(objects, copy, params, progress=False)
    assert (s.rendered, s.skipped) == (0, 4)


def test_a_root_made_with_other_params_is_refused(dataset, objects):
    root, params, _ = dataset
    with pytest.raises(ConfigError, match="other parameters"):
        generate_scenes(objects, root, dataclasses.replace(params, seed=5), progress=False)


def test_frame_write_is_all_or_nothing(tmp_path, monkeypatch):
    images = tmp_path / "41" / "images"
    rgb = np.zeros((4, 6, 3), np.uint8)
    depth = np.full((4, 6), 1000, np.uint16)
    labels = np.zeros((4, 6), np.uint8)
    calls = {"n": 0}
    real = os.replace

    def flaky(src, dst):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full")
        real(src, dst)

    monkeypatch.setattr(os, "replace", flaky)
    with pytest.raises(OSError):
        write_uwis_frame(images, "000000", rgb, depth, labels, {"a": {"label": 1}})
    assert not frame_complete(images, "000000")
    assert not (images / "000000_poses.yaml").exists()  # poses.yaml goes last: no complete-looking frame
    assert not [p for p in images.iterdir() if p.name.endswith(".tmp")]  # temporaries cleaned up
    monkeypatch.setattr(os, "replace", real)
    write_uwis_frame(images, "000000", rgb, depth, labels, {"a": {"label": 1}})
    assert frame_complete(images, "000000")
    with pytest.raises(ConfigError):
        write_uwis_frame(images, "000001", rgb, depth.astype(np.float32), labels, {})


@pytest.mark.slow
def test_full_size_scenes_pass_the_reader(objects, tmp_path):
    params = dataclasses.replace(SceneParams(), environments=("lounge",), lights=(2,), levels=(3,),
                                 categories=("food",), videos_per_condition=1, frames_per_video=2)
    s = generate_scenes(objects, tmp_path / "full", params, progress=False)
    assert s.rendered == 2 and not s.failed
    reader = uwis.UWISReader(tmp_path / "full", strict=True)
    for fr in reader:
        assert fr.rgb.shape == (720, 1280, 3) and fr.intrinsics == scene_intrinsics(1.0)
        assert fr.tags["occlusion"] == "high" and fr.tags["environment"] == "lounge"


@pytest.mark.slow
def test_process_pool_gives_the_same_files(dataset, objects, tmp_path):
    root, params, _ = dataset
    s = generate_scenes(objects, tmp_path / "pool", params, progress=False, workers=2)
    assert s.rendered == 4
    assert _files(tmp_path / "pool") == _files(root)
