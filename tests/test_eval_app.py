"""thor2-eval end to end: a library trained on fabricated views, a fabricated UW-IS-layout scene set, the app in
process and as a subprocess, bad input, the LightningModule under trainer.test, and every ablation config."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hydra import compose, initialize_config_dir

from fabricate import make_synthetic_library, write_rgb_png, write_u8_png, write_u16_png
from thor2exp.camera import Intrinsics
from thor2exp.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
K = Intrinsics(460.0, 460.0, 319.5, 239.5, 640, 480)
#: (class, label, centre (m), radii (m), colour); mug is a dataset class the library does not know
OBJECTS = (("red_box", 1, (-0.15, 0.0, 1.2), (0.06, 0.04, 0.03), (200, 30, 30)),
           ("blue_slab", 2, (0.0, 0.02, 1.25), (0.06, 0.06, 0.02), (40, 60, 210)),
           ("mug", 3, (0.17, 0.0, 1.25), (0.05, 0.05, 0.04), (30, 200, 30)))
ABLATIONS = sorted(p.stem for p in (CONF / "ablation").glob("*.yaml"))


def _scene(shift, objects=OBJECTS):
    H, W = K.height, K.width
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(cols - K.cx) / K.fx, (rows - K.cy) / K.fy, np.ones_like(cols)], -1)
    depth = np.full((H, W), 1.8)
    labels = np.zeros((H, W), np.int32)
    rgb = np.full((H, W, 3), 90, np.uint8)
    for _, k, c, r, col in objects:
        o = -np.array(c, dtype=np.float64) - np.array([shift, 0, 0])
        r = np.asarray(r)
        A = ((d / r) ** 2).sum(-1)
        B = 2 * ((o / r) * (d / r)).sum(-1)
        C = ((o / r) ** 2).sum() - 1
        disc = B * B - 4 * A * C
        hit = disc >= 0
        t = np.where(hit, (-B - np.sqrt(np.where(hit, disc, 0))) / (2 * A), np.inf)
        z = t * d[..., 2]
        m = hit & (z < depth)
        depth[m], labels[m], rgb[m] = z[m], k, col
    return rgb, np.rint(depth * 1000).astype(np.uint16), labels


def make_scenes(root: Path, videos=(41, 176), frames=2, objects=OBJECTS):
    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.yaml").write_text(yaml.safe_dump({"classes": ["red_box", "blue_slab", "mug"],
                                                       "intrinsics": K.to_dict()}))
    for v in videos:
        img = root / str(v) / "images"
        for j in range(frames):
            rgb, depth, labels = _scene(0.01 * j, objects)
            write_rgb_png(img / f"{j:06d}_rgb.png", rgb)
            write_u16_png(img / f"{j:06d}_depth.png", depth)
            write_u8_png(img / f"{j:06d}_labels.png", labels)
            (img / f"{j:06d}_poses.yaml").write_text(yaml.safe_dump({n: {"label": k} for n, k, *_ in objects}))
    return root


def compose_cfg(name, overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(name, overrides=overrides)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from thor2exp.testing.color import SMALL_PARAMS, small_network
    from thor2exp.models.app import run_train

    base = tmp_path_factory.mktemp("evalapp")
    net = small_network(base / "net")
    cache = base / "cache"
    shutil.copytree(base / "net" / net.key, cache / "colornet" / net.key)
    views = base / "views"
    make_synthetic_library(views, objects=(("red_box", (0.06, 0.04, 0.03), (200, 30, 30)),
                                           ("blue_slab", (0.06, 0.06, 0.02), (40, 60, 210))),
                           azimuths=tuple(range(0, 360, 45)), polars=(40, 90, 140), size=(100, 75))
    grid = f"colornet.grid_levels={SMALL_PARAMS.grid_levels}"
    train_run = base / "train_run"
    run_train(compose_cfg("train_app", [f"dataset.root={views}", f"cache_dir={cache}", f"library_dir={base / 'lib'}",
                                        grid, "progress=false", "train.epochs=2", "batch_size=16"]),
              train_run)
    scenes = make_scenes(base / "scenes")
    return {"base": base, "cache": cache, "grid": grid, "train_run": train_run, "lib": base / "lib",
            "scenes": scenes, "dims": _dims(base)}


def eval_over(s, *extra, library=None, classes="subset"):
    """thor2-eval's overrides over the fabricated set; its scenes hold a class the library lacks (mug), scored as
    the subset the library knows unless ``classes="library"`` (the default of the app: an error)."""
    return [f"library={library or s['train_run']}", f"dataset.root={s['scenes']}", f"cache_dir={s['cache']}",
            s["grid"], "scenes_per_condition=1", "eval.bootstrap_resamples=200", f"rules.dimensions={s['dims']}",
            f"eval.classes={classes}", *extra]


def test_eval_app_outputs_exclusions_and_reuse(setup, tmp_path, capsys):
    from thor2exp.eval.app import run_eval

    s1 = run_eval(compose_cfg("eval_app", eval_over(setup)), tmp_path / "r1")
    out = capsys.readouterr().out
    assert "accuracy (%)" in out and "thor2" in out and "McNemar thor_vs_thor2" in out
    r1 = tmp_path / "r1"
    doc = json.loads((r1 / "metrics.json").read_text())
    assert set(doc["methods"]) == {"thor", "m2_only", "thor2"}
    c = doc["counts"]
    # 4 frames x 3 objects; every mug is a dataset class the library does not know
    assert c["excluded_by_class"]["unknown_class"] == {"mug": 4}
    assert c["evaluated"] == 8 and c["excluded_by_reason"]["unknown_class"] == 4
    # eval.classes=subset: the metrics and the printout say which classes were scored and which were not
    assert doc["classes"] == {"policy": "subset", "library": ["red_box", "blue_slab"], "scored": ["red_box", "blue_slab"],
                              "dataset": ["red_box", "blue_slab", "mug"], "not_in_library": {"mug": 4}}
    assert ("classes: SUBSET (eval.classes=subset): scored 2 of the library's 2 classes ['red_box', 'blue_slab']; "
            "dataset objects of classes the library lacks, not scored: {'mug': 4}") in out
    assert f"rule codes: derived from the class extents in {setup['dims']} (0.2 tolerance" in out
    for m in doc["methods"].values():
        assert np.array(m["confusion"]).sum() == c["evaluated"]
        assert set(m["accuracy"]) >= {"All", "environment,occlusion", "environment"}
    assert doc["keys"]["m1"]["descriptor_key"] == doc["keys"]["eval"]["descriptor_key"]
    rows = (r1 / "predictions.csv").read_text().splitlines()
    assert len(rows) == 1 + 8 + 4 and sum(",unknown_class," in r for r in rows) == 4
    assert (r1 / "figures" / "confusion_thor.png").is_file() and (r1 / "figures" / "reliability.png").is_file()
    assert len(list((r1 / "figures").glob("scene_*.png"))) == 1  # one occlusion level ("none"), 1 frame each
    assert s1["prepare"]["units_computed"] >= 1
    # the same inputs again: byte-identical files, and the cached descriptors are reused (nothing recomputed)
    s2 = run_eval(compose_cfg("eval_app", eval_over(setup)), tmp_path / "r2")
    for f in ("predictions.csv", "metrics.json", "figures/confusion_thor2.png"):
        assert (r1 / f).read_bytes() == (tmp_path / "r2" / f).read_bytes(), f
    assert s2["prepare"]["units_computed"] == 0
    # a second method on the same cached descriptors does not recompute them
    s3 = run_eval(compose_cfg("eval_app", eval_over(setup, "ablation=thor")), tmp_path / "r3")
    assert s3["prepare"]["units_computed"] == 0 and s3["methods"] == ["thor"]
    d3 = json.loads((tmp_path / "r3" / "metrics.json").read_text())
    assert d3["methods"]["thor"]["accuracy"] == doc["methods"]["thor"]["accuracy"]


@pytest.fixture(scope="module")
def vit_run(setup):
    """A thor2-vit run folder: a minimal ViT trained 1 epoch on the library's views, predicting the scenes."""
    from thor2exp.models.vit_app import run_vit

    tiny = ["vit_model=tiny", "model.embed_dim=32", "model.depth=1", "model.num_heads=2", "model.img_size=32",
            "crops.size=32"]
    vrun = setup["base"] / "vitrun"
    run_vit(compose_cfg("vit_app", [f"dataset.root={setup['base'] / 'views'}", f"cache_dir={setup['cache']}",
                                    f"output_root={setup['base'] / 'vit'}", *tiny, "train.epochs=1", "batch_size=8",
                                    "progress=false", "logger.name=none", "trainer.accelerator=cpu",
                                    "eval_dataset._target_=uwis", f"eval_dataset.root={setup['scenes']}"]), vrun)
    return vrun


