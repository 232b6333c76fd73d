"""OCID reader and the PCD parser on fabricated trees (datasets.md: ARID/YCB10 layout, label conventions, pcd)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fabricate import corrupt, make_ocid_tree, small_intrinsics, write_u16_png
from thor2exp.camera import Intrinsics
from thor2exp.data.frames import FrameDecodeError
from thor2exp.data.ocid import OCIDReader, fit_intrinsics, load_class_map, parse_ocid_ref
from thor2exp.data.pcd import pack_rgb, read_organized_points, read_pcd, read_pcd_header, unpack_rgb, write_pcd
from thor2exp.errors import ConfigError, DatasetError

TABLE = "YCB10/table/top/cuboid/seq01"
FLOOR = "YCB10/floor/bottom/curved/seq02"
CLASSES = {TABLE: {3: "025_mug", 4: "bowl"}, FLOOR: {2: "tomato_soup_can", 3: "024_bowl"}}


def _reader(root, fab, **kw):
    kw.setdefault("class_map", CLASSES)
    return OCIDReader(root, intrinsics=fab["intrinsics"], **kw)


def test_reads_layout_labels_classes_and_points(tmp_path):
    fab = make_ocid_tree(tmp_path)
    r = _reader(tmp_path, fab)
    assert r.frame_ids() == sorted(fab["frame_ids"]) and len(r) == 4
    frames = {f.frame_id: f for f in r}
    assert r.skips.total == 0
    for fid, f in frames.items():
        rgb, depth, raw, pts = fab["arrays"][fid]
        assert np.array_equal(f.rgb, rgb) and np.array_equal(f.depth_m, (depth / 1000).astype(np.float32))
        # project convention: 0 for no depth / floor / table, object ids unchanged
        bg = 2 if "/table/" in fid else 1
        assert np.array_equal(f.labels, np.where(raw > bg, raw, 0))
        assert f.points.shape == (48, 64, 3) and f.points.dtype == np.float32
        assert np.array_equal(np.isnan(f.points), np.isnan(pts)) and np.allclose(f.points, pts, equal_nan=True)
    t0 = frames[f"{TABLE}/result_2018-08-21-10-00-01"]
    assert t0.instances == {3: "mug", 4: "bowl"}  # 025_mug: YCB prefix stripped
    assert t0.tags["camera"] == "top" and t0.tags["camera_name"] == "upper" and t0.tags["location"] == "table"
    assert t0.tags["group"] == "cuboid" and t0.tags["sequence"] == TABLE and t0.tags["index"] == 1
    f0 = frames[f"{FLOOR}/result_2018-08-22-10-00-00"]
    assert f0.instances == {2: "tomato_soup"}  # alias tomato_soup_can -> tomato_soup
    assert f0.tags["camera_name"] == "lower" and f0.intrinsics == fab["intrinsics"]
    assert f0.source_names == {2: "tomato_soup_can"}


def test_filters_and_camera_names(tmp_path):
    fab = make_ocid_tree(tmp_path, sequences=(("YCB10", "table", "top", "cuboid", 1), ("YCB10", "table", "bottom",
                                                                                      "mixed", 3),
                                              ("ARID20", "floor", "top", None, 4)), frames=1)
    cm = {s: {2: "bowl", 3: "bowl"} for s in fab["sequences"]}
    assert len(_reader(tmp_path, fab, class_map=cm)) == 2  # default subsets = YCB10
    assert [f.split("/")[2] for f in _reader(tmp_path, fab, class_map=cm, cameras=["lower"]).frame_ids()] == ["bottom"]
    assert len(_reader(tmp_path, fab, class_map=cm, groups=["mixed"])) == 1
    arid = _reader(tmp_path, fab, class_map=cm, subsets=["ARID20"])
    assert arid.frame_ids()[0].startswith("ARID20/floor/top/seq04/")
    assert arid.load(arid.frame_ids()[0]).tags["group"] is None
    assert len(_reader(tmp_path, fab, class_map=cm, subsets=None)) == 3
    assert len(_reader(tmp_path, fab, class_map=cm, sequences=["YCB10/table/top/cuboid/seq01/"])) == 1
    with pytest.raises(DatasetError, match="missing subset"):
        _reader(tmp_path, fab, class_map=cm, subsets=["ARID10"])
    with pytest.raises(DatasetError, match="requested sequence"):
        _reader(tmp_path, fab, class_map=cm, sequences=["YCB10/table/top/cuboid/seq09"])
    with pytest.raises(ConfigError, match="cameras"):
        _reader(tmp_path, fab, class_map=cm, cameras=["side"])


def test_unmapped_instances_are_counted_never_dropped(tmp_path):
    fab = make_ocid_tree(tmp_path)
    r = _reader(tmp_path, fab, class_map={TABLE: {3: "mug", 4: "teapot"}})
    list(r)
    # TABLE frame 1: 4 = teapot (unknown name); FLOOR frames: 2 (twice) and 3 have no class
    assert r.skips.by_reason == {"unknown_class": 4}
    with pytest.raises(DatasetError, match="strict mode"):
        list(_reader(tmp_path, fab, class_map={TABLE: {3: "mug", 4: "teapot"}}, strict=True))
    ok = _reader(tmp_path, fab, class_map={TABLE: {3: "mug", 4: "teapot"}}, aliases={"teapot": "mug"},
                 sequences=[TABLE])
    assert [f.instances for f in ok] == [{3: "mug"}, {3: "mug", 4: "mug"}] and ok.skips.total == 0


def test_class_map_files_and_ocid_ref(tmp_path):
    fab = make_ocid_tree(tmp_path / "ocid")
    (tmp_path / "map.json").write_text(json.dumps({TABLE: {"3": "mug", "4": "bowl"}}))
    (tmp_path / "map.yaml").write_text(f"{FLOOR}:\n  2: tomato_soup\n  3: bowl\n")
    assert load_class_map(tmp_path / "map.json") == {TABLE: {3: "mug", 4: "bowl"}}
    ref = [
        {"scene_path": f"{TABLE}/rgb/result_2018-08-21-10-00-01.png", "sub_dataset": "YCB10", "scene_instance_id": 3,
         "class": "mug", "sentence": "the red mug"},
        {"scene_path": "table/top/cuboid/seq01/rgb/x.png", "sub_dataset": "YCB10", "scene_instance_id": 4,
         "class": "bowl"},
        {"scene_path": f"{TABLE}/rgb/other.png", "sub_dataset": "YCB10", "scene_instance_id": 3, "class": "mug"},
    ]
    (tmp_path / "ref.json").write_text(json.dumps({str(i): e for i, e in enumerate(ref)}))
    assert parse_ocid_ref(tmp_path / "ref.json") == {TABLE: {3: "mug", 4: "bowl"}}
    assert parse_ocid_ref(tmp_path / "ref.json", id_offset=1) == {TABLE: {4: "mug", 5: "bowl"}}
    r = OCIDReader(tmp_path / "ocid", intrinsics=fab["intrinsics"], ocid_ref=tmp_path / "ref.json",
                   class_map=tmp_path / "map.yaml")
    assert [f.instances for f in r][2:] == [{3: "mug"}, {3: "mug", 4: "bowl"}]
    assert r.skips.total == 0
    assert {"ref.json", "map.yaml"} <= {p.name for p in r._extra_files()}
    # side files outside the dataset root (the README's layout) enter the manifest by their absolute paths
    names = {row[0] for row in r.shared_manifest()}
    assert {str((tmp_path / "ref.json").resolve()), str((tmp_path / "map.yaml").resolve())} <= names


@pytest.mark.parametrize("content, match", [
    ("{not json", "malformed JSON"),
    (json.dumps([{"scene_path": "YCB10/x/seq01/rgb/a.png", "class": "mug"}]), "lacks"),
    (json.dumps([{"scene_path": "YCB10/x/rgb/a.png", "scene_instance_id": 1, "class": "mug"}]), "no seqNN"),
    (json.dumps([{"scene_path": "YCB10/x/seq01/a.png", "scene_instance_id": 1, "class": "mug"},
                 {"scene_path": "YCB10/x/seq01/b.png", "scene_instance_id": 1, "class": "bowl"}]), "both"),
    (json.dumps("text"), "expected a JSON list"),
])
def test_malformed_ocid_ref(tmp_path, content, match):
    (tmp_path / "ref.json").write_text(content)
    with pytest.raises(DatasetError, match=match) as e:
        parse_ocid_ref(tmp_path / "ref.json")
    assert e.value.path.endswith("ref.json")


def test_malformed_class_map(tmp_path):
    (tmp_path / "m.yaml").write_text("seq01: {one: mug}\n")
    with pytest.raises(DatasetError, match="not an integer"):
        load_class_map(tmp_path / "m.yaml")
    (tmp_path / "m.yaml").write_text("seq01: [mug\n")
    with pytest.raises(DatasetError, match="malformed YAML"):
        load_class_map(tmp_path / "m.yaml")


def test_no_class_source_is_a_config_error(tmp_path):
    make_ocid_tree(tmp_path)
    with pytest.raises(ConfigError, match="class_map"):
        OCIDReader(tmp_path)


def test_points_from_depth_and_intrinsics(tmp_path):
    K = Intrinsics(55.0, 57.0, 30.0, 22.0, 64, 48)
    fab = make_ocid_tree(tmp_path, intrinsics=K, pcd=None)
    r = OCIDReader(tmp_path, class_map=CLASSES, intrinsics=K.to_dict())
    f = r.load(r.frame_ids()[0])
    assert f.points is None and f.intrinsics == K
    with pytest.raises(DatasetError, match="pcd"):
        OCIDReader(tmp_path, class_map=CLASSES, intrinsics=K, points_from="pcd")
    with pytest.raises(ConfigError, match="fit_intrinsics"):
        OCIDReader(tmp_path, class_map=CLASSES, points_from="depth", fit_intrinsics=True)
    assert fab["intrinsics"] == K


def test_fit_intrinsics_recovers_the_camera(tmp_path):
    K = Intrinsics(55.0, 57.0, 30.0, 22.0, 64, 48)
    fab = make_ocid_tree(tmp_path, intrinsics=K, pcd="binary")
    # the reader starts from a wrong default camera of the right size and fits the real one per frame
    r = OCIDReader(tmp_path, class_map=CLASSES, intrinsics=small_intrinsics(64, 48), fit_intrinsics=True)
    f = r.load(r.frame_ids()[0])
    assert f.tags["intrinsics_fitted"]
    got = f.intrinsics
    assert np.allclose([got.fx, got.fy, got.cx, got.cy], [55, 57, 30, 22], atol=1e-3)
    assert fit_intrinsics(np.full((4, 4, 3), np.nan, np.float32)) is None
    assert len(fab["frame_ids"]) == 4


def test_missing_and_corrupt_files(tmp_path):
    fab = make_ocid_tree(tmp_path)
    seq = tmp_path / TABLE
    stem = "result_2018-08-21-10-00-01"
    (seq / "label" / f"{stem}.png").unlink()
    with pytest.raises(DatasetError, match="missing sibling") as e:
        _reader(tmp_path, fab)
    assert e.value.path.endswith(f"label/{stem}.png")
    write_u16_png(seq / "label" / f"{stem}.png", np.zeros((48, 64)))
    corrupt(seq / "rgb" / f"{stem}.png")
    (seq / "pcd" / "result_2018-08-21-10-00-00.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
                                                                  b"TYPE F F F\nWIDTH 64\nHEIGHT 48\nDATA binary\n\0\0")
    r = _reader(tmp_path, fab)
    assert len(list(r)) == 2
    # each corrupt frame counts once per object it shows (frame i shows i + 1 objects)
    assert r.skips.by_reason == {"corrupt_input": 3}
    with pytest.raises(FrameDecodeError, match="truncated"):
        r.load(f"{TABLE}/result_2018-08-21-10-00-00")
    (seq / "extra").mkdir()  # third-party folders inside a sequence are ignored
    import shutil

    shutil.rmtree(seq / "depth")
    with pytest.raises(DatasetError, match="missing; every OCID sequence") as e:
        _reader(tmp_path, fab)
    assert e.value.path.endswith("seq01/depth")
    with pytest.raises(DatasetError, match="no OCID subset"):
        _reader(tmp_path / "YCB10", fab)


def test_swap_rb(tmp_path):
    fab = make_ocid_tree(tmp_path, frames=1)
    fid = fab["frame_ids"][0]
    a = _reader(tmp_path, fab).load(fid)
    b = _reader(tmp_path, fab, swap_rb=True).load(fid)
    assert np.array_equal(a.rgb, b.rgb[:, :, ::-1])


# -- PCD --------------------------------------------------------------------------------------------------------------
def _cloud(rng, n):
    pts = rng.normal(size=(n, 3)).astype(np.float32)
    pts[::5] = np.nan
    rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    return pts, rgb, rng.integers(0, 40, size=n).astype(np.uint32)


@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_pcd_round_trip_keeps_nans_and_fields(tmp_path, rng, data):
    pts, rgb, lab = _cloud(rng, 12)
    write_pcd(tmp_path / "c.pcd", {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "rgb": pack_rgb(rgb),
                                   "label": lab}, 4, 3, data=data)
    h, f = read_pcd(tmp_path / "c.pcd")
    assert (h.width, h.height, h.points, h.data, h.fields) == (4, 3, 12, data, ("x", "y", "z", "rgb", "label"))
    assert np.array_equal(np.stack([f["x"], f["y"], f["z"]], 1), pts, equal_nan=True)
    assert np.array_equal(unpack_rgb(f["rgb"]), rgb) and np.array_equal(f["label"], lab)
    org = read_organized_points(tmp_path / "c.pcd", (3, 4))
    assert np.array_equal(org.reshape(-1, 3), pts, equal_nan=True)
    with pytest.raises(FrameDecodeError, match="expected an organised 5 x 3"):
        read_organized_points(tmp_path / "c.pcd", (3, 5))


def test_pcd_binary_compressed_through_open3d(tmp_path, rng):
    import open3d as o3d

    pts = rng.random((12, 3))
    pts[3] = np.nan
    o3d.io.write_point_cloud(str(tmp_path / "c.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)),
                             compressed=True)
    assert read_pcd_header(tmp_path / "c.pcd").data == "binary_compressed"
    org = read_organized_points(tmp_path / "c.pcd", (3, 4))  # flat cloud, POINTS = H * W
    assert np.allclose(org.reshape(-1, 3), pts.astype(np.float32), equal_nan=True)


@pytest.mark.parametrize("text, match", [
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nDATA ascii\n1 2 3\n", "same length"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 1\nDATA ascii\n1 2 3\n", "body has 3"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nDATA ascii\n1 2 abc\n", "non-numeric"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nDATA zip\n", "DATA 'zip'"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nPOINTS 2\nDATA ascii\n", "POINTS 2"),
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 3 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nDATA ascii\n1 2 3\n", "unsupported"),
    (b"VERSION 0.7\nFIELDS x\nCOLOUR red\n", "unknown PCD header line"),
    (b"VERSION 0.7\nFIELDS x y z\n", "lacks"),
    (b"\xff\xfe\x00garbage\n", "not ASCII"),
])
def test_malformed_pcd(tmp_path, text, match):
    (tmp_path / "bad.pcd").write_bytes(text)
    with pytest.raises(FrameDecodeError, match=match) as e:
        read_pcd(tmp_path / "bad.pcd")
    assert e.value.path.endswith("bad.pcd")


def test_pcd_without_xyz(tmp_path):
    write_pcd(tmp_path / "c.pcd", {"label": np.zeros(4, np.uint32)}, 2, 2)
    with pytest.raises(FrameDecodeError, match="expected x y z"):
        read_organized_points(tmp_path / "c.pcd", (2, 2))
