"""thor2-eval end to end: a library trained on fabricated views, a fabricated UW-IS-layout scene set, the app in
process and as a subprocess, bad input, the LightningModule under trainer.test, and every ablation config."""

from __future__ import annotations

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


def eval_over(s, *extra, library=None):
    return [f"library={library or s['train_run']}", f"dataset.root={s['scenes']}", f"cache_dir={s['cache']}",
            s["grid"], "scenes_per_condition=1", "eval.bootstrap_resamples=200", f"rules.dimensions={s['dims']}",
            *extra]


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
              "no_rule_codes": lambda: cfg["rules"]["mode"] == "none",
              "best_checkpoint": lambda: cfg["expect_weights"] == "best",
              "thor2": lambda: cfg["eval"]["fusion"] == "final" and len(cfg["eval"]["methods"]) == 3}
    assert expect[name]()
    assert set(expect) == set(ABLATIONS)


#: ablations that change only the evaluation (or test-time descriptors): they run with the library of ``setup``
EVAL_ONLY = ("thor", "m2_only", "thor2", "fusion_per_set", "fusion_mean", "no_rule_codes", "no_object_unity")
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