def test_vit_method_column_and_metrics(setup, vit_run, tmp_path, capsys):
    """thor2-eval vit=<thor2-vit run folder>: the ViT's predictions of the crops of the same objects become the
    method ``vit`` in predictions.csv and metrics.json (the same labels thor2-vit itself writes)."""
    import csv

    from thor2exp.eval.app import run_eval

    vrun = vit_run
    capsys.readouterr()
    s = run_eval(compose_cfg("eval_app", eval_over(setup, f"vit={vrun}", "figures=false")), tmp_path / "r")
    out = capsys.readouterr().out
    assert s["methods"] == ["thor", "m2_only", "thor2", "vit"]
    assert "note vit: a tiny ViT" in out and "not the paper's pretrained ViT-B/16" in out
    doc = json.loads((tmp_path / "r" / "metrics.json").read_text())
    v = doc["methods"]["vit"]
    assert doc["counts"]["evaluated"] == 8 and v["accuracy"]["All"]["All"]["n"] == 8  # every object has a crop
    assert np.array(v["confusion"]).sum() == 8 and set(v["per_class"]) == {"red_box", "blue_slab"}
    assert v["accuracy"]["All"]["All"]["ci95"] is not None and "environment" in v["accuracy"]
    assert doc["mcnemar"]["vit_vs_thor2"]["n"] == 8
    assert doc["external"]["vit"]["model_dir"].endswith("seed0")
    rows = list(csv.DictReader((tmp_path / "r" / "predictions.csv").read_text().splitlines()))
    own = {(r["frame_id"], r["instance_id"]): r for r in
           csv.DictReader((vrun / "vit_predictions.csv").read_text().splitlines())}
    ev = [r for r in rows if r["status"] == "evaluated"]
    assert len(ev) == 8 and {r["vit_decided_by"] for r in ev} == {"vit"}
    for r in ev:
        o = own[(r["frame_id"], r["instance_id"])]
        assert (r["vit_label"], r["vit_prob"]) == (o["vit_label"], o["vit_prob"])
    with pytest.raises(ConfigError, match="neither a thor2-vit model folder"):
        run_eval(compose_cfg("eval_app", eval_over(setup, f"vit={tmp_path}", "figures=false")), tmp_path / "r2")


