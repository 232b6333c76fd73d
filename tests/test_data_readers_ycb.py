"""YCB real-image reader (manifest.yaml) and the seeded x % subset selector."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from fabricate import corrupt, make_ycb_tree, write_u8_png
from thor2exp.data.ycb import YCBRealReader, select_fraction
from thor2exp.errors import ConfigError, DatasetError


def test_reads_every_image(tmp_path):
    fab = make_ycb_tree(tmp_path)
    r = YCBRealReader(tmp_path)
    assert r.frame_ids() == fab["frame_ids"] and len(r) == 8
    for f in r:
        rgb, depth, mask = fab["arrays"][f.frame_id]
        assert np.array_equal(f.rgb, rgb) and np.array_equal(f.depth_m, (depth / 1000).astype(np.float32))
        assert np.array_equal(f.labels, mask.astype(np.int32))
        assert f.instances == {1: "mug" if f.frame_id.startswith("025") else "bowl"}
        assert f.tags["object"] in ("025_mug", "024_bowl") and not f.tags["intrinsics_nominal"]
        assert f.intrinsics.width == 32
    assert r.skips.total == 0
    assert len(r.manifest()) == 1 + 3 * 8


def test_select_fraction_is_seeded_nested_and_rounded():
    ids = {"a": [f"a{i}" for i in range(10)], "b": ["b0", "b1", "b2"], "c": []}
    s20 = select_fraction(ids, 0.2, seed=7)
    assert [len(v) for v in s20.values()] == [2, 1, 0]  # round half up, at least one per non-empty object
    assert select_fraction(ids, 0.2, seed=7) == s20
    s50 = select_fraction(ids, 0.5, seed=7)
    assert all(set(s20[k]) <= set(s50[k]) for k in ids)
    assert select_fraction(ids, 1.0, seed=3) == ids and select_fraction(ids, 0.0, seed=3) == {"a": [], "b": [], "c": []}
    assert any(select_fraction(ids, 0.3, seed=s)["a"] != select_fraction(ids, 0.3, seed=0)["a"] for s in range(1, 5))
    for v, src in zip(s50.values(), ids.values()):
        assert v == [i for i in src if i in v]  # input order kept
    with pytest.raises(ConfigError, match="fraction"):
        select_fraction(ids, 1.5, seed=0)


def test_reader_fraction_and_objects(tmp_path):
    make_ycb_tree(tmp_path)
    r = YCBRealReader(tmp_path, fraction=0.2, seed=1)
    assert [f.split("/")[0] for f in r.frame_ids()] == ["024_bowl", "025_mug"]
    assert set(r.frame_ids()) <= set(YCBRealReader(tmp_path, fraction=0.6, seed=1).frame_ids())
    assert YCBRealReader(tmp_path, objects=["025_mug"]).frame_ids()[0].startswith("025_mug/")
    with pytest.raises(ConfigError, match="objects"):
        YCBRealReader(tmp_path, objects=["999_x"])
    with pytest.raises(DatasetError, match="no ycb_real frames"):
        YCBRealReader(tmp_path, fraction=0.0)


def test_no_depth_no_mask_no_intrinsics(tmp_path):
    make_ycb_tree(tmp_path, depth=False, mask=False)
    m = yaml.safe_load((tmp_path / "manifest.yaml").read_text())
    del m["intrinsics"]
    (tmp_path / "manifest.yaml").write_text(yaml.safe_dump(m))
    f = YCBRealReader(tmp_path).load("025_mug/NP1_0")
    assert np.all(f.depth_m == 0) and np.all(f.labels == 1) and f.tags["intrinsics_nominal"]
    assert not f.tags["has_depth"] and (f.intrinsics.width, f.intrinsics.height) == (32, 24)


def test_unknown_class_and_empty_mask_are_counted(tmp_path):
    make_ycb_tree(tmp_path, objects=(("077_rubiks_cube", "rubiks_cube", 2), ("025_mug", "mug", 2)))
    write_u8_png(tmp_path / "025_mug" / "masks" / "NP1_0_mask.png", np.zeros((24, 32)))
    r = YCBRealReader(tmp_path)
    frames = list(r)
    assert len(frames) == 4 and sum(bool(f.instances) for f in frames) == 1
    assert r.skips.by_reason == {"unknown_class": 2, "empty_mask": 1}
    assert "rubiks_cube" in r.skips.examples["unknown_class"]
    with pytest.raises(DatasetError, match="strict mode"):
        list(YCBRealReader(tmp_path, strict=True))
    ok = YCBRealReader(tmp_path, aliases={"rubiks_cube": "foam_brick"}, objects=["077_rubiks_cube"])
    assert [f.instances for f in ok] == [{1: "foam_brick"}] * 2


def test_corrupt_image_is_counted(tmp_path):
    make_ycb_tree(tmp_path)
    corrupt(tmp_path / "024_bowl" / "NP2_3.png")
    r = YCBRealReader(tmp_path)
    assert len(list(r)) == 7 and r.skips.by_reason == {"corrupt_input": 1}
    write_u8_png(tmp_path / "024_bowl" / "NP2_3.png", np.zeros((24, 30, 3)))
    with pytest.raises(DatasetError, match="intrinsics say 32x24"):
        YCBRealReader(tmp_path).load("024_bowl/NP2_3")


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.update(colour=1), "unknown key"),
    (lambda m: m.update(format="x"), "format"),
    (lambda m: m.update(objects=[]), "non-empty list"),
    (lambda m: m["objects"][0].update(images=[{"depth": "x.png"}]), "at least `rgb`"),
    (lambda m: m["objects"][0]["images"][0].update(rgb="025_mug/none.png"), "missing rgb file"),
    (lambda m: m["objects"][0]["images"][0].update(rgb="/etc/hosts"), "relative"),
    (lambda m: m["objects"][0]["images"][0].update(mask="../x.png"), "relative"),
    (lambda m: m["objects"][1].update(name="025_mug"), "appears twice"),
    (lambda m: m["objects"][0].update(intrinsics={"fx": 3}), "intrinsics"),
    (lambda m: m["objects"][0]["images"][1].update(id="NP1_0"), "repeated"),
    (lambda m: m.update(depth_units_per_m="mm"), "depth_units_per_m"),
])
def test_malformed_manifest(tmp_path, edit, match):
    make_ycb_tree(tmp_path)
    m = yaml.safe_load((tmp_path / "manifest.yaml").read_text())
    edit(m)
    (tmp_path / "manifest.yaml").write_text(yaml.safe_dump(m))
    with pytest.raises(DatasetError, match=match):
        YCBRealReader(tmp_path)


def test_missing_or_unparsable_manifest(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(DatasetError, match="missing; expected the YCB image manifest") as e:
        YCBRealReader(tmp_path / "x")
    assert e.value.path.endswith("manifest.yaml")
    (tmp_path / "x" / "manifest.yaml").write_text("objects: [\n")
    with pytest.raises(DatasetError, match="malformed YAML"):
        YCBRealReader(tmp_path / "x")
