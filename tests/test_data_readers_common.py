"""Shared reader pieces: class-name mapping, image decoding, the dataset configs and build_reader."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from omegaconf import OmegaConf

from fabricate import make_ocid_tree, make_synthetic_library, make_uwis_tree, make_ycb_tree, small_intrinsics
from thor2exp.data import (ClassMap, FrameReader, OCIDReader, SyntheticLibrary, UWISReader, YCBRealReader,
                           build_reader, record_skips)
from thor2exp.data.frames import FrameDecodeError, normalize_class_name
from thor2exp.data.imageio import (depth_to_m, label_ids, read_depth_m, read_json, read_label_image, read_mask,
                                  read_rgb, read_yaml)
from thor2exp.errors import ConfigError, DatasetError, SkipCounter, UnknownClass

CONF = Path(__file__).resolve().parents[1] / "conf" / "dataset"


def test_class_map_resolution():
    cm = ClassMap(("mug", "tomato_soup", "screw_driver"), aliases={"tomato_soup_can": "tomato_soup",
                                                                   "Coffee Mug": "mug", "sauce": "hot_sauce"},
                  ignored=("hot_sauce",))
    assert cm.resolve("mug") == "mug" and cm.id("screw_driver") == 2 and len(cm) == 3
    assert cm.resolve("005_tomato_soup_can") == "tomato_soup"  # prefix stripped, then the alias
    assert cm.resolve("coffee-mug") == "mug" and cm.resolve("Screw Driver") == "screw_driver"
    assert cm.resolve("hot_sauce") is None and cm.resolve("sauce") is None
    with pytest.raises(UnknownClass, match="teapot"):
        cm.resolve("teapot")
    with pytest.raises(UnknownClass):
        ClassMap(("mug",), normalize=False).resolve("025_mug")
    with pytest.raises(ConfigError, match="not one of the model classes"):
        cm.id("bowl")
    assert cm.to_dict()["aliases"]["sauce"] == "hot_sauce"


@pytest.mark.parametrize("kwargs, match", [
    (dict(classes=()), "empty"),
    (dict(classes=("a", "a")), "duplicate"),
    (dict(classes=("a",), aliases={"b": "c"}), "name no model class"),
    (dict(classes=("a",), ignored=("a",)), "also model classes"),
])
def test_class_map_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        ClassMap(**kwargs)


def test_normalize_class_name():
    assert normalize_class_name("025_mug") == "mug"
    assert normalize_class_name("073-b_lego_duplo") == "lego_duplo"
    assert normalize_class_name(" Tomato Soup ") == "tomato_soup"
    assert normalize_class_name("025_mug", strip_ycb_prefix=False) == "025_mug"


def test_image_decoding(tmp_path):
    from PIL import Image

    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    assert read_rgb(tmp_path / "rgb.png")[0, 0].tolist() == [200, 0, 0]
    assert read_rgb(tmp_path / "rgb.png", swap_rb=True)[0, 0].tolist() == [0, 0, 200]
    rgba = np.dstack([rgb, np.full((4, 5), 7, np.uint8)])
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    assert read_rgb(tmp_path / "rgba.png").shape == (4, 5, 3) and read_rgb(tmp_path / "rgba.png")[0, 0, 0] == 200
    cv2.imwrite(str(tmp_path / "d.png"), np.full((4, 5), 1234, np.uint16))
    d = read_depth_m(tmp_path / "d.png", units_per_m=1000)
    assert d.dtype == np.float32 and d[0, 0] == np.float32(1.234)
    with pytest.raises(FrameDecodeError, match="8-bit"):
        read_rgb(tmp_path / "d.png")
    with pytest.raises(FrameDecodeError, match="uint16"):
        read_depth_m(tmp_path / "rgb.png", units_per_m=1000)
    with pytest.raises(FrameDecodeError, match="single-channel uint8"):
        read_label_image(tmp_path / "d.png")
    assert read_label_image(tmp_path / "d.png", dtypes=(np.uint16,))[0, 0] == 1234
    cv2.imwrite(str(tmp_path / "m.png"), np.dstack([np.eye(4, 5, dtype=np.uint8) * 255] * 3))
    assert read_mask(tmp_path / "m.png").sum() == 4  # grey stored as 3 equal channels
    with pytest.raises(FrameDecodeError, match="expected 6x4"):
        read_mask(tmp_path / "m.png", shape=(4, 6))
    with pytest.raises(DatasetError, match="file is missing"):
        read_rgb(tmp_path / "none.png")
    (tmp_path / "t.json").write_text('{"a": 1,}')
    with pytest.raises(DatasetError, match="line 1 column 9"):
        read_json(tmp_path / "t.json", error=DatasetError)


def test_jpeg_bytes_under_a_png_name_are_refused_naming_the_file(tmp_path):
    """docs/datasets.md: a file is judged by its bytes; JPEG in a .png is refused by every image reader (lossy,
    decoder-dependent), while a real .jpg name is left to OpenCV (no reader of the layouts expects one)."""
    from thor2exp.data.imageio import read_image

    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[:, :4] = (200, 40, 10)
    ok, jpg = cv2.imencode(".jpg", rgb)
    assert ok
    fake = tmp_path / "000000_rgb.png"
    fake.write_bytes(jpg.tobytes())
    for read in (read_rgb, read_image, read_mask, read_label_image, lambda p: read_depth_m(p, units_per_m=1000)):
        with pytest.raises(FrameDecodeError, match="000000_rgb.png: holds JPEG data under a .png name") as ei:
            read(fake)
        assert ei.value.path == str(fake) and "convert it to a real PNG" in str(ei.value)
    with pytest.raises(DatasetError, match="JPEG"):
        read_rgb(fake, error=DatasetError)
    real = tmp_path / "photo.jpg"
    real.write_bytes(jpg.tobytes())
    assert read_rgb(real).shape == (6, 8, 3)
    cv2.imwrite(str(fake), rgb[:, :, ::-1])  # converted back to PNG: read exactly
    np.testing.assert_array_equal(read_rgb(fake), rgb)


def test_record_skips_and_load_or_skip(tmp_path):
    make_uwis_tree(tmp_path, videos=(41,), frames=1, objects=(("mug", 1), ("teapot", 2)), size=(64, 48),
                   dataset_yaml={"classes": ["mug"], "intrinsics": small_intrinsics().to_dict()})
    r = UWISReader(tmp_path)
    f = r.load("41/000000")  # load() is pure: nothing counted yet
    assert r.skips.total == 0 and len(f.skipped) == 1
    c = SkipCounter()
    record_skips(c, f)
    assert c.by_reason == {"unknown_class": 1} and c.by_tag["dataset"]
    mine = SkipCounter()
    assert r.load_or_skip("41/000000", mine) is not None and mine.total == 1 and r.skips.total == 0


def _fabricate_all(tmp_path):
    make_uwis_tree(tmp_path / "uwis", videos=(41,), frames=1)
    make_uwis_tree(tmp_path / "scenes", videos=(41,), frames=1, size=(64, 48),
                   dataset_yaml={"classes": ["mug", "bowl"], "intrinsics": small_intrinsics().to_dict()})
    fab = make_ocid_tree(tmp_path / "ocid", frames=1)
    (tmp_path / "map.yaml").write_text("YCB10/table/top/cuboid/seq01: {3: mug}\nYCB10/floor/bottom/curved/seq02: "
                                       "{2: bowl}\n")
    make_synthetic_library(tmp_path / "synthetic", azimuths=(0,), polars=(90,), size=(16, 12))
    make_ycb_tree(tmp_path / "ycb")
    return fab


def test_every_dataset_config_builds_its_reader(tmp_path):
    fab = _fabricate_all(tmp_path)
    overrides = {
        "uwis": {"root": str(tmp_path / "uwis")},
        "scenes": {"root": str(tmp_path / "scenes")},
        "ocid_ycb10": {"root": str(tmp_path / "ocid"), "class_map": str(tmp_path / "map.yaml"),
                       "intrinsics": fab["intrinsics"].to_dict()},
        "synthetic": {"root": str(tmp_path / "synthetic")},
        "ycb_real": {"root": str(tmp_path / "ycb"), "fraction": 0.2},
    }
    kinds = {"uwis": UWISReader, "scenes": UWISReader, "ocid_ycb10": OCIDReader, "synthetic": SyntheticLibrary,
             "ycb_real": YCBRealReader}
    assert sorted(p.stem for p in CONF.glob("*.yaml")) == sorted(kinds)
    for name, over in overrides.items():
        cfg = OmegaConf.merge(OmegaConf.load(CONF / f"{name}.yaml"), over)
        reader = build_reader(cfg)
        assert isinstance(reader, kinds[name])
        if isinstance(reader, FrameReader):
            assert len(reader) >= 1 and next(iter(reader)).frame_id == reader.frame_ids()[0]
        else:
            assert len(reader.view_keys()) == 2
    assert build_reader(OmegaConf.merge(OmegaConf.load(CONF / "scenes.yaml"), overrides["scenes"])).classes == \
        ("mug", "bowl")


def test_hydra_instantiate_matches_build_reader(tmp_path):
    from hydra.utils import instantiate

    make_ycb_tree(tmp_path)
    cfg = OmegaConf.merge(OmegaConf.load(CONF / "ycb_real.yaml"), {"root": str(tmp_path)})
    assert instantiate(cfg).frame_ids() == build_reader(cfg).frame_ids()


def test_build_reader_errors(tmp_path):
    make_ycb_tree(tmp_path)
    with pytest.raises(ConfigError, match="fractoin"):
        build_reader({"_target_": "ycb_real", "root": str(tmp_path), "fractoin": 0.2})
    with pytest.raises(ConfigError, match="not a reader"):
        build_reader({"_target_": "os.system", "root": "x"})
    with pytest.raises(ConfigError, match="_target_"):
        build_reader({"root": "x"})
    with pytest.raises(ConfigError, match="dataset.root"):
        build_reader({"_target_": "thor2exp.data.ycb.YCBRealReader"})
    cfg = OmegaConf.load(CONF / "uwis.yaml")
    with pytest.raises(ConfigError, match="dataset.root"):  # the mandatory ??? value
        build_reader(cfg)


def test_docstring_examples():
    import doctest

    from thor2exp.data import frames, viewsets

    for module in (frames, viewsets):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__


@pytest.mark.parametrize("units", [1000, 1000.0, 10000, 4000, 1, 5000.0, 1000.5, 999.9, 0.001])
def test_depth_conversion_equals_the_float64_path_for_every_uint16(units):
    """depth_to_m takes a float32 division when the scale is a float32 number; it must equal the float64 path
    float32(float64(d) / units) bit for bit on every possible depth value (and keep the float64 path otherwise)."""
    d = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    ref = (d.astype(np.float64) / float(units)).astype(np.float32)
    got = depth_to_m(d, units)
    assert got.dtype == np.float32 and np.array_equal(got.view(np.uint32), ref.view(np.uint32))


def test_label_ids_uint8_histogram_equals_bincount():
    rng = np.random.default_rng(3)
    for shape, hi in (((720, 1280), 256), ((48, 64), 7), ((5, 3), 2)):
        img = rng.integers(0, hi, shape, dtype=np.uint8)
        img[img == 4] = 0  # a gap in the ids
        ref = [int(k) for k in np.unique(img) if k > 0]
        assert label_ids(img) == ref == label_ids(img.astype(np.int32))
        assert label_ids(img[:, ::2]) == [int(k) for k in np.unique(img[:, ::2]) if k > 0]  # non-contiguous view
    assert label_ids(np.zeros((4, 4), np.uint8)) == []


def test_read_yaml_libyaml_equals_pure_python(tmp_path):
    import yaml

    text = ("mug_red:\n  label: 1\n  class: mug_red\n  visible_fraction: 0.25\n  camera_from_object:\n"
            "  - [-0.79, 0.6, 0.02, -0.06]\n  - [0.0, 0.0, 0.0, 1.0]\n  occlusion: none\n"
            "bowl: {label: 2, note: 'a: b', flag: true, empty: null, when: 2020-01-01}\n")
    p = tmp_path / "poses.yaml"
    p.write_text(text)
    assert read_yaml(p) == yaml.safe_load(text)
    p.write_text("mug: {label: 1\nbowl: [")
    with pytest.raises(FrameDecodeError, match="malformed YAML"):
        read_yaml(p)
    p.write_bytes(b"mug: \xff\xfe")
    with pytest.raises(FrameDecodeError, match="malformed YAML"):
        read_yaml(p)


def test_read_rgb_libspng_path_equals_opencv(tmp_path):
    """Plain 8-bit RGB PNGs go through the fast path (libdeflate + libspng), everything else through OpenCV; the
    pixels equal OpenCV's in every case, and a corrupt colour PNG is still a FrameDecodeError naming the file."""
    from PIL import Image

    from thor2exp.data import imageio

    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    rgb[:10] = rgb[0]  # flat rows (Up / Sub filters) next to noisy ones (Paeth / Average)
    cases = {}
    for level in (0, 1, 3, 9):  # OpenCV's writer at several zlib levels
        p = tmp_path / f"cv{level}.png"
        cv2.imwrite(str(p), rgb[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, level])
        cases[p] = True
    Image.fromarray(rgb).save(tmp_path / "pil.png", optimize=True)
    cases[tmp_path / "pil.png"] = True
    Image.fromarray(rgb).save(tmp_path / "trns.png", transparency=(1, 2, 3))  # a tRNS chunk: OpenCV adds alpha
    cases[tmp_path / "trns.png"] = False
    Image.fromarray(np.dstack([rgb, rgb[:, :, 0]]), "RGBA").save(tmp_path / "rgba.png")
    cases[tmp_path / "rgba.png"] = False
    Image.fromarray(rgb).convert("P").save(tmp_path / "pal.png")
    cases[tmp_path / "pal.png"] = False
    cv2.imwrite(str(tmp_path / "rgb16.png"), rgb.astype(np.uint16) * 257)
    for p, fast in cases.items():
        assert (imageio._fast_png(p) is not None) == fast, p.name
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        want = cv2.cvtColor(raw, cv2.COLOR_BGRA2RGB if raw.shape[2] == 4 else cv2.COLOR_BGR2RGB)
        got = read_rgb(p)
        assert got.dtype == np.uint8 and got.flags.c_contiguous and np.array_equal(got, want), p.name
        assert np.array_equal(read_rgb(p, swap_rb=True), raw[:, :, :3]), p.name
    with pytest.raises(FrameDecodeError, match="8-bit"):
        read_rgb(tmp_path / "rgb16.png")
    with pytest.raises(FrameDecodeError, match="expected 54x37"):
        read_rgb(tmp_path / "cv3.png", shape=(37, 54))
    data = (tmp_path / "cv3.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])  # truncated inside IDAT
    with pytest.raises(FrameDecodeError, match="cut.png"):
        read_rgb(tmp_path / "cut.png")
    bad = bytearray(data)
    bad[len(bad) // 2] ^= 0xFF  # a flipped byte in the compressed pixels
    (tmp_path / "flip.png").write_bytes(bytes(bad))
    with pytest.raises(FrameDecodeError, match="flip.png"):
        read_rgb(tmp_path / "flip.png")