def test_missing_model_counted_or_strict_error(setup, tmp_path):
    from thor2exp.eval.app import run_eval

    lib = tmp_path / "lib"
    shutil.copytree(setup["lib"], lib)
    doc = json.loads((setup["train_run"] / "train_summary.json").read_text())
    lmax = max(j["max_layers"] for j in doc["jobs"])
    for vs in ("front", "side", "top"):
        shutil.rmtree(lib / "m2" / vs / f"L{lmax}")
    s = run_eval(compose_cfg("eval_app", eval_over(setup, "figures=false", library=str(lib))), tmp_path / "r")
    assert s["excluded"]["no_model"] >= 1 and s["evaluated"] + s["excluded"]["no_model"] == 8
    with pytest.raises(ConfigError, match=r"no model \(m2, (front|side|top), L\d\)"):
        run_eval(compose_cfg("eval_app", eval_over(setup, "eval.strict=true", library=str(lib))), tmp_path / "r2")
    # thor alone does not need the M2 models
    s = run_eval(compose_cfg("eval_app", eval_over(setup, "ablation=thor", "figures=false", library=str(lib))),
                 tmp_path / "r3")
    assert "no_model" not in s["excluded"]


def test_a_dataset_class_the_library_lacks_is_an_error_naming_both_lists(setup, tmp_path):
    from thor2exp.eval.app import run_eval

    # declared in dataset.yaml (generated scenes): refused before any descriptor is computed
    cache = tmp_path / "cache"
    shutil.copytree(setup["cache"] / "colornet", cache / "colornet")
    with pytest.raises(ConfigError, match=r"the library lacks \['mug'\] \(dataset .*: \['red_box', 'blue_slab', "
                                          r"'mug'\]; library: \['red_box', 'blue_slab'\]\).*eval.classes=subset"):
        run_eval(compose_cfg("eval_app", eval_over(setup, f"cache_dir={cache}", classes="library")), tmp_path / "r")
    assert not any(p.name != "colornet" for p in cache.iterdir())  # nothing computed
    # a dataset without a class file (real UW-IS): its objects tell, after the descriptors
    real = make_scenes(tmp_path / "real", videos=(41,), frames=1)
    (real / "dataset.yaml").write_text(yaml.safe_dump({"intrinsics": K.to_dict()}))
    with pytest.raises(ConfigError, match=r"1 object\(s\) of class\(es\) the library lacks \{'mug': 1\} \(dataset "
                                          r"classes \['blue_slab', 'mug', 'red_box'\]; library: \['red_box', 'blue_slab'\]"):
        run_eval(compose_cfg("eval_app", eval_over(setup, f"dataset.root={real}", f"cache_dir={cache}",
                                                   classes="library")), tmp_path / "r2")
    # the same check on the prepared entry alone (thor2-run makes it right after preparing, before training)
    from thor2exp.eval.app import check_prepared_classes

    (entry,) = [p for p in (cache / "frames").iterdir() if not p.name.startswith(".")]
    with pytest.raises(ConfigError, match=r"1 object\(s\) of class\(es\) the library lacks \{'mug': 1\}"):
        check_prepared_classes(entry, ("red_box", "blue_slab"), None, "library")
    info = check_prepared_classes(entry, ("red_box", "blue_slab"), None, "subset")
    assert info["not_in_library"] == {"mug": 1} and info["dataset"] == ["blue_slab", "mug", "red_box"]
    # an explicit dataset class list is checked the same way; aliases map a dataset name onto a library class
    with pytest.raises(ConfigError, match=r"the library lacks \['mug'\]"):
        run_eval(compose_cfg("eval_app", eval_over(setup, f"dataset.root={real}", "dataset.classes=[red_box,mug]",
                                                   classes="library")), tmp_path / "r3")
    s = run_eval(compose_cfg("eval_app", eval_over(setup, f"dataset.root={real}", "+dataset.aliases.mug=blue_slab",
                                                   "figures=false", classes="library")), tmp_path / "r4")
    assert s["evaluated"] == 3 and "unknown_class" not in s["excluded"]
    assert s["classes"]["policy"] == "library" and s["classes"]["not_in_library"] == {}
    with pytest.raises(ConfigError, match=r"eval.classes='some': choose one of \['library', 'subset'\]"):
        run_eval(compose_cfg("eval_app", eval_over(setup, classes="some")), tmp_path / "r5")


