"""DataModules over the descriptor cache: the synthetic training library (M1 / M2) and the evaluation set,
on tiny fabricated datasets with the real describe functions."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from fabricate import make_synthetic_library, write_rgb_png, write_u16_png, write_u8_png
from thor2exp.camera import Intrinsics
from thor2exp import cache
from thor2exp.data.datamodules import (EvalDataModule, SyntheticLibraryDataModule, describe_params,
                                       make_dataloader)
from thor2exp.data.library import layer_features
from thor2exp.data.stages import SyntheticDescriptorStage
from thor2exp.descriptors import tops_vector
from thor2exp.errors import CacheError, ConfigError

BOXES = (("red_box", (0.10, 0.06, 0.04), (200, 30, 30)),
         ("blue_slab", (0.12, 0.12, 0.02), (40, 60, 210)),
         ("green_bar", (0.14, 0.03, 0.03), (40, 190, 60)))
AZIMUTHS = tuple(range(0, 360, 45))
POLARS = (40, 60, 90, 120, 140)
#: These views get a corrupt depth file: each is skipped and counted as corrupt_input (the stage is not strict).
SKIPPED_VIEWS = {(a, 90) for a in (0, 90, 180, 270)}


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """A 3-object view library and its prepared TOPS cache (shared by the tests of this module)."""
    root = tmp_path_factory.mktemp("synth")
    make_synthetic_library(root / "lib", objects=BOXES, azimuths=AZIMUTHS, polars=POLARS, size=(120, 90))
    for name, _, _ in BOXES:
        for a, b in SKIPPED_VIEWS:
            (root / "lib" / "views" / name / f"p{b:03d}" / f"a{a:03d}_depth.png").write_bytes(b"not a png")
    dm = SyntheticLibraryDataModule(str(root / "lib"), str(root / "cache"), view_set="front", layers=3)
    dm.prepare_data()
    return {"root": root, "lib": root / "lib", "cache": root / "cache", "report": dm.prepare_report}


def make_dm(synth, **kw) -> SyntheticLibraryDataModule:
    kw.setdefault("view_set", "front")
    dm = SyntheticLibraryDataModule(str(synth["lib"]), str(synth["cache"]), **kw)
    dm.setup("fit")
    return dm


def entry_key(dm) -> str:
    return cache.resolve_entry(dm.stage(), dm.cache_dir).key


def test_prepare_counts_descriptors_and_skips(synth):
    r = synth["report"]
    n_views = len(BOXES) * len(AZIMUTHS) * len(POLARS)
    skipped = len(BOXES) * len(SKIPPED_VIEWS)
    assert r.complete and r.units_total == len(BOXES) * len(POLARS)
    assert r.skips.total == skipped and r.skips.by_reason == {"corrupt_input": skipped}
    assert r.n_records == 4 * (n_views - skipped)
    extras = cache.open_entry(r.path).extras()
    excluded = [(x["azimuth"], x["polar"]) for e in extras for x in e["excluded"]]
    assert len(excluded) == skipped and set(excluded) == SKIPPED_VIEWS


def test_second_prepare_is_a_hit_and_keys_ignore_batch_size_workers_paths(synth, tmp_path):
    dm = SyntheticLibraryDataModule(str(synth["lib"]), str(synth["cache"]), batch_size=7, num_workers=0,
                                    prepare_workers=2, view_set="side", layers=1)
    dm.prepare_data()
    assert dm.prepare_report.hit and dm.prepare_report.key == synth["report"].key
    moved = tmp_path / "moved_lib"
    shutil.copytree(synth["lib"], moved)  # copy2 keeps sizes and mtimes: same manifest
    other = SyntheticLibraryDataModule(str(moved), str(tmp_path / "other_cache"), batch_size=128)
    assert entry_key(other) == synth["report"].key
    changed = SyntheticLibraryDataModule(str(synth["lib"]), str(synth["cache"]),
                                         descriptor={"descriptors": {"max_layers": 6}})
    assert entry_key(changed) != synth["report"].key
    changed2 = SyntheticLibraryDataModule(str(synth["lib"]), str(synth["cache"]), descriptor={"view": {"scale": 2.0}})
    assert entry_key(changed2) not in (synth["report"].key, entry_key(changed))


def test_library_shapes_labels_and_reference_order(synth):
    dm = make_dm(synth, view_set="front", layers=3, batch_size=16)
    # front = a in 0-50, 130-230, 310-355 (here 0, 45, 135, 180, 225, 315) x b in 40-140; (0, 90) and (180, 90)
    # were skipped
    front_a = (0, 45, 135, 180, 225, 315)
    n_missing = len(BOXES) * sum((a, 90) in SKIPPED_VIEWS for a in front_a) * 4
    assert dm.rows.n_expected == len(BOXES) * len(front_a) * len(POLARS) * 4
    assert len(dm.rows.missing) == n_missing and len(dm.rows) == dm.rows.n_expected - n_missing
    assert {(m[1], m[2]) for m in dm.rows.missing} == {(0, 90), (180, 90)}
    assert dm.n_classes == 3 and dm.class_names == ("red_box", "blue_slab", "green_bar")
    assert dm.input_dim == 3 * 1024
    assert np.all(np.diff(dm.rows.labels) >= 0)  # class-major sample order
    lib = dm.stage().library()
    keys = [(lib.object(o).class_id, a, b, f) for o, a, b, f in lib.sample_keys("front", order="reference")
            if (a, b) not in SKIPPED_VIEWS]
    e = dm.entry
    got = list(zip(*(e.small(k)[dm.rows.rows].tolist() for k in ("class_id", "azimuth", "polar", "flip"))))
    assert got == keys
    x, y = next(iter(dm.train_dataloader()))
    assert x.shape == (16, 3 * 1024) and x.dtype == torch.float32 and y.dtype == torch.int64
    n_batches = sum(1 for _ in dm.val_dataloader())
    assert n_batches == -(-len(dm.val_set) // 16)  # the last partial batch is kept


def test_stratified_split_proportions_and_seeds(synth):
    a = make_dm(synth, split={"seed": 2022})
    b = make_dm(synth, split={"seed": 2022}, batch_size=3, shuffle_seed=99)  # loader settings do not matter
    c = make_dm(synth, split={"seed": 2019})
    assert np.array_equal(a.val_set.rows, b.val_set.rows) and np.array_equal(a.train_set.rows, b.train_set.rows)
    assert not np.array_equal(np.sort(a.val_set.rows), np.sort(c.val_set.rows))
    assert set(a.train_set.rows).isdisjoint(a.val_set.rows)
    assert len(a.train_set) + len(a.val_set) == len(a.rows)
    per_class = np.bincount(a.rows.labels)
    val = np.bincount(a.val_set.labels, minlength=3)
    assert np.all(np.abs(val - 0.2 * per_class) <= 1)  # stratified: 20 % of every class (+- rounding)
    s = a.summary()
    assert sum(s["val"].values()) == len(a.val_set) and s["missing"] == len(a.rows.missing)


def test_reference_split_equals_sklearn_over_the_sample_order(synth):
    from sklearn.model_selection import train_test_split

    dm = make_dm(synth, split={"seed": 2021})
    _, va = train_test_split(np.arange(len(dm.rows)), test_size=0.2, stratify=dm.rows.labels, random_state=2021)
    assert np.array_equal(dm.val_set.rows, dm.rows.rows[va])


def test_view_grouped_split_keeps_views_and_flips_together(synth):
    dm = make_dm(synth, view_set="top", split={"mode": "view_grouped", "group_azimuth_deg": 60,
                                               "group_polar_deg": 100})
    e = dm.entry
    view = lambda rows: {(int(c), int(a), int(b)) for c, a, b in zip(e.small("class_id")[rows],
                                                                      e.small("azimuth")[rows], e.small("polar")[rows])}
    assert view(dm.train_set.rows).isdisjoint(view(dm.val_set.rows))
    assert set(np.unique(dm.val_set.labels)) == {0, 1, 2}  # stratified by class
    again = make_dm(synth, view_set="top", split={"mode": "view_grouped", "group_azimuth_deg": 60,
                                                  "group_polar_deg": 100})
    assert np.array_equal(dm.val_set.rows, again.val_set.rows)


def test_layer_features_match_the_descriptor_vectors(synth):
    dm = make_dm(synth, layers=7)
    imgs = dm.entry.array("images")
    for row in dm.rows.rows[:5]:
        ref = tops_vector(np.asarray(imgs[row], dtype=np.float64), 7)
        np.testing.assert_array_equal(layer_features(imgs[row][None], 7)[0], ref.astype(np.float32))
        ref9 = tops_vector(np.asarray(imgs[row], dtype=np.float64), 9)  # beyond the stored layers: ones
        np.testing.assert_array_equal(layer_features(imgs[row][None], 9)[0], ref9.astype(np.float32))
    x, _ = dm.train_set.__getitems__([0, 1])
    assert torch.equal(x[:, :1024], torch.from_numpy(layer_features(imgs.take(dm.train_set.rows[:2]), 1)))


def test_shuffling_is_seeded(synth):
    dm = make_dm(synth, layers=1, batch_size=8, shuffle_seed=5)
    first = [y.tolist() for _, y in dm.train_dataloader()]
    again = [y.tolist() for _, y in make_dm(synth, layers=1, batch_size=8, shuffle_seed=5).train_dataloader()]
    other = [y.tolist() for _, y in make_dm(synth, layers=1, batch_size=8, shuffle_seed=6).train_dataloader()]
    assert first == again and first != other
    assert sorted(sum(first, [])) == sorted(dm.train_set.labels.tolist())


@pytest.mark.slow  # ~4 s: two spawned workers importing the geometry stack (the toy-stage test covers the logic)
def test_one_and_two_workers_give_identical_descriptors(synth, tmp_path):
    describe = describe_params(None)
    st = SyntheticDescriptorStage(synth["lib"], describe, objects=["red_box"])
    r2 = cache.prepare(st, tmp_path / "w2", workers=2, progress=False)
    r1 = cache.prepare(st, tmp_path / "w1", workers=1, progress=False)
    e1, e2 = cache.open_entry(r1.path), cache.open_entry(r2.path)
    for name in e1.array_names:
        np.testing.assert_array_equal(e1.small(name), e2.small(name))
    # and the same rows as the shared entry (the same object's units are computed the same way)
    full = cache.open_entry(synth["report"].path)
    n = len(e1)
    np.testing.assert_array_equal(full.small("images")[:n], e1.small("images"))


def test_shards_of_the_synthetic_stage_equal_the_unsharded_entry(synth, tmp_path):
    st = SyntheticDescriptorStage(synth["lib"], describe_params(None), objects=["blue_slab"])
    assert not cache.prepare(st, tmp_path, shard="1/2", progress=False).complete
    r = cache.prepare(st, tmp_path, shard="0/2", progress=False)
    assert r.complete
    full = cache.open_entry(synth["report"].path)
    sub = cache.open_entry(r.path)
    rows = np.flatnonzero(full.small("class_id") == 1)
    np.testing.assert_array_equal(full.array("images").take(rows), sub.small("images"))


def test_bad_arguments_fail_clearly(synth):
    with pytest.raises(ConfigError, match="tops2"):
        SyntheticLibraryDataModule(str(synth["lib"]), str(synth["cache"]), features="tops2")
    with pytest.raises(ConfigError, match="view_set"):
        SyntheticLibraryDataModule(str(synth["lib"]), str(synth["cache"]), view_set="back")
    with pytest.raises(ConfigError, match="val_fractio"):
        SyntheticLibraryDataModule(str(synth["lib"]), str(synth["cache"]), split={"val_fractio": 0.1})
    with pytest.raises(ConfigError, match="max_layer"):
        SyntheticLibraryDataModule(str(synth["lib"]), str(synth["cache"]), descriptor={"max_layer": 3})
    with pytest.raises(ConfigError, match="batch_size"):
        make_dataloader(torch.utils.data.TensorDataset(torch.zeros(3)), 0)
    dm = SyntheticLibraryDataModule(str(synth["lib"]), str(synth["root"] / "empty_cache"))
    with pytest.raises(CacheError, match="prepare_data"):
        dm.setup()  # setup never computes


def test_lightning_fast_dev_run(synth):
    import lightning as L

    dm = SyntheticLibraryDataModule(str(synth["lib"]), str(synth["cache"]), view_set="side", layers=2,
                                    batch_size=16)

    class Tiny(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(2048, 3)

        def training_step(self, batch, _):
            x, y = batch
            return torch.nn.functional.cross_entropy(self.lin(x), y)

        def validation_step(self, batch, _):
            x, y = batch
            self.log("val/loss", torch.nn.functional.cross_entropy(self.lin(x), y))

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    trainer = L.Trainer(fast_dev_run=True, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu")
    trainer.fit(Tiny(), datamodule=dm)
    assert dm.prepare_report.hit


# ----------------------------------------------------------------------------------------------------------
# Evaluation frames
# ----------------------------------------------------------------------------------------------------------

K_SMALL = Intrinsics(460.0, 460.0, 319.5, 239.5, 640, 480)
#: (class name, label, centre (m), radii (m), colour); the tiny one is filtered away (too_few_points)
SCENE_OBJECTS = (("mug", 1, (-0.15, 0.0, 1.2), (0.06, 0.04, 0.03), (200, 30, 30)),
                 ("bowl", 2, (0.0, 0.02, 1.25), (0.05, 0.07, 0.04), (30, 200, 30)),
                 ("mug", 3, (0.14, 0.0, 1.2), (0.003, 0.003, 0.003), (30, 30, 200)),
                 ("ice_cream", 4, (0.2, 0.12, 1.3), (0.03, 0.03, 0.03), (220, 220, 40)),
                 ("teapot", 5, (-0.2, 0.13, 1.3), (0.03, 0.03, 0.03), (120, 40, 160)))


def _scene(shift: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ellipsoids in front of a plane at 1.8 m, ray cast with K_SMALL: rgb, depth (uint16 mm), labels."""
    H, W = K_SMALL.height, K_SMALL.width
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(cols - K_SMALL.cx) / K_SMALL.fx, (rows - K_SMALL.cy) / K_SMALL.fy, np.ones_like(cols)], -1)
    depth = np.full((H, W), 1.8)
    labels = np.zeros((H, W), np.int32)
    rgb = np.full((H, W, 3), 90, np.uint8)
    for _, k, c, r, col in SCENE_OBJECTS:
        o = -np.array(c, dtype=np.float64) - np.array([shift, 0, 0])
        r = np.asarray(r)
        A = ((d / r) ** 2).sum(-1)
        B = 2 * ((o / r) * (d / r)).sum(-1)
        C = ((o / r) ** 2).sum() - 1
        disc = B * B - 4 * A * C
        hit = disc > 0
        t = (-B - np.sqrt(np.where(hit, disc, 0.0))) / (2 * A)
        m = hit & (t < depth)
        depth[m], labels[m], rgb[m] = t[m], k, col
    return rgb, np.rint(depth * 1000).astype(np.uint16), labels


