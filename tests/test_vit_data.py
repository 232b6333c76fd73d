"""ViT crop sources through the readers and the crop cache (data/crops.py): synthetic library, YCB real images,
UW-IS-layout frames; splits equal to the descriptor DataModules'."""

from pathlib import Path

import numpy as np
import pytest
import torch

from fabricate import corrupt, make_synthetic_library, make_uwis_tree, make_ycb_tree, small_intrinsics
from thor2exp.data.crop_datamodules import CropDataModule, CropEvalDataModule
from thor2exp.data.crops import FrameCropStage, SyntheticCropStage, crop_params, to_tensor
from thor2exp.data.library import SplitParams, split_library
from thor2exp.data.synthetic import SyntheticLibrary
from thor2exp.errors import ConfigError
from thor2exp.geometry.crops import CropParams, make_crop

BOXES = (("red_box", (0.10, 0.06, 0.04), (200, 30, 30)), ("blue_slab", (0.12, 0.12, 0.02), (40, 60, 210)))
AZ, PO = (0, 45, 90, 135, 180, 225, 270, 315), (40, 90, 140)
CROPS = {"size": 32, "pad": 0.1}


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    root = tmp_path_factory.mktemp("vitlib")
    make_synthetic_library(root / "lib", objects=BOXES, azimuths=AZ, polars=PO, size=(80, 60))
    return root