def test_rule_codes_come_from_the_library_by_default(setup, tmp_path, capsys):
    """rules.dimensions=library (the default): the extents thor2-train copied from the view library into
    classes.json; a library without them is an error saying how to add them, and a rerun of thor2-train adds them
    without retraining."""
    from thor2exp.eval.app import run_eval
    from thor2exp.models.app import run_train

    over = [x for x in eval_over(setup, "figures=false") if not x.startswith("rules.dimensions=")]
    classes = json.loads((setup["lib"] / "classes.json").read_text())
    assert classes["class_names"] == ["red_box", "blue_slab"] and classes["extent_m"] == {}  # fabricated views: none
    with pytest.raises(ConfigError, match=r"rules.dimensions=library: the model library records no extent for "
                                          r"class\(es\) \['red_box', 'blue_slab'\] \(.*classes.json\).*thor2-train"):
        run_eval(compose_cfg("eval_app", over), tmp_path / "r")
    # the view library records the boxes' extents (as thor2-render does); thor2-train over the finished library
    views, lib, cache = tmp_path / "views", tmp_path / "lib", tmp_path / "cache"
    shutil.copytree(setup["base"] / "views", views)
    shutil.copytree(setup["lib"], lib)
    shutil.copytree(setup["cache"], cache)
    doc = json.loads((views / "library.json").read_text())
    extents = {"red_box": [0.12, 0.08, 0.06], "blue_slab": [0.12, 0.12, 0.04]}
    for o in doc["objects"]:
        o["extent_m"] = extents[o["name"]]
    (views / "library.json").write_text(json.dumps(doc))
    s = run_train(compose_cfg("train_app", [f"dataset.root={views}", f"cache_dir={cache}", f"library_dir={lib}",
                                            setup["grid"], "progress=false", "train.epochs=2", "batch_size=16"]),
                  tmp_path / "train")
    assert s["trained"] == []  # nothing retrained
    assert json.loads((lib / "classes.json").read_text())["extent_m"] == extents
    capsys.readouterr()
    res = run_eval(compose_cfg("eval_app", [x if not x.startswith(("library=", "cache_dir=")) else x for x in over]
                               + [f"library={lib}", f"cache_dir={cache}"]), tmp_path / "r2")
    out = capsys.readouterr().out
    assert res["rules"] == f"derived:{lib / 'classes.json'}:tolerance=0.2"
    # the same codes as the hand-written dimensions file of the other tests
    assert f"rule codes: derived from the class extents in {lib / 'classes.json'} (0.2 tolerance, spec §6.6): " \
           f"red_box [4], blue_slab [12, 22, 32]" in out
    m = json.loads((tmp_path / "r2" / "metrics.json").read_text())
    assert m["settings"]["rules"]["codes"] == {"blue_slab": [12, 22, 32], "red_box": [4]}


def test_key_mismatch_and_empty_dataset(setup, tmp_path):
    from thor2exp.eval.app import run_eval

    with pytest.raises(ConfigError, match=r"descriptor key mismatch.*descriptor key \w+ .*descriptor key \w+"):
        run_eval(compose_cfg("eval_app", eval_over(setup, "ablation=sigma2_005")), tmp_path / "r")
    empty = make_scenes(tmp_path / "empty", objects=(("red_box", 1, (0.0, 0.0, 1.2), (0.003, 0.003, 0.003),
                                                      (200, 30, 30)),))
    with pytest.raises(ConfigError, match="no objects with descriptors"):
        run_eval(compose_cfg("eval_app", eval_over(setup, f"dataset.root={empty}")), tmp_path / "r2")
    assert not (tmp_path / "r2" / "metrics.json").exists()
    with pytest.raises(ConfigError, match="no such folder"):
        run_eval(compose_cfg("eval_app", eval_over(setup, library=str(tmp_path / "nope"))), tmp_path / "r3")


