"""UW-IS Occluded / generated scenes reader on fabricated trees (spec §6.1, §7; docs/FORMATS.md)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from fabricate import corrupt, make_uwis_tree, small_intrinsics, write_u16_png, write_u8_png
from thor2exp.camera import Intrinsics
from thor2exp.data.frames import FrameDecodeError
from thor2exp.data.uwis import (UWIS_CLASSES, UWIS_NEVER_EVALUATED, UWIS_VIDEO_TABLE, UWISReader, decode_video,
                                select_videos)
from thor2exp.errors import ConfigError, DatasetError

# The spec §7 table, transcribed row by row (light, level, kitchen ids, food ids, tools ids).
SPEC_TABLE = """
1 1 41,42,176,177 32,33,167,168 50,51,185,186
1 2 44,45,179,180 35,36,170,171 53,54,188,189
1 3 46,48,182,183 38,39,173,174 56,57,191,192
2 1 68,69,203,204 77,78,212,213 59,60,194,195
2 2 71,72,206,207 80,81,215,216 62,63,197,198
2 3 74,75,209,210 83,84,218,219 65,66,200,201
"""

SMALL = dict(size=(64, 48), dataset_yaml={"format": "thor2exp.scenes", "version": 1,
                                           "classes": ["mug", "bowl", "red_box"],
                                           "ignored_classes": ["ice_cream"],
                                           "intrinsics": small_intrinsics(64, 48).to_dict(),
                                           "generator": {"seed": 3}})


def _spec_rows():
    for line in SPEC_TABLE.strip().splitlines():
        light, level, *cells = line.split()
        for category, ids in zip(("kitchen", "food", "tools"), cells):
            for vid in map(int, ids.split(",")):
                yield vid, int(light), int(level), category


def test_condition_decoding_for_every_video_of_the_table():
    rows = list(_spec_rows())
    assert len(rows) == 72 and len({r[0] for r in rows}) == 72 and 47 not in {r[0] for r in rows}
    for vid, light, level, category in rows:
        c = decode_video(vid)
        assert (c.video, c.light, c.occlusion, c.category) == (vid, light, level, category)
        assert c.environment == ("warehouse" if vid < 167 else "lounge")
        assert c.occlusion_name == {1: "none", 2: "low", 3: "high"}[level]
    assert sorted(UWIS_VIDEO_TABLE) == sorted(r[0] for r in rows)
    with pytest.raises(ConfigError, match="47"):
        decode_video(47)


def test_select_videos_filters():
    assert len(select_videos()) == 72
    assert len(select_videos(environments=["warehouse"])) == 36
    assert select_videos(lights=[1], occlusions=["high"], categories=["kitchen"]) == [46, 48, 182, 183]
    assert select_videos(occlusions=["level2"], categories="food", environments="lounge", lights=2) == [215, 216]
    each = [len(select_videos(lights=[l], occlusions=[o], categories=[c], environments=[e]))
            for l in (1, 2) for o in (1, 2, 3) for c in ("kitchen", "food", "tools") for e in ("warehouse", "lounge")]
    assert each == [2] * 36
    with pytest.raises(ConfigError, match="environments"):
        select_videos(environments=["garage"])
    with pytest.raises(ConfigError, match="occlusions"):
        select_videos(occlusions=[4])


def test_real_layout_defaults(tmp_path):
    fab = make_uwis_tree(tmp_path, videos=(176, 41), frames=2)
    r = UWISReader(tmp_path)
    assert r.classes == UWIS_CLASSES and len(r.classes) == 17
    assert r.class_map.ignored == UWIS_NEVER_EVALUATED
    assert r.intrinsics == Intrinsics.uwis() and not r.generated
    assert r.frame_ids() == ["41/000000", "41/000001", "176/000000", "176/000001"]
    assert len(r) == 4 and 41 not in r.missing_videos and len(r.missing_videos) == 70
    frames = list(r)
    assert [f.frame_id for f in frames] == r.frame_ids()
    for f in frames:
        rgb, depth, labels = fab["arrays"][f.frame_id]
        assert f.rgb.dtype == np.uint8 and f.rgb.shape == (720, 1280, 3) and np.array_equal(f.rgb, rgb)
        assert f.depth_m.dtype == np.float32 and np.array_equal(f.depth_m, (depth / 1000.0).astype(np.float32))
        assert f.depth_m[0, 0] == 0  # invalid stays 0
        assert f.labels.dtype == np.int32 and np.array_equal(f.labels, labels)
        assert f.instances == {1: "mug", 2: "bowl"} and f.ignored == {3: "ice_cream"}
        assert f.source_names == {1: "mug", 2: "bowl", 3: "ice_cream"} and f.skipped == ()
        assert f.points is None and f.intrinsics == Intrinsics.uwis()
    t = frames[2].tags
    assert t == {"dataset": "uwis", "frame": "000000", "generated": False, "video": 176, "environment": "lounge",
                 "light": 1, "occlusion_level": 1, "occlusion": "none", "category": "kitchen"}
    assert r.skips.total == 0 and "0" in r.report()


def test_rgb_is_returned_in_rgb_order(tmp_path):
    from PIL import Image

    fab = make_uwis_tree(tmp_path, videos=(41,), frames=1, **SMALL)
    # Rewrite the colour image with PIL (an independent PNG writer that stores R, G, B).
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 250, 120, 5
    Image.fromarray(rgb, "RGB").save(tmp_path / "41" / "images" / "000000_rgb.png")
    f = UWISReader(tmp_path).load("41/000000")
    assert tuple(f.rgb[0, 0]) == (250, 120, 5)
    assert fab["frame_ids"] == ["41/000000"]


def test_dataset_yaml_sets_classes_and_intrinsics(tmp_path):
    make_uwis_tree(tmp_path, videos=(41, 203), frames=1, objects=(("mug", 1), ("red_box", 2), ("ice_cream", 5)),
                   **SMALL)
    r = UWISReader(tmp_path)
    assert r.generated and r.classes == ("mug", "bowl", "red_box") and r.intrinsics == small_intrinsics(64, 48)
    f = r.load("203/000000")
    assert f.instances == {1: "mug", 2: "red_box"} and f.ignored == {5: "ice_cream"} and f.tags["generated"]
    assert f.tags["light"] == 2 and f.tags["category"] == "kitchen" and f.tags["environment"] == "lounge"
    # explicit arguments win over dataset.yaml
    r2 = UWISReader(tmp_path, classes=["red_box", "mug"], ignored=["ice_cream"])
    assert r2.classes == ("red_box", "mug") and r2.class_map.id("mug") == 1


def test_filters_select_videos(tmp_path):
    make_uwis_tree(tmp_path, videos=(41, 46, 176, 69), frames=1, **SMALL)
    assert [f.split("/")[0] for f in UWISReader(tmp_path, environments=["warehouse"]).frame_ids()] == ["41", "46", "69"]
    assert UWISReader(tmp_path, occlusions=["high"]).frame_ids() == ["46/000000"]
    assert UWISReader(tmp_path, lights=[2]).frame_ids() == ["69/000000"]
    assert UWISReader(tmp_path, videos=[176, 41]).frame_ids() == ["41/000000", "176/000000"]
    assert UWISReader(tmp_path, categories=["kitchen"], environments="lounge").frame_ids() == ["176/000000"]
    with pytest.raises(DatasetError, match="no uwis frames"):
        UWISReader(tmp_path, categories=["tools"])
    with pytest.raises(ConfigError, match="not one of the 72"):
        UWISReader(tmp_path, videos=[999])
    with pytest.raises(DatasetError, match="missing video"):
        UWISReader(tmp_path, environments=["warehouse"], lights=[1], occlusions=[1], require_all=True)


def test_reference_frame_order_and_unlisted_folders(tmp_path):
    make_uwis_tree(tmp_path, videos=(41,), fids=["2", "10", "1"], **SMALL)
    (tmp_path / "999" / "images").mkdir(parents=True)
    (tmp_path / "temp").mkdir()
    r = UWISReader(tmp_path)
    # sorted(glob('*.yaml')): '10_poses.yaml' < '1_poses.yaml' < '2_poses.yaml'
    assert r.frame_ids() == ["41/10", "41/1", "41/2"]
    assert r.unlisted == ["999", "temp"]


def test_manifest_lists_every_input_and_tracks_changes(tmp_path):
    make_uwis_tree(tmp_path, videos=(41,), frames=2, **SMALL)
    r = UWISReader(tmp_path)
    m = r.manifest()
    assert [x[0] for x in m] == sorted(["dataset.yaml"] + [f"41/images/00000{i}_{s}" for i in (0, 1) for s in
                                                          ("rgb.png", "depth.png", "labels.png", "poses.yaml")])
    (tmp_path / "41" / "images" / "000001_poses.yaml").write_text("mug: {label: 1}\n")
    assert UWISReader(tmp_path).manifest() != m


def test_deterministic_repeat(tmp_path):
    make_uwis_tree(tmp_path, videos=(41,), frames=2, **SMALL)
    a, b = list(UWISReader(tmp_path)), list(UWISReader(tmp_path))
    for x, y in zip(a, b):
        assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth_m, y.depth_m) and x.instances == y.instances


# -- bad input ----------------------------------------------------------------------------------------------------
def test_missing_root_and_images_folder(tmp_path):
    with pytest.raises(DatasetError, match="root folder is missing") as e:
        UWISReader(tmp_path / "nowhere")
    assert "nowhere" in str(e.value)
    (tmp_path / "41").mkdir()
    with pytest.raises(DatasetError, match="images") as e:
        UWISReader(tmp_path)
    assert e.value.path.endswith("41/images")


def test_missing_sibling_file_is_named(tmp_path):
    make_uwis_tree(tmp_path, videos=(41,), frames=2, **SMALL)
    (tmp_path / "41" / "images" / "000001_depth.png").unlink()
    with pytest.raises(DatasetError, match="missing sibling file of frame 000001") as e:
        UWISReader(tmp_path)
    assert e.value.path.endswith("41/images/000001_depth.png")


def _corrupt_case(tmp_path, what):
    images = tmp_path / "41" / "images"
    if what == "corrupt_png":
        corrupt(images / "000001_rgb.png")
    elif what == "labels_dtype":
        write_u16_png(images / "000001_labels.png", np.ones((48, 64)))
    elif what == "depth_dtype":
        write_u8_png(images / "000001_depth.png", np.ones((48, 64)))
    elif what == "shape":
        write_u8_png(images / "000001_labels.png", np.ones((40, 64)))
    elif what == "poses_yaml":
        (images / "000001_poses.yaml").write_text("mug: {label: 1\nbowl: [")
    elif what == "poses_label":
        (images / "000001_poses.yaml").write_text("mug: {label: one}\n")
    elif what in ("jpeg_rgb", "jpeg_labels"):  # JPEG bytes under the layout's .png names (imageio: refused)
        import cv2

        name = "000001_rgb.png" if what == "jpeg_rgb" else "000001_labels.png"
        img = cv2.imread(str(images / name), cv2.IMREAD_UNCHANGED)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 100])
        assert ok and buf.tobytes()[:3] == b"\xff\xd8\xff"
        (images / name).write_bytes(buf.tobytes())
    return images


@pytest.mark.parametrize("what, match, n_counted", [
    ("corrupt_png", "cannot be decoded", 2),
    ("labels_dtype", "expected a single-channel uint8", 2),
    ("depth_dtype", "expected a single-channel uint16", 2),
    ("shape", "expected 64x48", 2),
    ("poses_yaml", "malformed YAML", 1),
    ("poses_label", "expected an integer", 1),
    ("jpeg_rgb", "000001_rgb.png: holds JPEG data under a .png name", 2),
    ("jpeg_labels", "000001_labels.png: holds JPEG data under a .png name", 2),
])
def test_corrupt_frame_is_counted_or_raised(tmp_path, what, match, n_counted):
    make_uwis_tree(tmp_path, videos=(41,), frames=2, **SMALL)
    _corrupt_case(tmp_path, what)
    r = UWISReader(tmp_path)
    frames = list(r)
    assert [f.frame_id for f in frames] == ["41/000000"]
    # counted once per evaluated object of the frame (mug, bowl) when poses.yaml is readable
    assert r.skips.by_reason == {"corrupt_input": n_counted}
    assert match in r.skips.examples["corrupt_input"]
    with pytest.raises(FrameDecodeError, match=match):
        r.load("41/000001")
    with pytest.raises(DatasetError, match=match):
        list(UWISReader(tmp_path, strict=True))


def test_empty_mask_and_unknown_class_are_counted(tmp_path):
    make_uwis_tree(tmp_path, videos=(41,), frames=1, objects=(("mug", 1), ("teapot", 2), ("bowl", 3)), **SMALL)
    images = tmp_path / "41" / "images"
    poses = yaml.safe_load((images / "000000_poses.yaml").read_text())
    poses["red_box"] = {"label": 9}  # annotated, but no pixel
    del poses["bowl"]  # pixels of label 3 without an annotation
    (images / "000000_poses.yaml").write_text(yaml.safe_dump(poses))
    r = UWISReader(tmp_path)
    f = next(iter(r))
    assert f.instances == {1: "mug"}
    assert sorted(s.reason for s in f.skipped) == ["empty_mask", "unknown_class", "unknown_class"]
    assert r.skips.by_reason == {"empty_mask": 1, "unknown_class": 2}
    assert "teapot" in r.skips.examples["unknown_class"]
    # an alias makes the unknown name a model class
    f2 = UWISReader(tmp_path, aliases={"teapot": "bowl"}).load("41/000000")
    assert f2.instances == {1: "mug", 2: "bowl"}
    with pytest.raises(DatasetError, match="teapot.*strict mode") as e:
        UWISReader(tmp_path, strict=True).load("41/000000")
    assert e.value.path.endswith("000000_poses.yaml")
    with pytest.raises(DatasetError, match="no pixel") as e:
        UWISReader(tmp_path, strict=True, aliases={"teapot": "bowl"}).load("41/000000")
    assert e.value.path.endswith("000000_labels.png")


@pytest.mark.parametrize("text, match", [
    ("classes: [mug, bowl\n", "malformed YAML"),
    ("classes: [mug]\ncolour: red\n", "unknown key"),
    ("classes: mug\n", "list of class names"),
    ("intrinsics: {fx: 1}\n", "intrinsics"),
    ("depth_units_per_m: -3\n", "depth_units_per_m"),
    ("- a\n- b\n", "expected a mapping"),
])
def test_malformed_dataset_yaml(tmp_path, text, match):
    make_uwis_tree(tmp_path, videos=(41,), frames=1)
    (tmp_path / "dataset.yaml").write_text(text)
    with pytest.raises(DatasetError, match=match) as e:
        UWISReader(tmp_path)
    assert e.value.path.endswith("dataset.yaml")


def test_generated_duplicates_use_the_class_key(tmp_path):
    make_uwis_tree(tmp_path, videos=(41,), frames=1, objects=(("mug", 1), ("bowl", 2)), **SMALL)
    p = tmp_path / "41" / "images" / "000000_poses.yaml"
    p.write_text(yaml.safe_dump({"mug": {"label": 1, "class": "mug", "visible_fraction": 0.4},
                                 "mug_2": {"label": 2, "class": "mug", "occlusion": 2}}))
    f = UWISReader(tmp_path).load("41/000000")
    assert f.instances == {1: "mug", 2: "mug"} and f.skipped == ()
    p.write_text(yaml.safe_dump({"mug": {"label": 1, "class": 3}}))
    with pytest.raises(FrameDecodeError, match="expected a class name"):
        UWISReader(tmp_path).load("41/000000")


def test_unknown_frame_id(tmp_path):
    make_uwis_tree(tmp_path, videos=(41,), frames=1, **SMALL)
    with pytest.raises(DatasetError, match="unknown frame id"):
        UWISReader(tmp_path).load("41/999999")


def _frame_arrays_equal(a, b) -> bool:
    return all(x.dtype == y.dtype and np.array_equal(x, y) for x, y in
               ((a.rgb, b.rgb), (a.depth_m, b.depth_m), (a.labels, b.labels))) and \
        (a.instances, a.ignored, a.source_names, a.tags, [str(s) for s in a.skipped]) == \
        (b.instances, b.ignored, b.source_names, b.tags, [str(s) for s in b.skipped])


def test_threaded_decode_gives_the_same_frames(tmp_path):
    make_uwis_tree(tmp_path, videos=(41, 167), frames=3, **SMALL)
    one, two = UWISReader(tmp_path, decode_threads=1), UWISReader(tmp_path)
    assert two.decode_threads == 2
    for fid in one.frame_ids():
        a, b = one.load(fid), two.load(fid)
        assert _frame_arrays_equal(a, b)
        assert b.labels.dtype == np.int32 and b.depth_m.dtype == np.float32 and b.rgb.flags.c_contiguous
    with pytest.raises(ConfigError, match="decode_threads"):
        UWISReader(tmp_path, decode_threads=0)


@pytest.mark.parametrize("threads", [1, 2])
def test_errors_keep_the_serial_order_with_threads(tmp_path, threads):
    """With the colour PNG on its own thread, a frame whose colour AND depth files are corrupt still names the
    colour file (the first one read in order), and a corrupt depth file alone names the depth file."""
    make_uwis_tree(tmp_path, videos=(41,), frames=2, **SMALL)
    images = tmp_path / "41" / "images"
    corrupt(images / "000001_depth.png")
    r = UWISReader(tmp_path, decode_threads=threads)
    with pytest.raises(FrameDecodeError, match="000001_depth.png"):
        r.load("41/000001")
    corrupt(images / "000001_rgb.png")
    with pytest.raises(FrameDecodeError, match="000001_rgb.png"):
        r.load("41/000001")
    assert [f.frame_id for f in r] == ["41/000000"]


# -- the poses.yaml fast path ------------------------------------------------------------------------------------

def _label_class(doc):
    return {k: {f: v[f] for f in ("label", "class") if f in v} for k, v in doc.items()}


_NAMES = st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True)
_FIELD_NAMES = st.from_regex(r"[a-z][a-z_]{0,6}", fullmatch=True).filter(lambda k: k not in ("label", "class"))
_FIELDS = st.dictionaries(_FIELD_NAMES,
                          st.one_of(st.floats(allow_nan=False, width=32), st.integers(), st.text(max_size=6),
                                    st.lists(st.lists(st.floats(-2, 2, width=32), min_size=4, max_size=4), max_size=4),
                                    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)),
                          max_size=4)


@settings(max_examples=150, deadline=None)
@given(entries=st.dictionaries(_NAMES, st.tuples(st.integers(0, 300), st.one_of(st.none(), _NAMES), _FIELDS),
                               min_size=1, max_size=6),
       flow=st.sampled_from([None, False]), cut=st.integers(0, 400),
       junk=st.sampled_from(["", " ", "x", ":", "- ", "  ", "\n", "  label: 7\n", "#", "'", "{", "0", "yes",
                             "\n  - [1]\n", "\n    9\n"]))
def test_fast_poses_equals_yaml_where_it_answers(entries, flow, cut, junk):
    """Where the fast path answers it gives yaml.safe_load's label / class fields; random edits either keep the
    equality or make it give up (None)."""
    import yaml

    from thor2exp.data.uwis import fast_poses

    doc = {}
    for name, (label, cls, fields) in entries.items():
        e = {"label": label, **({"class": cls} if cls is not None else {}), **fields}
        doc[name] = dict(sorted(e.items(), key=lambda kv: str(kv[0])))  # label / class anywhere among the fields
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=flow, width=200)
    got = fast_poses(text)
    assert got is None or got == _label_class(yaml.safe_load(text))
    edited = text[:cut] + junk + text[cut:]
    got = fast_poses(edited)
    try:
        want = yaml.safe_load(edited)
    except yaml.YAMLError:
        return  # malformed YAML in a field the fast path does not read is not reported by it (documented)
    if got is not None:
        assert isinstance(want, dict) and all(isinstance(v, dict) for v in want.values())
        assert got == _label_class(want)


def test_fast_poses_takes_the_files_our_writer_makes(tmp_path):
    from thor2exp.data.uwis import fast_poses
    from thor2exp.render.uwis_writer import write_uwis_frame

    rng = np.random.default_rng(3)
    poses = {name: {"label": k, "class": name.split("_")[0], "visible_fraction": 0.5, "occlusion": "low",
                    "camera_from_object": rng.normal(size=(4, 4)).round(9).tolist()}
             for k, name in enumerate(("mug", "mug_2", "ball_orange", "cereal_box"), start=1)}
    img = np.zeros((4, 5), np.uint8)
    write_uwis_frame(tmp_path, "000000", np.zeros((4, 5, 3), np.uint8), img.astype(np.uint16), img, poses)
    text = (tmp_path / "000000_poses.yaml").read_text()
    assert fast_poses(text) == {n: {"label": p["label"], "class": p["class"]} for n, p in poses.items()}


def test_fast_poses_gives_up_on_what_yaml_reads_differently():
    from thor2exp.data.uwis import fast_poses

    assert fast_poses("mug:\n  label: 1\n  class: mug\nbowl:\n  label: 2\n") == {
        "mug": {"label": 1, "class": "mug"}, "bowl": {"label": 2}}
    for text in ("mug:\n  label: 1  # one\n",          # comment
                 "mug: {label: 1}\n",                    # flow mapping
                 "'mug':\n  label: 1\n",                 # quoted name
                 "yes:\n  label: 1\n",                   # a name YAML reads as True
                 "mug:\n  label: 1\n  class: null\n",    # class None
                 "mug:\n  label: 012\n",                 # YAML 1.1 octal
                 "mug:\n  label: +1\n",
                 "mug:\n  label: 1\n    2\n",            # a multi-line label: '1 2'
                 "mug:\n  label: 1\n  - 3\n",            # a sequence item after a scalar
                 "mug:\n  label: 1\nmug:\n  label: 2\n", # duplicate name
                 "mug:\n  label: 1\n  label: 2\n",       # duplicate field
                 "mug:\n  pose: [1]\n",                  # no label
                 "mug:\n    label: 1\n  class: mug\n",   # fields at two indentations
                 "  label: 1\n", "", "---\nmug:\n  label: 1\n", "mug:\n\tlabel: 1\n"):
        assert fast_poses(text) is None, text
