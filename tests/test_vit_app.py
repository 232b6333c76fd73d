"""thor2-vit (models/vit_app.py): a tiny-ViT fast_dev_run per ViT experiment config, the missing-manifest error,
a short real training (model folder, skip on rerun, determinism), evaluation rows, and the app as a subprocess."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from fabricate import make_synthetic_library, make_uwis_tree, make_ycb_tree, small_intrinsics
from thor2exp.errors import ConfigError
from thor2exp.models.vit_app import load_vit, resolve_precision, run_vit

REPO = Path(__file__).resolve().parents[1]
BOXES = (("red_box", (0.10, 0.06, 0.04), (200, 30, 30)), ("blue_slab", (0.12, 0.12, 0.02), (40, 60, 210)))
SMALL = ["model.embed_dim=32", "model.depth=1", "model.num_heads=2", "model.img_size=32", "crops.size=32"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("vitapp")
    make_synthetic_library(root / "lib", objects=BOXES, azimuths=(0, 90, 180, 270), polars=(40, 90, 140),
                           size=(80, 60))
    make_ycb_tree(root / "ycb", objects=(("001_red_box", "red_box", 5), ("002_blue_slab", "blue_slab", 5)),
                  size=(40, 30))
    make_uwis_tree(root / "scenes", videos=(41,), frames=1, objects=(("red_box", 1), ("blue_slab", 2), ("mug", 3)),
                   size=(64, 48), dataset_yaml={"classes": ["red_box", "blue_slab", "mug"],
                                                "intrinsics": small_intrinsics().to_dict()})
    return root


def _cfg(data, tmp, overrides):
    base = [f"dataset.root={data / 'lib'}", f"cache_dir={data / 'cache'}", f"output_root={tmp / 'vit'}",
            "vit_model=tiny", "batch_size=4", "progress=false"]
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        return compose("vit_app", base + list(overrides))


@pytest.mark.parametrize("experiment", ["vit_synthetic", "vit_real20", "vit_real100", "vit_demo"])
def test_fast_dev_run_per_experiment(data, tmp_path, experiment):
    over = [f"experiment={experiment}", "trainer.fast_dev_run=true"]
    if experiment in ("vit_real20", "vit_real100"):
        over.append(f"real.root={data / 'ycb'}")
    else:
        over += ["eval_dataset._target_=uwis", f"eval_dataset.root={data / 'scenes'}"]
    cfg = _cfg(data, tmp_path, over)
    assert cfg.model.arch == "vit_tiny_patch16_224" and cfg.crops.size == 224
    s = run_vit(cfg, tmp_path / "run")
    assert s["fast_dev_run"] and s["model_dir"] is None and not any((tmp_path / "vit").rglob("model.json"))
    assert np.isfinite(s["metrics"]["train/loss"])
    want_real = {"vit_synthetic": 0, "vit_real20": 2, "vit_real100": 10, "vit_demo": 0}[experiment]
    assert s["data"]["real"] == want_real
    assert s["precision"] == resolve_precision("auto")
    assert "not the paper's pretrained ViT-B/16" in s["note"]
    if experiment in ("vit_synthetic", "vit_demo"):
        e = s["eval"]
        assert e["objects"] == 2 and e["unknown_class"] == 1  # mug is no class of the library
        rows = list(csv.DictReader((tmp_path / "run" / "vit_predictions.csv").read_text().splitlines()))
        assert [r["status"] for r in rows] == ["evaluated", "evaluated", "unknown_class"]
        assert rows[0]["vit_label"] in ("red_box", "blue_slab") and 0 < float(rows[0]["vit_prob"]) <= 1


@pytest.mark.parametrize("experiment", ["vit_real20", "vit_real100"])
def test_real_experiments_without_manifest_stop_clearly(data, tmp_path, experiment):
    cfg = _cfg(data, tmp_path, [f"experiment={experiment}", "trainer.fast_dev_run=true"])
    with pytest.raises(ConfigError, match="YCB real-image manifest: pass real.root="):
        run_vit(cfg, tmp_path / "run")


def test_training_writes_model_skips_on_rerun_and_is_deterministic(data, tmp_path):
    over = SMALL + ["experiment=vit_synthetic", "train.epochs=2", "train.warmup_epochs=1", "trainer.accelerator=cpu"]
    s = run_vit(_cfg(data, tmp_path, over), tmp_path / "r1")
    out = Path(s["model_dir"])
    assert s["trained"] and (out / "model.safetensors").is_file() and not (out / "_work").exists()
    assert {"train/loss", "train/acc", "val/loss", "val/acc"} <= set(s["metrics"])
    assert list((tmp_path / "r1" / "logs").rglob("metrics.csv"))
    s2 = run_vit(_cfg(data, tmp_path, over), tmp_path / "r2")
    assert not s2["trained"] and s2["metrics"] == s["metrics"]
    s3 = run_vit(_cfg(data, tmp_path, over + ["name=again"]), tmp_path / "r3")
    a = (out / "model.safetensors").read_bytes()
    b = (Path(s3["model_dir"]) / "model.safetensors").read_bytes()
    assert a == b  # same config + seed -> identical weights on CPU
    vit, meta = load_vit(out)
    assert meta["class_names"] == ["red_box", "blue_slab"] and meta["epochs"] == 2
    with pytest.raises(ConfigError, match="other settings"):
        run_vit(_cfg(data, tmp_path, over + ["train.lr=0.01"]), tmp_path / "r4")
    # integrity: the weights' SHA-256 is in model.json and checked; both files get the same mode
    import hashlib

    from thor2exp.errors import DatasetError

    w, mj = out / "model.safetensors", out / "model.json"
    assert meta["sha256"] == {"model.safetensors": hashlib.sha256(w.read_bytes()).hexdigest()}
    assert w.stat().st_mode & 0o777 == mj.stat().st_mode & 0o777
    blob = bytearray(w.read_bytes())
    blob[-3] ^= 0x01
    w.write_bytes(bytes(blob))
    with pytest.raises(DatasetError, match=r"model.safetensors: SHA-256 differs"):
        load_vit(out)
    mj.write_text('"a string"')
    with pytest.raises(DatasetError, match=r"model.json: a JSON str, not the object"):
        load_vit(out)


def test_bad_keys_fail_naming_themselves(data, tmp_path):
    with pytest.raises(ConfigError, match="fast_dev_rn"):
        run_vit(_cfg(data, tmp_path, ["+trainer.fast_dev_rn=true"]), tmp_path / "run")
    with pytest.raises(ConfigError, match="img_size"):
        run_vit(_cfg(data, tmp_path, ["crops.size=32", "trainer.fast_dev_run=true"]), tmp_path / "run")


@pytest.mark.slow  # ~12 s (CI runs it; the in-process ViT app tests stay)
def test_app_as_subprocess(data, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    args = [sys.executable, "-c", "from thor2exp.cli import vit; vit()", "-m", f"dataset.root={data / 'lib'}",
            f"cache_dir={data / 'cache'}", "experiment=vit_synthetic", "trainer.fast_dev_run=true",
            "batch_size=2", "progress=false", "seed=0,1", f"hydra.sweep.dir={tmp_path / 'sweep'}", *SMALL]
    p = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.count("thor2-vit vit_synthetic: fast_dev_run trained") == 2
    assert len(list((tmp_path / "sweep").rglob("vit_summary.json"))) == 2


@pytest.mark.slow  # ~13 s: two subprocess trainings (CI runs it)
def test_sigint_keeps_the_epoch_checkpoint_and_a_rerun_resumes(data, tmp_path):
    import signal
    import time

    env = dict(os.environ, PYTHONPATH=str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    over = ["experiment=vit_synthetic", "train.epochs=15", "trainer.accelerator=cpu", "batch_size=4", *SMALL]
    args = [sys.executable, "-c", "from thor2exp.cli import vit; vit()", f"dataset.root={data / 'lib'}",
            f"cache_dir={data / 'cache'}", f"output_root={tmp_path / 'vit'}", "progress=false", "vit_model=tiny", *over]
    ckpt = tmp_path / "vit" / "vit_synthetic" / "seed0" / "_work" / "last.ckpt"
    p = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t0 = time.time()
        while not ckpt.is_file() and p.poll() is None and time.time() - t0 < 240:
            time.sleep(0.2)
        assert ckpt.is_file(), "no epoch checkpoint appeared"
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    line = [ln for ln in out.splitlines() if ln.startswith("thor2-vit:")]
    assert p.returncode == 130 and len(line) == 1 and "stopped by SIGINT" in line[0], out[-2000:]
    assert f"checkpoint {ckpt} (after epoch" in line[0] and "Traceback" not in out
    assert not any(b in out for b in ("GPU available", "TPU available", "litlogger", "LeafSpec", "Epoch ")), out[-2000:]
    assert ckpt.is_file() and not (ckpt.parent.parent / "model.json").is_file()
    assert not [f for f in ckpt.parent.iterdir() if "tmp" in f.name]
    s = run_vit(_cfg(data, tmp_path, over), tmp_path / "rerun")
    assert s["trained"] and s["resumed"] and (ckpt.parent.parent / "model.json").is_file() and not ckpt.exists()


def test_demo_experiment_is_a_tiny_vit_and_says_so(tmp_path, monkeypatch):
    monkeypatch.setenv("THOR2EXP_OUTPUTS", str(tmp_path / "o"))
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("vit_app", ["experiment=vit_demo"])
    assert cfg.model.arch == "vit_tiny_patch16_224" and cfg.model.weights is None
    assert cfg.dataset.root == str(tmp_path / "o" / "default" / "views")
    assert cfg.eval_dataset.root == str(tmp_path / "o" / "default" / "scenes") and cfg.train.epochs == 3
    from thor2exp.models.vit_app import _format

    s = {"name": "vit_demo", "fast_dev_run": False, "trained": True, "data": {"train": 1, "real": 0, "val": 1},
         "metrics": {}, "precision": "32-true", "seconds": 1.0, "note": "x is not the paper's pretrained ViT-B/16"}
    assert "not the paper's pretrained ViT-B/16" in _format(s)


def test_real_root_without_manifest_names_the_file(data, tmp_path):
    from thor2exp.errors import DatasetError

    (tmp_path / "empty").mkdir()
    cfg = _cfg(data, tmp_path, ["experiment=vit_real20", f"real.root={tmp_path / 'empty'}",
                                "trainer.fast_dev_run=true"])
    with pytest.raises(DatasetError, match="manifest.yaml.*YCB image manifest"):
        run_vit(cfg, tmp_path / "run")


def test_precision_auto_is_bf16_mixed_with_cuda(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_precision("auto") == "bf16-mixed"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_precision("auto") == "32-true" and resolve_precision("16-mixed") == "16-mixed"