@pytest.mark.slow  # ~11 s (CI runs it; the fusion rules' unit tests stay)
def test_fitted_fusion_fits_on_the_librarys_validation_rows_only(setup, tmp_path):
    """fusion_calibrated / fusion_percentile: the fit comes from the library's own validation rows (views_root from
    the train run folder, or given), is cached once per library and recorded in metrics.json; with the scenes'
    ground truth swapped (red_box <-> blue_slab) a fresh fit and every decision are unchanged."""
    from thor2exp.eval.app import run_eval
    from thor2exp.models.library import ModelLibrary

    fit_dir = setup["cache"] / "fusion_fit"
    shutil.rmtree(fit_dir, ignore_errors=True)
    views = setup["base"] / "views"
    swapped = make_scenes(tmp_path / "swapped", objects=tuple((("blue_slab", "red_box", "mug")[i],) + o[1:]
                                                            for i, o in enumerate(OBJECTS)))

    def run(name, folder, *extra, library=None):
        run_eval(compose_cfg("eval_app", eval_over(setup, f"ablation={name}", "figures=false", *extra,
                                                   library=library)), tmp_path / folder)
        with open(tmp_path / folder / "predictions.csv", newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if r["status"] == "evaluated"]
        return json.loads((tmp_path / folder / "metrics.json").read_text()), rows

    doc, rows_a = run("fusion_calibrated", "a")
    fit = doc["fusion"]["fit"]
    assert doc["settings"]["fusion"] == "calibrated" and set(fit["temperature"]) == {"m1", "m2"}
    assert not fit["reused"] and fit["views_root"] == str(views)
    lib = ModelLibrary.load(setup["lib"])
    n_val = {(f, vs): json.loads((setup["lib"] / f / vs / "L1" / "model.json").read_text())["samples"]["val"]
             for f, vs, _ in lib}
    for f in ("m1", "m2"):  # every model of the family predicted its set's validation rows
        assert fit["families"][f]["n"] == sum(n * sum(1 for k in lib if k[:2] == (f, vs))
                                              for (g, vs), n in n_val.items() if g == f)
        assert fit["validation_confidence"][f]["n"] == fit["families"][f]["n"]
    assert [p.name for p in fit_dir.iterdir()] == [fit["key"]]
    # another rule on the same library reuses the fit
    doc_b, rows_b = run("fusion_percentile", "b")
    assert doc_b["fusion"]["fit"]["reused"] and doc_b["fusion"]["fit"]["key"] == fit["key"]
    # the ground truth of the scenes swapped: a fresh fit (library folder + views_root) is the same, and so is
    # every decision
    shutil.rmtree(fit_dir)
    doc_s, rows_as = run("fusion_calibrated", "a_swapped", f"dataset.root={swapped}", f"views_root={views}",
                         library=str(setup["lib"]))
    assert not doc_s["fusion"]["fit"]["reused"] and doc_s["fusion"]["fit"]["temperature"] == fit["temperature"]
    _, rows_bs = run("fusion_percentile", "b_swapped", f"dataset.root={swapped}")
    for rows, rows_s in ((rows_a, rows_as), (rows_b, rows_bs)):
        assert [r["true_class"] for r in rows] != [r["true_class"] for r in rows_s]
        for col in ("thor2_label", "thor2_prob", "thor2_decided_by", "m1_label", "m2_label"):
            assert [r[col] for r in rows] == [r[col] for r in rows_s], col
    # a library folder records no view library: the fitted rules then need views_root
    with pytest.raises(ConfigError, match="views_root="):
        run("fusion_calibrated", "no_views", library=str(setup["lib"]))
    # a view library the models were not trained on is refused
    other = tmp_path / "other_views"
    make_synthetic_library(other, objects=(("red_box", (0.06, 0.04, 0.03), (200, 30, 30)),
                                           ("blue_slab", (0.06, 0.06, 0.02), (40, 60, 210))),
                           azimuths=tuple(range(0, 360, 90)), polars=(40, 90, 140), size=(100, 75))
    with pytest.raises(ConfigError, match="(trained on the descriptor cache entry|cannot be used)"):
        run("fusion_calibrated", "other", f"views_root={other}")


