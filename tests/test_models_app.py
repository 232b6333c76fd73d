"""thor2-train: the model library from fabricated descriptor caches (in-process and as a subprocess)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from safetensors.torch import load_file, save_file

from fabricate import make_synthetic_library
from thor2exp.errors import ConfigError
from thor2exp.models.app import run_train
from thor2exp.models.data import check_training_classes, library_data
from thor2exp.models.library import ModelLibrary, load_model

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
AZ = tuple(range(0, 360, 45))
POL = (40, 90, 140)


def compose_cfg(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train_app", overrides=overrides)


@pytest.fixture(scope="module")
def small_net(tmp_path_factory):
    from thor2exp.testing.color import SMALL_PARAMS, small_network

    base = tmp_path_factory.getbasetemp() / "small_colornet"
    net = small_network(base)
    return {"params": {"grid_levels": SMALL_PARAMS.grid_levels}, "dir": base / net.key, "key": net.key}


@pytest.fixture(scope="module")
def lib(tmp_path_factory, small_net):
    """Two boxes x 8 azimuths x 3 polar angles, described once (TOPS + TOPS2 with the small colour network)."""
    root = tmp_path_factory.mktemp("trainlib")
    make_synthetic_library(root / "views", azimuths=AZ, polars=POL, size=(100, 75))
    cache = root / "cache"
    shutil.copytree(small_net["dir"], cache / "colornet" / small_net["key"])
    data = library_data("m2", "front", str(root / "views"), str(cache), colornet=small_net["params"])
    return {"views": root / "views", "cache": cache, "data": data, "net": small_net}


def base_overrides(lib, tmp: Path, *extra: str) -> list[str]:
    return [f"dataset.root={lib['views']}", f"cache_dir={lib['cache']}", f"library_dir={tmp / 'library'}",
            f"colornet.grid_levels={lib['net']['params']['grid_levels']}", "progress=false", "train.epochs=2",
            "batch_size=16", *extra]


def test_library_data_adapter(lib):
    d = lib["data"]
    n_c = d.datamodule.train_set.embeddings.shape[2]
    assert d.kind == "tops2" and d.per_layer_dim == 1024 + n_c * 31 and d.class_names == ("red_box", "blue_slab")
    assert d.max_layers == int(d.datamodule.entry.small("n_layers").max()) >= 1
    assert d.colornet_key == lib["net"]["key"] and d.nonfinite == 0
    x, y = next(iter(d.datamodule.train_dataloader()))
    assert x.shape[1] == d.max_layers * d.per_layer_dim


def test_a_class_without_training_samples_is_an_error_naming_it(lib):
    check_training_classes(np.array([0, 1, 1, 0]), ("red_box", "blue_slab"), "top", "entry")
    with pytest.raises(ConfigError, match=r"view set 'top' of /c/e: no training samples for class\(es\) \['blue_slab'\]"):
        check_training_classes(np.array([0, 0, 2]), ("red_box", "blue_slab", "mug"), "top", "/c/e")
    with pytest.raises(ConfigError, match="unknown_family|family='m3'"):
        library_data("m3", "top", str(lib["views"]), str(lib["cache"]))


def test_train_app_library_load_skip_and_metrics(lib, tmp_path, capsys):
    lmax = lib["data"].max_layers
    assert lmax >= 2
    over = base_overrides(lib, tmp_path, "family=[m1,m2]", "view_set=front", f"layers=[1,{lmax}]")
    s = run_train(compose_cfg(over), tmp_path / "run1")
    assert len(s["trained"]) == 4 and all(j["skipped"] == [] for j in s["jobs"])
    lib_dir = tmp_path / "library"
    info = json.loads((lib_dir / "m2" / "front" / f"L{lmax}" / "model.json").read_text())
    assert info["class_names"] == ["red_box", "blue_slab"] and info["layers"] == lmax
    assert info["input_dim"] == lmax * lib["data"].per_layer_dim and info["descriptor_key"] == lib["data"].descriptor_key
    assert info["colornet_key"] == lib["net"]["key"] and info["seed"] == 0 and info["epochs"] == 2
    assert info["git"]["commit"] and set(info["metrics"]) == {"train/loss", "train/acc", "val/loss", "val/acc"}
    assert 0.0 <= info["metrics"]["val/acc"] <= 1.0 and info["architecture"]["params"]["bn_momentum"] == 0.01
    csvs = list((tmp_path / "run1" / "logs").rglob("metrics.csv"))
    assert csvs and "val/acc/L1" in csvs[0].read_text().splitlines()[0]
    library = ModelLibrary.load(lib_dir)
    assert sorted(library) == sorted((f, "front", v) for f in ("m1", "m2") for v in (1, lmax))
    m = library[("m1", "front", 1)]
    state = load_file(str(m.path / "weights.safetensors"))
    assert all(torch.equal(state[k], v) for k, v in m.model.state_dict().items())
    x, y = next(iter(lib["data"].datamodule.val_dataloader()))
    assert m.model.predict_proba(x[:, :1024]).shape == (len(y), 2)
    library.check_data(lib["data"].descriptor_key, lib["net"]["key"])
    with pytest.raises(ConfigError, match="descriptor_key 'other'"):
        library.check_data("other", lib["net"]["key"])
    again = run_train(compose_cfg(over), tmp_path / "run2")
    assert again["trained"] == [] and all(j["skipped"] == [1, lmax] for j in again["jobs"])
    assert "skipped" in capsys.readouterr().out


def test_group_through_the_app_equals_one_model_at_a_time(lib, tmp_path):
    a = tmp_path / "a"
    b = tmp_path / "b"
    run_train(compose_cfg(base_overrides(lib, a, "family=m1", "view_set=top", "group=true", "layers=[1,2,3]")),
              a / "run")
    run_train(compose_cfg(base_overrides(lib, b, "family=m1", "view_set=top", "group=false", "layers=[1,2,3]")),
              b / "run")
    for v in (1, 2, 3):
        wa = load_file(str(a / "library" / "m1" / "top" / f"L{v}" / "weights.safetensors"))
        wb = load_file(str(b / "library" / "m1" / "top" / f"L{v}" / "weights.safetensors"))
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa), v


def test_groups_trained_in_parallel_processes_equal_the_sequential_run(lib, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    over = ("family=[m1,m2]", "view_set=front", "layers=[1,2]")
    sa = run_train(compose_cfg(base_overrides(lib, a, *over, "jobs=1")), a / "run")
    sb = run_train(compose_cfg(base_overrides(lib, b, *over, "jobs=2")), b / "run")
    assert [(t["family"], t["layers"]) for t in sb["trained"]] == [(t["family"], t["layers"]) for t in sa["trained"]]
    for fam in ("m1", "m2"):
        for v in (1, 2):
            wa = load_file(str(a / "library" / fam / "front" / f"L{v}" / "weights.safetensors"))
            wb = load_file(str(b / "library" / fam / "front" / f"L{v}" / "weights.safetensors"))
            assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa), (fam, v)
            ia = json.loads((a / "library" / fam / "front" / f"L{v}" / "model.json").read_text())
            ib = json.loads((b / "library" / fam / "front" / f"L{v}" / "model.json").read_text())
            assert ia["metrics"] == ib["metrics"] and ia["nonfinite_replaced"] == ib["nonfinite_replaced"] == 0
    with pytest.raises(ConfigError, match="train_app.jobs=0"):
        run_train(compose_cfg(base_overrides(lib, b, *over, "jobs=0")), b / "run2")


def test_model_folder_errors(lib, tmp_path):
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=side", "layers=[1]")
    run_train(compose_cfg(over), tmp_path / "run")
    folder = tmp_path / "library" / "m1" / "side" / "L1"
    mj = folder / "model.json"
    info = json.loads(mj.read_text())
    mj.write_text(json.dumps(dict(info, descriptor_key="0123abcd")))
    with pytest.raises(ConfigError) as e:
        run_train(compose_cfg(over), tmp_path / "run2")
    assert "0123abcd" in str(e.value) and lib["data"].descriptor_key in str(e.value)
    mj.write_text(json.dumps(dict(info, colornet_key="feedbeef")))
    with pytest.raises(ConfigError, match="feedbeef.*" + lib["net"]["key"]):
        run_train(compose_cfg(over), tmp_path / "run3")
    mj.write_text(json.dumps(info))
    w = load_file(str(folder / "weights.safetensors"))
    w["linears.0.weight"] = torch.zeros(512, 99)
    save_file(w, str(folder / "weights.safetensors"))
    with pytest.raises(ConfigError, match=r"linears.0.weight.*\[512, 99\]"):
        load_model(folder)


def test_bad_logger_trainer_and_missing_cache(lib, tmp_path):
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=front")
    with pytest.raises(ConfigError, match="logger.name='tensorboard'.*csv"):
        run_train(compose_cfg(over + ["logger.name=tensorboard"]), tmp_path / "r")
    with pytest.raises(ConfigError, match="trainer.name='tpu'"):
        run_train(compose_cfg(over + ["trainer.name=tpu"]), tmp_path / "r")
    with pytest.raises(ConfigError, match="thor2-prepare"):
        run_train(compose_cfg(over + [f"cache_dir={tmp_path / 'empty'}", "prepare=false"]), tmp_path / "r")
    proc = subprocess.run([sys.executable, "-c", "from thor2exp.cli import train; train()", *over, "trainer=tpu"],
                          capture_output=True, text=True, env=_env(tmp_path), cwd=ROOT, timeout=120)
    assert proc.returncode != 0 and "trainer/tpu" in proc.stderr and "ddp" in proc.stderr


def test_nan_descriptors_are_replaced_and_counted_and_corrupt_cache_fails(lib, tmp_path):
    cache = tmp_path / "cache"
    shutil.copytree(lib["cache"], cache)
    entry = Path(lib["data"].cache_path)
    unit = sorted((cache / entry.relative_to(lib["cache"]) / "units").iterdir())[0]
    arr = np.load(unit / "images.npy", mmap_mode="r+")
    arr[0, 0, 0, :5] = np.nan
    arr[1, 0, 3, 3] = np.inf
    arr.flush()
    del arr
    d = library_data("m1", "front", str(lib["views"]), str(cache), colornet=lib["net"]["params"], prepare=False)
    rows = set(d.datamodule.rows.rows.tolist())
    assert d.nonfinite == 5 * (0 in rows) + (1 in rows) and d.nonfinite > 0
    x = d.datamodule.train_set.features(np.arange(len(d.datamodule.train_set)))
    assert np.isfinite(x).all()
    (unit / "images.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(ConfigError, match="cannot be used"):
        library_data("m1", "front", str(lib["views"]), str(cache), colornet=lib["net"]["params"], prepare=False)


def _env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + str(ROOT / "tests") + os.pathsep + env.get("PYTHONPATH", "")
    env["THOR2EXP_OUTPUTS"] = str(tmp_path / "outputs")
    env["OMP_NUM_THREADS"] = "1"
    return env


def test_killed_run_resumes_from_its_checkpoint(lib, tmp_path):
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=top", "layers=[1]", "train.epochs=15",
                          "logger=csv")
    cmd = [sys.executable, "-c", "from thor2exp.cli import train; train()", *over]
    ckpt = tmp_path / "library" / "m1" / "top" / "_work" / "L1" / "last.ckpt"
    proc = subprocess.Popen(cmd, env=_env(tmp_path), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    while not ckpt.exists() and proc.poll() is None and time.time() - t0 < 120:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert ckpt.exists(), proc.stderr.read().decode()[-2000:]
    saved_epoch = torch.load(str(ckpt), map_location="cpu", weights_only=True)["epoch"]
    assert saved_epoch < 14
    assert not (ckpt.parent.parent.parent / "L1" / "model.json").exists()
    run_train(compose_cfg(over), tmp_path / "rerun")  # the rerun (in-process: one interpreter start less)
    info = json.loads((tmp_path / "library" / "m1" / "top" / "L1" / "model.json").read_text())
    assert info["resumed"] is True and info["epochs"] == 15 and not ckpt.exists()


_WANDB_SCRIPT = r'''
import json, socket, sys
from pathlib import Path
calls = []
_connect = socket.socket.connect
def guard(self, addr):
    calls.append([int(self.family), str(addr)])
    if self.family in (socket.AF_INET, socket.AF_INET6) and addr[0] not in ("127.0.0.1", "::1", "localhost"):
        raise OSError(f"network blocked by the test: {addr}")
    return _connect(self, addr)
socket.socket.connect = guard
import test_models_app as T
T.run_train(T.compose_cfg(sys.argv[2:]), Path(sys.argv[1]))
print("@@CALLS@@" + json.dumps(calls))
'''


def test_wandb_logger_is_offline_inside_the_run_folder_and_opens_no_network_socket(lib, tmp_path):
    script = tmp_path / "wb.py"
    script.write_text(_WANDB_SCRIPT)
    env = _env(tmp_path)
    env["HOME"] = str(tmp_path / "home")
    for k in [k for k in env if k.startswith("WANDB_")]:
        del env[k]
    run = tmp_path / "run"
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=top", "layers=[1]", "train.epochs=1", "logger=wandb")
    proc = subprocess.run([sys.executable, str(script), str(run), *over], env=env, cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    calls = json.loads(proc.stdout.split("@@CALLS@@")[-1].strip().splitlines()[0])
    import socket

    assert all(fam == int(socket.AF_UNIX) for fam, _ in calls), calls  # only wandb's local service socket
    runs = list((run / "logs" / "m1" / "top" / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("run-*.wandb"))
    assert not (tmp_path / "home" / ".cache" / "wandb").exists() and not (tmp_path / "home" / ".config" / "wandb").exists()
    assert (tmp_path / "library" / "m1" / "top" / "L1" / "model.json").is_file()


@pytest.mark.slow  # ~15 s (two gloo ranks); the single-process training paths stay in the default suite
def test_ddp_on_cpu_with_two_gloo_processes(lib, tmp_path):
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=top", "layers=[1,2]", "train.epochs=2", "trainer=ddp",
                          f"hydra.run.dir={tmp_path / 'run'}")
    proc = subprocess.run([sys.executable, "-m", "thor2exp.models", *over], env=_env(tmp_path), cwd=ROOT,
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "distributed_backend=gloo" in proc.stdout + proc.stderr and "Starting with 2 processes" in proc.stdout + proc.stderr
    assert (tmp_path / "run" / "train_ddp_process_1.log").is_file()  # the second rank ran
    for v in (1, 2):
        info = json.loads((tmp_path / "library" / "m1" / "top" / f"L{v}" / "model.json").read_text())
        assert info["epochs"] == 2 and 0.0 <= info["metrics"]["val/acc"] <= 1.0
    s = json.loads((tmp_path / "run" / "train_summary.json").read_text())
    assert [t["layers"] for t in s["trained"]] == [1, 2]


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_multirun_launchers_train_the_six_jobs(lib, tmp_path, launcher):
    over = base_overrides(lib, tmp_path, "family=m1,m2", "view_set=front,side,top", "layers=[1]", "train.epochs=1",
                          f"hydra/launcher={launcher}", f"hydra.sweep.dir={tmp_path / 'sweep'}")
    over += ["hydra.launcher.n_jobs=2"] if launcher == "joblib" else ["hydra.launcher.timeout_min=10"]
    proc = subprocess.run([sys.executable, "-m", "thor2exp.models", "-m", *over], env=_env(tmp_path), cwd=ROOT,
                          capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lib_models = ModelLibrary.load(tmp_path / "library")
    assert sorted(lib_models) == sorted((f, v, 1) for f in ("m1", "m2") for v in ("front", "side", "top"))
    assert len([p for p in (tmp_path / "sweep").iterdir() if p.is_dir() and p.name.isdigit()]) == 6


def test_sigint_and_sigterm_stop_without_a_model_folder_and_keep_the_checkpoint(lib, tmp_path):
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=top", "layers=[1]", "train.epochs=300")
    ckpt = tmp_path / "library" / "m1" / "top" / "_work" / "L1" / "last.ckpt"
    for sig in (signal.SIGINT, signal.SIGTERM):
        ckpt.unlink(missing_ok=True)
        proc = subprocess.Popen([sys.executable, "-m", "thor2exp.models", *over], env=_env(tmp_path), cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        t0 = time.time()
        while not ckpt.exists() and proc.poll() is None and time.time() - t0 < 120:
            time.sleep(0.02)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode != 0 and ckpt.exists(), (sig, err[-2000:])
        assert not (tmp_path / "library" / "m1" / "top" / "L1").exists()
        assert "no model folder was written" in err and str(ckpt) in err


def test_ctrl_c_stops_parallel_groups_keeps_their_checkpoints_and_leaves_no_worker(lib, tmp_path):
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=[front,top]", "layers=[1]", "train.epochs=300",
                          "jobs=2")
    work = tmp_path / "library" / "m1"
    ckpts = [work / vs / "_work" / "L1" / "last.ckpt" for vs in ("front", "top")]
    proc = subprocess.Popen([sys.executable, "-m", "thor2exp.models", *over], env=_env(tmp_path), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    t0 = time.time()
    while not all(c.exists() for c in ckpts) and proc.poll() is None and time.time() - t0 < 180:
        time.sleep(0.05)
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    workers = [int(p) for p in children if "resource_tracker" not in Path(f"/proc/{p}/cmdline").read_text()]
    os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C: the whole process group
    _, err = proc.communicate(timeout=120)
    assert proc.returncode != 0 and all(c.exists() for c in ckpts), err[-2000:]
    assert "no model folder was written" in err and "m1/front/L1" in err and "m1/top/L1" in err, err[-2000:]
    assert not any((work / vs / "L1").exists() for vs in ("front", "top"))
    t0 = time.time()
    while any(Path(f"/proc/{p}").exists() for p in workers) and time.time() - t0 < 15:
        time.sleep(0.1)
    assert len(workers) == 2 and not any(Path(f"/proc/{p}").exists() for p in workers), workers