def make_scene_tree(root: Path, videos=(41, 176), frames: int = 2) -> list[str]:
    """UW-IS layout with dataset.yaml (classes mug, bowl; small intrinsics); the last frame of the last video
    has a corrupt depth PNG."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.yaml").write_text(yaml.safe_dump({"classes": ["mug", "bowl"], "ignored_classes": ["ice_cream"],
                                                       "intrinsics": K_SMALL.to_dict()}))
    ids = []
    for v in videos:
        img = root / str(v) / "images"
        for j in range(frames):
            fid = f"{j:06d}"
            rgb, depth, labels = _scene(0.01 * j)
            write_rgb_png(img / f"{fid}_rgb.png", rgb)
            write_u16_png(img / f"{fid}_depth.png", depth)
            write_u8_png(img / f"{fid}_labels.png", labels)
            poses = {("mug_3" if k == 3 else name): {"label": k} for name, k, *_ in SCENE_OBJECTS}
            (img / f"{fid}_poses.yaml").write_text(yaml.safe_dump(poses))
            ids.append(f"{v}/{fid}")
    (root / str(videos[-1]) / "images" / f"{frames - 1:06d}_depth.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    return ids


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    ids = make_scene_tree(root / "uwis")
    cfg = {"_target_": "uwis", "root": str(root / "uwis"), "aliases": {"mug_3": "mug"}}
    dm = EvalDataModule(cfg, str(root / "cache"), batch_size=4)
    dm.prepare_data()
    dm.setup("test")
    return {"dm": dm, "ids": ids, "cfg": cfg, "root": root}


def test_eval_records_carry_ground_truth_conditions_and_view_facts(scenes):
    dm = scenes["dm"]
    # 3 decodable frames x (mug 1, bowl 2) described; instance 3 (tiny) is excluded, 4 ignored, 5 unknown
    assert len(dm.records) == 3 * 2
    r = dm.records[0]
    assert (r.frame_id, r.instance_id, r.class_name, r.class_id) == ("41/000000", 1, "mug", 0)
    assert r.tags["environment"] == "warehouse" and r.tags["light"] == 1 and r.tags["occlusion"] == "none"
    assert {rec.tags["environment"] for rec in dm.records} == {"warehouse", "lounge"}
    assert r.view is not None and set(r.view.model_sets) <= {"front", "side", "top"}
    assert [rec.index for rec in dm.records] == list(range(6))
    assert dm.class_names == ("mug", "bowl")


def test_eval_exclusions_are_listed_with_reasons(scenes):
    dm = scenes["dm"]
    reasons = {}
    for ex in dm.excluded:
        reasons[ex.reason] = reasons.get(ex.reason, 0) + ex.count
    # tiny mug (too few points) and teapot (unknown class) in 3 frames; the corrupt frame counts its 4 annotated
    # non-ignored objects (at least once)
    assert reasons["too_few_points"] == 3 and reasons["unknown_class"] == 3
    assert reasons["corrupt_input"] >= 1
    tiny = [ex for ex in dm.excluded if ex.reason == "too_few_points"]
    assert {ex.instance_id for ex in tiny} == {3} and tiny[0].class_name == "mug"
    assert tiny[0].tags["video"] in (41, 176)
    corrupt = [ex for ex in dm.excluded if ex.reason == "corrupt_input"]
    assert corrupt[0].frame_id == "176/000001"
    assert dm.skips.by_reason["too_few_points"] == 3
    assert dm.summary()["excluded"] == sum(ex.count for ex in dm.excluded)


def test_eval_batches(scenes):
    dm = scenes["dm"]
    batches = list(dm.test_dataloader())
    assert [len(b["index"]) for b in batches] == [4, 2]
    b = batches[0]
    assert b["tops"].shape == (4, 7 * 1024) and b["y"].tolist() == [0, 1, 0, 1]
    assert "tops2" not in b
    np.testing.assert_array_equal(dm.features("tops", 7)[:4], b["tops"].numpy())
    assert dm.features("tops", 2).shape == (6, 2048)


def test_eval_strict_mode_raises_on_the_corrupt_frame(scenes, tmp_path):
    from thor2exp.errors import DatasetError

    dm = EvalDataModule(scenes["cfg"], str(tmp_path / "c"), strict=True)
    with pytest.raises(DatasetError):
        dm.prepare_data()


# ----------------------------------------------------------------------------------------------------------
# TOPS2 (M2) with the small test colour network
# ----------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_net(tmp_path_factory):
    """The colour engineer's small network, built once per session (shared by this area's test modules)."""
    from thor2exp.testing.color import SMALL_PARAMS, small_network

    base = tmp_path_factory.getbasetemp() / "small_colornet"
    net = small_network(base)
    return {"params": {"grid_levels": SMALL_PARAMS.grid_levels}, "dir": base / net.key, "key": net.key,
            "n_c": net.n_regions}


def _with_net(cache_dir: Path, small_net) -> str:
    dst = cache_dir / "colornet" / small_net["key"]
    if not dst.exists():
        shutil.copytree(small_net["dir"], dst)
    return str(cache_dir)


def test_tops2_library_interleaves_and_shares_the_entry_with_m1(synth, small_net, tmp_path):
    from thor2exp.descriptors import tops2_vector

    cache_dir = _with_net(tmp_path / "c2", small_net)
    m2 = SyntheticLibraryDataModule(str(synth["lib"]), cache_dir, view_set="top", layers=3, features="tops2",
                                    colornet=small_net["params"], batch_size=8)
    m2.prepare_data()
    assert m2.prepare_report.key != synth["report"].key  # the colour network's key enters
    m2.setup("fit")
    n_c = small_net["n_c"]
    assert m2.input_dim == 3 * (1024 + n_c * 31)
    x, y = next(iter(m2.train_dataloader()))
    assert x.shape == (8, m2.input_dim)
    e = m2.entry
    imgs, emb = e.array("images"), e.array("embeddings")
    assert emb.shape[1:] == (7, n_c, 31)
    for row in m2.train_set.rows[:3]:
        ref = tops2_vector(np.asarray(imgs[row], np.float64), np.asarray(emb[row], np.float64), 3)
        np.testing.assert_array_equal(m2.train_set.features(np.flatnonzero(m2.train_set.rows == row))[0],
                                      ref.astype(np.float32))
        k = int(e.small("n_layers")[row])
        assert np.all(emb[row][k:] == 0) and np.all(imgs[row][k:] == 1)  # A14 padding
    m1 = SyntheticLibraryDataModule(str(synth["lib"]), cache_dir, view_set="top", layers=3, features="tops",
                                    colornet=small_net["params"])
    m1.prepare_data()
    assert m1.prepare_report.hit and m1.prepare_report.key == m2.prepare_report.key
    m1.setup()
    assert m1.input_dim == 3 * 1024 and np.array_equal(m1.val_set.rows, m2.val_set.rows)
    # the TOPS images of the TOPS2 entry equal those of the TOPS-only entry
    plain = cache.open_entry(synth["report"].path)
    np.testing.assert_array_equal(plain.small("images"), e.small("images"))


def test_eval_batches_with_tops2(scenes, small_net, tmp_path):
    cache_dir = _with_net(tmp_path / "c3", small_net)
    dm = EvalDataModule(scenes["cfg"], cache_dir, colornet=small_net["params"], batch_size=8)
    dm.prepare_data()
    dm.setup()
    b = next(iter(dm.test_dataloader()))
    assert b["tops2"].shape == (6, 7 * (1024 + small_net["n_c"] * 31))
    np.testing.assert_array_equal(b["tops"].numpy(), scenes["dm"].features("tops"))
    assert [r.frame_id for r in dm.records] == [r.frame_id for r in scenes["dm"].records]


def test_frame_units_split_long_videos():
    from thor2exp.data.stages import frame_units

    ids = ["41/000", "41/001", "41/002", "176/000", "x"]
    u = frame_units(ids, 2)
    assert list(u) == ["g0000_41_b000", "g0000_41_b001", "g0001_176", "g0002"]
    assert u["g0000_41_b001"] == ("41", ["41/002"]) and u["g0002"] == ("", ["x"])
    assert list(frame_units(ids, None)) == ["g0000_41", "g0001_176", "g0002"]


def test_eval_records_do_not_depend_on_the_unit_size(scenes, tmp_path):
    dm = EvalDataModule(scenes["cfg"], str(tmp_path / "c"), frames_per_unit=1)
    dm.prepare_data()
    dm.setup()
    assert dm.prepare_report.units_total == 4
    ref = scenes["dm"]
    assert [(r.frame_id, r.instance_id, r.view) for r in dm.records] == \
        [(r.frame_id, r.instance_id, r.view) for r in ref.records]
    np.testing.assert_array_equal(dm.features("tops"), ref.features("tops"))
    assert sorted((e.frame_id, e.reason, e.count) for e in dm.excluded) == \
        sorted((e.frame_id, e.reason, e.count) for e in ref.excluded)


def test_preloaded_rows_equal_the_gathered_ones(tmp_path):
    """DescriptorDataset.preload keeps X_L in memory: every batch is bit for bit the one gathered from the maps."""
    from thor2exp.data.cache import ChunkedArray
    from thor2exp.data.datamodules import DescriptorDataset

    rng = np.random.default_rng(1)
    img = rng.random((20, 3, 32, 32), dtype=np.float32)
    img[3, 1, 0, 0] = np.nan                              # nan_to_num must be the same in both paths
    emb = rng.random((20, 3, 5, 31), dtype=np.float32)
    a = DescriptorDataset(ChunkedArray([img[:9], img[9:]], "images"), np.arange(2, 18), np.arange(16) % 3, 2,
                          "tops2", ChunkedArray([emb[:9], emb[9:]], "embeddings"))
    b = DescriptorDataset(ChunkedArray([img[:9], img[9:]], "images"), np.arange(2, 18), np.arange(16) % 3, 2,
                          "tops2", ChunkedArray([emb[:9], emb[9:]], "embeddings"))
    assert b.preload() and not DescriptorDataset(a.images, a.rows, a.labels, 2, "tops2", a.embeddings).preload(10)
    for pos in ([0, 5, 1], list(range(16)), [15]):
        xa, ya = a.__getitems__(pos)
        xb, yb = b.__getitems__(pos)
        assert torch.equal(xa, xb) and torch.equal(ya, yb) and xa.dtype == xb.dtype