def test_lightning_test_loop(setup):
    import lightning as L

    from thor2exp.data.datamodules import EvalDataModule
    from thor2exp.eval.evaluate import EvalParams
    from thor2exp.eval.library import LibraryPredictor
    from thor2exp.eval.module import EvalModule, objects_from_records
    from thor2exp.eval.rules import resolve_rules
    from thor2exp.models.library import ModelLibrary
    from thor2exp.testing.color import SMALL_PARAMS

    pred = LibraryPredictor(ModelLibrary.load(setup["lib"]))
    dm = EvalDataModule({"_target_": "uwis", "root": str(setup["scenes"])}, str(setup["cache"]),
                        colornet={"grid_levels": SMALL_PARAMS.grid_levels}, layers=pred.max_layers, batch_size=3)
    dm.prepare_data()
    dm.setup("test")
    possible, _ = resolve_rules({"mode": "derive", "dimensions": str(setup["dims"])}, pred.class_names)
    mod = EvalModule(pred, objects_from_records(dm.records), EvalParams(bootstrap_resamples=100), possible,
                     pred.max_layers)
    trainer = L.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.test(mod, datamodule=dm)
    res = mod.result
    assert len(res.rows) == 8 and "test/acc/thor2" in trainer.callback_metrics
    assert float(trainer.callback_metrics["test/acc/thor"]) == pytest.approx(
        res.metrics["methods"]["thor"]["accuracy"]["All"]["All"]["accuracy"])
    # batches of 3 give the same decisions as the whole set at once
    from thor2exp.eval.evaluate import evaluate_arrays

    x = {"m1": dm.features("tops"), "m2": dm.features("tops2")}
    ref = evaluate_arrays(objects_from_records(dm.records), pred, x, EvalParams(bootstrap_resamples=100), possible,
                          pred.max_layers)
    for m in res.methods:
        np.testing.assert_array_equal(res.methods[m].label, ref.methods[m].label)
    # thor2-eval's Trainer-free loop (thor2exp.eval.module.predict) decides exactly as trainer.predict does
    from thor2exp.eval.module import predict

    dm.setup("predict")
    runs = []
    for use_trainer in (True, False):
        m2 = EvalModule(pred, objects_from_records(dm.records), EvalParams(bootstrap_resamples=100), possible,
                        pred.max_layers)
        if use_trainer:
            trainer.predict(m2, dataloaders=dm.predict_dataloader(), return_predictions=False)
            runs.append(m2.result)
        else:
            runs.append(predict(m2, dm.predict_dataloader()))
    assert runs[0].metrics == runs[1].metrics
    for m in runs[0].methods:
        np.testing.assert_array_equal(runs[0].methods[m].label, runs[1].methods[m].label)
        np.testing.assert_array_equal(runs[0].methods[m].prob, runs[1].methods[m].prob)


def _dims(base: Path) -> Path:
    p = base / "dims.yaml"
    p.write_text(yaml.safe_dump({"red_box": [0.12, 0.08, 0.06], "blue_slab": [0.12, 0.12, 0.04]}))
    return p


@pytest.mark.slow  # ~20 s with the ViT row (CI runs it; the other thor2-eval subprocess tests stay)
def test_subprocess_cli(setup, vit_run, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", "from thor2exp.cli import evaluate; evaluate()",
                           *eval_over(setup, "ablation=fusion_per_set", "figures=false", f"vit={vit_run}")],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "accuracy (%)" in proc.stdout and "thor2" in proc.stdout
    assert "note vit:" in proc.stdout and "McNemar vit_vs_thor2" in proc.stdout
    # it trains nothing: none of Lightning's Trainer lines (GPU / TPU available, tips, deprecations), no INFO records
    out = proc.stdout + proc.stderr
    for noise in ("GPU available", "TPU available", "litlogger", "LeafSpec", "[INFO]", "Trainer"):
        assert noise not in out, (noise, out[-3000:])
    runs = list((tmp_path / "out" / "eval_app").glob("*/metrics.json"))
    assert len(runs) == 1
    assert (runs[0].parent / "thor2-eval.log").is_file()  # the log is named after the app (hydra.job.name)
    doc = json.loads(runs[0].read_text())
    assert doc["settings"]["fusion"] == "per_set" and "vit" in doc["methods"]
    bad = subprocess.run([sys.executable, "-c", "from thor2exp.cli import evaluate; evaluate()",
                          *eval_over(setup, "eval.fusoin=mean")], capture_output=True, text=True, env=env, cwd=ROOT,
                         timeout=120)
    assert bad.returncode == 2 and "fusoin" in bad.stderr and "Traceback" not in bad.stderr
    # the default eval.classes=library: a dataset class the library lacks is one line and exit 2
    lacks = subprocess.run([sys.executable, "-c", "from thor2exp.cli import evaluate; evaluate()",
                            *eval_over(setup, classes="library")], capture_output=True, text=True, env=env, cwd=ROOT,
                           timeout=120)
    assert lacks.returncode == 2, lacks.stderr[-2000:]
    assert ("thor2-eval: config error: the dataset's classes are not the library's: the library lacks ['mug']"
            in lacks.stderr.splitlines()[-2])


