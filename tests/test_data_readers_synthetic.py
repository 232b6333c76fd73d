"""Synthetic view library reader (docs/FORMATS.md) on a fabricated library of ray-cast boxes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fabricate import camera_pose, corrupt, make_synthetic_library, write_u8_png
from thor2exp.camera import Intrinsics
from thor2exp.data.frames import FrameDecodeError
from thor2exp.data.synthetic import SyntheticLibrary, view_paths
from thor2exp.data.viewsets import view_set
from thor2exp.errors import ConfigError, DatasetError


@pytest.fixture
def lib_root(tmp_path):
    make_synthetic_library(tmp_path)
    return tmp_path


def test_library_metadata(lib_root):
    lib = SyntheticLibrary(lib_root)
    assert lib.classes == ("red_box", "blue_slab") and [o.class_id for o in lib.objects] == [0, 1]
    assert lib.intrinsics == Intrinsics.from_hfov(80, 60, 40.0)
    assert lib.depth_scale == 10000 and lib.azimuths == (0, 90, 180, 270) and lib.polars == (40, 90, 140)
    assert lib.camera["radius_m"] == 1.5 and lib.objects[0].hpr_deg == (0.0, 0.0, 0.0)


def test_view_sets_and_order_on_the_library_grid(lib_root):
    lib = SyntheticLibrary(lib_root)
    front, side, top = lib.view_set("front"), lib.view_set("side"), lib.view_set("top")
    assert (front.azimuths, front.polars) == ((0, 180), (40, 90, 140))
    assert (side.azimuths, side.polars) == ((90, 270), (40, 90, 140))
    assert (top.azimuths, top.polars) == ((0, 90, 180, 270), (40, 140))
    keys = lib.view_keys("front")
    assert keys[:3] == [("red_box", 0, 40), ("red_box", 180, 40), ("red_box", 0, 90)] and len(keys) == 12
    assert lib.view_keys("all", objects=["blue_slab"])[0] == ("blue_slab", 0, 40)
    samples = lib.sample_keys("side")
    assert len(samples) == 2 * 6 * 4 and samples[:2] == [("red_box", 90, 40, 0), ("red_box", 90, 40, 1)]
    ref = lib.view_set("all", order="reference")
    assert sorted(ref.azimuths) == list(lib.azimuths) and sorted(ref.polars) == list(lib.polars)
    with pytest.raises(ConfigError, match="did not render"):
        lib.view_set(view_set("front"))  # the full 5° set is not on this coarse grid


def test_reference_order_on_a_library_without_poles(tmp_path):
    # The renderer leaves out b = 0, 5, 175, 180; the library re-adds the poles to the candidate grid, so the
    # CPython set order equals the reference trainer's, restricted to the rendered polars.
    polars = tuple(range(10, 175, 5))
    make_synthetic_library(tmp_path, objects=(("a", (0.05, 0.05, 0.05), (9, 9, 9)),), azimuths=(0, 5), polars=polars,
                           size=(8, 6))
    lib = SyntheticLibrary(tmp_path)
    expected = view_set("top", order="reference").polars
    assert lib.view_set("top", order="reference").polars == expected
    assert lib.view_set("all", order="reference").polars == view_set("all", order="reference").polars


def test_views_back_project_onto_the_box(lib_root):
    lib = SyntheticLibrary(lib_root)
    he = np.array([0.10, 0.06, 0.04])
    n = 0
    for v in lib.views("all", objects=["red_box"]):
        assert v.rgb.shape == (60, 80, 3) and v.depth_m.dtype == np.float32 and v.class_id == 0
        assert np.all(v.rgb[v.mask] == (200, 30, 30)) and np.all(v.rgb[~v.mask] == 0)
        r, c = np.nonzero(v.mask)
        pts_cam = v.intrinsics.backproject(r, c, v.depth_m[r, c])
        pos, R = camera_pose(v.azimuth, v.polar)
        pts_w = pts_cam @ R.T + pos
        # every pixel lies on the box surface: inside the box, and on at least one face (depth quantised 0.1 mm)
        assert np.all(np.abs(pts_w) <= he + 2e-3)
        assert np.all(np.min(np.abs(np.abs(pts_w) - he), axis=1) < 2e-3)
        n += 1
    assert n == 12


def test_manifest_counts_every_selected_file(lib_root):
    lib = SyntheticLibrary(lib_root)
    m = lib.manifest()
    assert len(m) == 1 + 2 + 2 * 2 * 12 and m[0][0] == "library.json"
    assert len(lib.manifest(objects=["red_box"], view_set="front")) == 1 + 1 + 2 * 6


def test_accepts_renderer_extras(lib_root):
    meta = json.loads((lib_root / "library.json").read_text())
    meta["generator"] = {"render_key": "abc"}
    meta["background_rgb"] = [0, 0, 0]
    meta["objects"][0]["category"] = "procedural"
    meta["objects"][1]["class"] = "slab"
    (lib_root / "library.json").write_text(json.dumps(meta))
    assert SyntheticLibrary(lib_root).classes == ("red_box", "slab")


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.update(format="other"), "format"),
    (lambda m: m.update(version=2), "version"),
    (lambda m: m.pop("depth_scale"), "depth_scale"),
    (lambda m: m["camera"].pop("fx"), "camera"),
    (lambda m: m.update(depth_scale=0), "depth_scale"),
    (lambda m: m.update(azimuths_deg=[0, 7.5]), "whole degrees"),
    (lambda m: m.update(polars_deg=[190]), "out of range"),
    (lambda m: m["objects"][1].update(class_id=5), "class id must equal"),
    (lambda m: m["objects"][1].update(name="red_box"), "duplicate"),
    (lambda m: m["objects"][1].update(name="../x"), "valid folder name"),
    (lambda m: m["objects"][0].update(hpr_deg=[1, 2]), "hpr_deg"),
    (lambda m: m.update(objects=[]), "non-empty"),
])
def test_malformed_library_json(lib_root, edit, match):
    meta = json.loads((lib_root / "library.json").read_text())
    edit(meta)
    (lib_root / "library.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=match) as e:
        SyntheticLibrary(lib_root)
    assert e.value.path.endswith("library.json")


def test_missing_files_and_folders(tmp_path, lib_root):
    with pytest.raises(DatasetError, match="folder is missing"):
        SyntheticLibrary(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="missing; expected the library manifest"):
        SyntheticLibrary(tmp_path / "empty")
    (lib_root / "library.json").write_text("{")
    with pytest.raises(DatasetError, match="malformed JSON"):
        SyntheticLibrary(lib_root)


def test_incomplete_object(tmp_path):
    make_synthetic_library(tmp_path, complete=False)
    with pytest.raises(DatasetError, match="did not finish") as e:
        SyntheticLibrary(tmp_path)
    assert e.value.path.endswith("views/red_box/COMPLETE")
    lib = SyntheticLibrary(tmp_path, require_complete=False)
    rgb_p, _ = view_paths(tmp_path, "blue_slab", 90, 140)
    rgb_p.unlink()
    with pytest.raises(DatasetError, match="missing view file") as e:
        lib.load_view("blue_slab", 90, 140)
    assert e.value.path == str(rgb_p)
    with pytest.raises(DatasetError, match="missing view file"):
        SyntheticLibrary(tmp_path, require_complete=False, check_files=True)
    import shutil

    shutil.rmtree(tmp_path / "views" / "blue_slab")
    with pytest.raises(DatasetError, match="missing view folder"):
        SyntheticLibrary(tmp_path, require_complete=False)


def test_corrupt_and_wrong_views(lib_root):
    lib = SyntheticLibrary(lib_root)
    rgb_p, depth_p = view_paths(lib_root, "red_box", 0, 90)
    good_rgb = rgb_p.read_bytes()
    corrupt(rgb_p)
    with pytest.raises(FrameDecodeError, match="cannot be decoded") as e:
        lib.load_view("red_box", 0, 90)
    assert e.value.path == str(rgb_p)
    rgb_p.write_bytes(good_rgb)
    write_u8_png(depth_p, np.zeros((60, 80)))  # 8-bit depth
    with pytest.raises(FrameDecodeError, match="uint16") as e:
        lib.load_view("red_box", 0, 90)
    assert e.value.path == str(depth_p)
    write_u8_png(rgb_p, np.zeros((60, 70)))  # grey and the wrong size
    with pytest.raises(FrameDecodeError, match="expected \\(H, W, 3\\)"):
        lib.load_view("red_box", 0, 90)
    write_u8_png(rgb_p, np.zeros((60, 70, 3)))
    with pytest.raises(FrameDecodeError, match="expected 80x60"):
        lib.load_view("red_box", 0, 90)
    with pytest.raises(ConfigError, match="not in the library"):
        lib.load_view("green", 0, 90)
    with pytest.raises(ConfigError, match="grid"):
        lib.load_view("red_box", 45, 90)