def test_synthetic_crops_split_and_content(lib):
    dm = CropDataModule(str(lib / "lib"), str(lib / "cache"), view_set="all", crops=CROPS,
                        split={"seed": 7}, batch_size=5)
    dm.prepare_data()
    dm.setup("fit")
    n = len(BOXES) * len(AZ) * len(PO)
    assert len(dm.train_set) + len(dm.val_set) == n and dm.n_classes == 2
    # the split is the descriptor DataModules' split function with the same parameters over the view order
    labels = np.repeat(np.arange(2), len(AZ) * len(PO))
    tr, va = split_library(labels, None, None, SplitParams(seed=7))
    assert np.array_equal(dm.train_set.index[:, 1], tr) and np.array_equal(dm.val_set.index[:, 1], va)
    # crop rows are in (object, polar, azimuth) order and equal a direct make_crop of the view
    L = SyntheticLibrary(lib / "lib")
    pos = int(np.flatnonzero(va)[0]) if va.dtype == bool else 0
    row = int(dm.val_set.index[pos, 1])
    o, rem = divmod(row, len(AZ) * len(PO))
    b, a = PO[rem // len(AZ)], AZ[rem % len(AZ)]
    v = L.load_view(BOXES[o][0], a, b)
    want = make_crop(v.rgb, v.depth_m, v.mask, v.intrinsics, crop_params(CROPS))
    rgb, normals, y = dm.val_set.__getitems__([pos])
    assert torch.equal(rgb[0], to_tensor(want.rgb)) and torch.equal(normals[0], to_tensor(want.normals))
    assert int(y[0]) == o
    assert (want.normals.reshape(-1, 3).max(1) > 0).sum() > 20  # the box's faces have normals
    xb, nb, yb = next(iter(dm.train_dataloader()))
    assert xb.shape == (5, 3, 32, 32) and nb.shape == (5, 3, 32, 32) and yb.dtype == torch.int64
    # a second module reuses the cache (same key) and another split seed changes only the split
    dm2 = CropDataModule(str(lib / "lib"), str(lib / "cache"), view_set="all", crops=CROPS, split={"seed": 8})
    dm2.prepare_data()
    assert dm2.prepare_reports[0].hit
    dm2.setup()
    assert not np.array_equal(dm2.val_set.index, dm.val_set.index)


def test_real_ycb_crops_join_training(lib, tmp_path):
    make_ycb_tree(tmp_path / "ycb", objects=(("001_red_box", "red_box", 5), ("002_blue_slab", "blue_slab", 5)),
                  size=(40, 30))
    real = {"_target_": "ycb_real", "root": str(tmp_path / "ycb"), "fraction": 0.4, "seed": 0}
    dm = CropDataModule(str(lib / "lib"), str(tmp_path / "cache"), crops=CROPS, real=real)
    dm.prepare_data()
    dm.setup()
    base = CropDataModule(str(lib / "lib"), str(tmp_path / "cache"), crops=CROPS)
    base.setup()
    assert dm.n_real == 4 and len(dm.train_set) == len(base.train_set) + 4 and len(dm.val_set) == len(base.val_set)
    real_pos = np.flatnonzero(dm.train_set.index[:, 0] == 1)
    assert sorted(dm.train_set.labels[real_pos].tolist()) == [0, 0, 1, 1]
    rgb, normals, _ = dm.train_set.__getitems__(real_pos[:2])
    assert rgb.shape == (2, 3, 32, 32) and torch.isfinite(normals).all()
    with pytest.raises(ConfigError, match="YCB image manifest"):
        CropDataModule(str(lib / "lib"), str(tmp_path / "cache"), real={"_target_": "ycb_real", "root": "???"})


def test_eval_crops_from_frames_count_skips(tmp_path):
    make_uwis_tree(tmp_path / "scenes", videos=(41,), frames=2, objects=(("mug", 1), ("bowl", 2)), size=(64, 48),
                   dataset_yaml={"classes": ["mug", "bowl"], "intrinsics": small_intrinsics().to_dict()})
    corrupt(tmp_path / "scenes" / "41" / "images" / "000001_depth.png")
    ds = {"_target_": "uwis", "root": str(tmp_path / "scenes")}
    dm = CropEvalDataModule(ds, str(tmp_path / "cache"), crops=CROPS, batch_size=4)
    dm.prepare_data()
    dm.setup()
    assert [(r.frame_id, r.instance_id, r.class_name) for r in dm.records] == [("41/000000", 1, "mug"),
                                                                               ("41/000000", 2, "bowl")]
    assert dm.skips.total == 2 and dm.excluded[0]["reason"] == "corrupt_input"
    batch = next(iter(dm.test_dataloader()))
    assert batch["rgb"].shape == (2, 3, 32, 32) and batch["y"].tolist() == [0, 1]
    with pytest.raises(ConfigError, match="unknown key"):
        crop_params({"sise": 10})


def test_synthetic_stage_key_changes_with_crop_params(lib):
    from thor2exp import cache

    a = cache.resolve_entry(SyntheticCropStage(str(lib / "lib"), CropParams(size=32)), lib / "c").key
    b = cache.resolve_entry(SyntheticCropStage(str(lib / "lib"), CropParams(size=48)), lib / "c").key
    assert a != b


def test_crop_dataset_over_numpy_sources_keeps_order():
    from thor2exp.data.crops import CropDataset

    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (4, 8, 8, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)
    index = np.array([[0, 2], [1, 0], [0, 1], [1, 2]])
    ds = CropDataset([(a, a[:, ::-1].copy()), (b, b[:, ::-1].copy())], index, np.array([3, 1, 2, 0]))
    rgb, nrm = ds.images([3, 0, 1])
    assert np.array_equal(rgb, np.stack([b[2], a[2], b[0]])) and np.array_equal(nrm[1], a[2, ::-1])
    x, n, y = ds.__getitems__([3, 0])
    assert x.shape == (2, 3, 8, 8) and y.tolist() == [0, 3]


def test_eval_crops_from_ocid_through_its_reader(tmp_path):
    from omegaconf import OmegaConf

    from fabricate import make_ocid_tree
    from thor2exp.data.frames import build_reader

    fab = make_ocid_tree(tmp_path / "ocid", frames=2)
    # the class map lies inside the OCID root: one outside it fails in FrameReader.shared_manifest (main's readers)
    (tmp_path / "ocid" / "map.yaml").write_text("YCB10/table/top/cuboid/seq01: {3: mug, 4: bowl}\n"
                                       "YCB10/floor/bottom/curved/seq02: {2: bowl, 3: mug}\n")
    conf = Path(__file__).resolve().parents[1] / "conf" / "dataset" / "ocid_ycb10.yaml"
    ds = OmegaConf.to_container(OmegaConf.merge(OmegaConf.load(conf), {
        "root": str(tmp_path / "ocid"), "class_map": str(tmp_path / "ocid" / "map.yaml"),
        "intrinsics": fab["intrinsics"].to_dict()}))
    dm = CropEvalDataModule(ds, str(tmp_path / "cache"), crops=CROPS)
    dm.prepare_data()
    dm.setup()
    assert len(dm.records) == 6 and dm.skips.total == 0
    r = dm.records[-1]
    frame = build_reader(ds).load(r.frame_id)
    want = make_crop(frame.rgb, frame.depth_m, frame.mask(r.instance_id), frame.intrinsics, crop_params(CROPS))
    rgb, normals = dm.dataset.images([r.index])
    assert np.array_equal(rgb[0], want.rgb) and np.array_equal(normals[0], want.normals)
    assert (want.normals.reshape(-1, 3).max(1) > 0).mean() > 0.5  # OCID depth is dense: most pixels have normals