@pytest.mark.parametrize("name", ABLATIONS)
def test_every_ablation_composes(name):
    from thor2exp.config import build_params, to_plain
    from thor2exp.data.datamodules import colornet_params, describe_params
    from thor2exp.eval.evaluate import EvalParams

    text = (CONF / "ablation" / f"{name}.yaml").read_text()
    doc_lines = [ln for ln in text.splitlines() if ln.startswith("#") and "@package" not in ln]
    assert doc_lines and "spec" in " ".join(doc_lines).lower()  # one line of doc naming the spec item
    cfg = to_plain(compose_cfg("eval_app", ["library=x", "dataset.root=y", f"ablation={name}"]))
    assert cfg["ablation"] == name
    build_params(EvalParams, cfg["eval"], "eval")
    colornet_params(cfg["colornet"])
    d = describe_params(cfg["descriptor"])
    expect = {"no_object_unity": lambda: d.view.occlusion_flip is False and cfg["eval"]["layer_source"] == "max",
              "tops2_no_delta": lambda: d.descriptors.tops2.delta == "identity",
              "sigma2_005": lambda: d.descriptors.tops2.strip_width == 0.05,
              "sigma2_010": lambda: d.descriptors.tops2.strip_width == 0.1,
              "phi_slice_fraction": lambda: d.descriptors.tops2.phi_norm == "slice_fraction",
              "reference_descriptors": lambda: d.cloud.boundary_compat and d.view.obb == "open3d"
              and d.cloud.voxel_order == "open3d",
              "colornet_grid16": lambda: cfg["colornet"]["grid_levels"] == 16,
              "colornet_grid64": lambda: cfg["colornet"]["grid_levels"] == 64,
              "colornet_arctan": lambda: cfg["colornet"]["hue_mode"] == "arctan",
              "thor": lambda: cfg["eval"]["methods"] == ["thor"],
              "m2_only": lambda: cfg["eval"]["methods"] == ["m2_only"],
              "fusion_per_set": lambda: cfg["eval"]["fusion"] == "per_set",
              "fusion_mean": lambda: cfg["eval"]["fusion"] == "mean",
              "fusion_product": lambda: cfg["eval"]["fusion"] == "product",
              "fusion_calibrated": lambda: cfg["eval"]["fusion"] == "calibrated",
              "fusion_percentile": lambda: cfg["eval"]["fusion"] == "percentile",
              "no_rule_codes": lambda: cfg["rules"]["mode"] == "none",
              "best_checkpoint": lambda: cfg["expect_weights"] == "best",
              "bn_recalibration": lambda: cfg["bn_statistics"] == "recalibrated",
              "thor2": lambda: cfg["eval"]["fusion"] == "final" and len(cfg["eval"]["methods"]) == 3}
    assert expect[name]()
    assert set(expect) == set(ABLATIONS)


#: ablations that change only the evaluation (or test-time descriptors): they run with the library of ``setup``
EVAL_ONLY = ("thor", "m2_only", "thor2", "fusion_per_set", "fusion_mean", "fusion_product", "fusion_calibrated",
             "fusion_percentile", "no_rule_codes", "no_object_unity", "bn_recalibration")
#: the others need a library trained with their settings; the default suite trains one for these two (the
#: colour-network ablations build real 16 / 64-level networks: slow)
OWN_LIBRARY_FAST = ("tops2_no_delta", "best_checkpoint")


def _tiny_library(setup, eval_cfg, root: Path, weights: str = "last") -> Path:
    """A library trained on ``setup``'s views with the descriptor / colour-network settings of ``eval_cfg``:
    both families, the three view sets, L = 1 only, one epoch (evaluations then use L = 1)."""
    from omegaconf import OmegaConf

    from thor2exp.models.app import run_train

    cfg = compose_cfg("train_app", [f"dataset.root={setup['base'] / 'views'}", f"cache_dir={setup['cache']}",
                                    f"library_dir={root / 'lib'}", "progress=false", "train.epochs=1",
                                    "batch_size=64", "layers=[1]", f"train.weights={weights}"])
    cfg.descriptor = OmegaConf.create(OmegaConf.to_container(eval_cfg.descriptor))
    cfg.colornet = OmegaConf.create(OmegaConf.to_container(eval_cfg.colornet))
    run_train(cfg, root / "train_run")
    return root / "lib"


def _run_ablation(setup, name, tmp_path):
    from thor2exp.eval.app import run_eval

    overrides = [f"ablation={name}", "figures=false"]
    if name.startswith("colornet_"):  # the ablation's own grid, not the small test network's
        over = [o for o in eval_over(setup, *overrides) if not o.startswith("colornet.grid_levels")]
    else:
        over = eval_over(setup, *overrides)
    cfg = compose_cfg("eval_app", over)
    if name not in EVAL_ONLY:
        lib = _tiny_library(setup, cfg, tmp_path, "best" if name == "best_checkpoint" else "last")
        cfg = compose_cfg("eval_app", [o for o in over if not o.startswith("library=")] + [f"library={lib}"])
    s = run_eval(cfg, tmp_path / "run")
    doc = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert s["evaluated"] >= 1 and doc["counts"]["evaluated"] == s["evaluated"]
    assert doc["keys"]["eval"]["descriptor_key"] == doc["keys"][sorted(set(doc["keys"]) - {"eval"})[0]][
        "descriptor_key"]
    return s, doc


@pytest.mark.parametrize("name", EVAL_ONLY + OWN_LIBRARY_FAST)
def test_ablation_runs_through_the_evaluation(setup, tmp_path, name):
    s, doc = _run_ablation(setup, name, tmp_path)
    methods = {"thor": ["thor"], "m2_only": ["m2_only"]}.get(name, ["thor", "m2_only", "thor2"])
    assert sorted(doc["methods"]) == sorted(methods)
    if name == "bn_recalibration":  # the same library, its recorded recalibrated BatchNorm statistics
        assert doc["bn_statistics"] == "recalibrated"
    if name == "no_object_unity":  # new test descriptors (a new cache entry), the library's key still fits
        meta = json.loads((Path(s["cache"]) / "meta.json").read_text())
        assert meta["config"]["describe"]["view"]["occlusion_flip"] is False
        assert s["prepare"]["units_computed"] >= 1 and doc["settings"]["layer_source"] == "max"
    if name in OWN_LIBRARY_FAST:  # the default library is refused (its descriptor key / its last-epoch weights)
        from thor2exp.eval.app import run_eval

        why = {"tops2_no_delta": "descriptor key mismatch", "best_checkpoint": r"expect_weights=best.*\['last'\]"}
        with pytest.raises(ConfigError, match=why[name]):
            run_eval(compose_cfg("eval_app", eval_over(setup, f"ablation={name}", "figures=false")),
                     tmp_path / "refused")


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(set(ABLATIONS) - set(EVAL_ONLY) - set(OWN_LIBRARY_FAST)))
def test_ablation_with_its_own_library_runs_through_the_evaluation(setup, tmp_path, name):
    _run_ablation(setup, name, tmp_path)


@pytest.mark.slow
def test_multirun_ablations_and_sigint(setup, tmp_path):
    import signal
    import time

    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-c", "from thor2exp.cli import evaluate; evaluate()"]
    # (hydra.sweep.dir given: conf/hydra/default.yaml's ${hydra:job.config_name} does not resolve at sweep time)
    proc = subprocess.run([*cmd, "-m", *eval_over(setup, "figures=false"), "ablation=thor,no_rule_codes",
                           f"hydra.sweep.dir={tmp_path / 'sweep'}"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=400)
    assert proc.returncode == 0, proc.stderr[-2000:]
    docs = sorted((tmp_path / "sweep").glob("*/metrics.json"))
    assert len(docs) == 2
    settings = sorted(json.loads(p.read_text())["settings"]["rules"]["mode"] for p in docs)
    assert settings == ["auto", "none"]
    # Ctrl-C while the app runs: it stops, and no half-written metrics file is left
    p = subprocess.Popen([*cmd, *eval_over(setup, "figures=false")], env=dict(env, THOR2EXP_OUTPUTS=str(tmp_path / "o2")),
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(4.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    if p.returncode == 0:  # finished before the signal arrived: then everything must be there
        assert len(list((tmp_path / "o2").rglob("metrics.json"))) == 1
    else:
        assert not list((tmp_path / "o2").rglob("metrics.json")) and not list((tmp_path / "o2").rglob("*.tmp*"))


@pytest.mark.slow
def test_fusion_study_of_a_thor2_eval_sweep_as_subprocesses(setup, tmp_path):
    """The fusion study (issue 22; its other tests: tests/test_fusion_study.py): thor2-eval -m over three rules on
    the fixture's library, then thor2-fusion-study on the sweep folder: the replicate is the library, the table has
    the three rules, and its numbers are the evaluations' own."""
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    sweep = tmp_path / "sweep"
    p = subprocess.run([sys.executable, "-c", "from thor2exp.cli import evaluate; evaluate()", "-m",
                        *eval_over(setup, "figures=false"), "ablation=thor2,fusion_product,fusion_calibrated",
                        f"hydra.sweep.dir={sweep}"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    q = subprocess.run([sys.executable, "-c", "from thor2exp.cli import fusion_study; fusion_study()", str(sweep),
                        "--require-reused"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert q.returncode == 0, q.stderr[-3000:]
    assert "1 replicate(s) (library " in q.stdout and "8 objects each" in q.stdout
    for lab in ("max (paper)", "product", "calibrated", "THOR (M1 only)", "M2 only", "oracle (either right)"):
        assert f"| {lab} |" in q.stdout
    assert "| percentile |" not in q.stdout and "validation fit: m1 T = " in q.stdout
    rows = list(csv.DictReader((sweep / "fusion_study.csv").read_text().splitlines()))
    paper = {r["column"]: r for r in rows if r["row"] == "THOR2 max (paper)" and r["replicate"] == "mean"}
    doc = json.loads((sweep / "0" / "metrics.json").read_text())  # job 0: ablation thor2
    assert doc["settings"]["fusion"] == "final"
    assert float(paper["All"]["accuracy"]) == pytest.approx(doc["methods"]["thor2"]["accuracy"]["All"]["All"]
                                                            ["accuracy"])
    oracle = {r["column"]: r for r in rows if r["row"] == "oracle (either right)" and r["replicate"] == "mean"}
    assert float(oracle["All"]["accuracy"]) == pytest.approx(doc["fusion"]["oracle"]["All"]["All"]["accuracy"])
