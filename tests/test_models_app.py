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


@pytest.mark.slow  # ~25 s: jobs=2 and jobs=1 trainings as subprocesses (CI runs it)
def test_groups_trained_in_parallel_processes_equal_the_sequential_run(lib, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    from thor2exp.models.workers import thread_plan

    over = ("family=[m1,m2]", "view_set=front", "layers=[1,2]")
    # float results depend on the thread count: the sequential run uses the workers' count (with or without
    # OMP_NUM_THREADS in the environment)
    threads = torch.get_num_threads()
    torch.set_num_threads(thread_plan(2)["threads"])
    try:
        sa = run_train(compose_cfg(base_overrides(lib, a, *over, "jobs=1")), a / "run")
    finally:
        torch.set_num_threads(threads)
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
    import hashlib  # a consistent folder (checksum recorded) whose tensors do not fit the architecture

    mj.write_text(json.dumps(dict(info, sha256={"weights.safetensors": hashlib.sha256(
        (folder / "weights.safetensors").read_bytes()).hexdigest()})))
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


@pytest.mark.slow  # ~7 s: SIGKILL + resume; resume equality stays default (test_resume_is_bit_identical_...)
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


@pytest.mark.slow  # ~9 s: wandb offline start-up (CI runs it)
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
    # Lightning's "distributed_backend=gloo" / "Starting with 2 processes" lines are silenced (issue 21): the
    # second rank's own log file shows that it ran
    assert (tmp_path / "run" / "train_ddp_process_1.log").is_file()
    assert "GPU available" not in proc.stdout + proc.stderr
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


# -- signals, resume, reuse rules, integrity, full disks, output (issue 21) ------------------------------------------
BOILERPLATE = ("GPU available", "TPU available", "litlogger", "LeafSpec", "log_every_n_steps", "Trainer.fit",
               "Received SIGTERM", "Traceback")


def _weights(lib_dir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(lib_dir)): p.read_bytes() for p in sorted(lib_dir.rglob("weights.safetensors"))}


def _train_cmd(over: list[str]) -> list[str]:
    return [sys.executable, "-c", "from thor2exp.cli import train; train()", *over]


def _wait(cond, proc, timeout: float = 180.0, what: str = "") -> None:
    t0 = time.time()
    while not cond() and proc.poll() is None and time.time() - t0 < timeout:
        time.sleep(0.02)
    assert cond(), f"{what} did not happen (rc={proc.poll()})"


def _named_checkpoints(line: str, lib_dir: Path) -> list[Path]:
    import re

    return [lib_dir / m for m in re.findall(r"(\S+/_work/\S+/last\.ckpt)", line)]


@pytest.mark.slow  # ~15 s: two subprocess trainings (CI runs it)
def test_sigterm_and_sigint_ignored_at_start_exit_143_130_with_one_line(lib, tmp_path):
    """jobs=1: SIGTERM -> 143, SIGINT -> 130 (in a run started with SIGINT ignored, as `nohup ... &` does: the app
    installs its handler itself), one line naming the kept checkpoint, nothing else on screen."""
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=top", "layers=[1]", "train.epochs=300")
    ckpt = tmp_path / "library" / "m1" / "top" / "_work" / "L1" / "last.ckpt"
    ignore_int = lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)  # noqa: E731
    for sig, code, pre in ((signal.SIGTERM, 143, None), (signal.SIGINT, 130, ignore_int)):
        shutil.rmtree(tmp_path / "library", ignore_errors=True)
        proc = subprocess.Popen(_train_cmd(over), env=_env(tmp_path), cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, preexec_fn=pre)
        try:
            _wait(ckpt.exists, proc, what="the first checkpoint")
            proc.send_signal(sig)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        lines = [ln for ln in err.splitlines() if ln.startswith("thor2-train:")]
        assert proc.returncode == code and len(lines) == 1, (sig, proc.returncode, err[-3000:])
        assert f"stopped by {signal.Signals(sig).name}" in lines[0] and "to resume, run the same command" in lines[0]
        assert _named_checkpoints(lines[0], tmp_path / "library") == [ckpt] and ckpt.exists()
        assert not (tmp_path / "library" / "m1" / "top" / "L1").exists()
        assert not any(b in out + err for b in BOILERPLATE), (out + err)[-3000:]
        assert "models:" not in out + err  # progress=false: no bar
        assert not list((tmp_path / "library").rglob("*tmp*")) and not (ckpt.parent / ".lock").exists()


@pytest.mark.slow  # ~37 s: SIGTERM to the main PID with jobs=2 + bit-identical rerun (CI runs it)
def test_sigterm_to_the_main_pid_stops_every_worker_and_the_rerun_resumes_bit_identically(lib, tmp_path,
                                                                                            monkeypatch):
    """jobs=2: SIGTERM to the main process alone (not its group) -> 143 within 20 s, no worker left; the line names
    only checkpoints that exist; the rerun (jobs=2) resumes, and its weights equal an uninterrupted jobs=1 run's.
    The rerun also shows the workers' thread counts: max(1, cores // 2) each when OMP_NUM_THREADS is unset."""
    import psutil

    from thor2exp.models.workers import available_cores

    over = ["family=m1", "view_set=[front,top]", "layers=[1,2]", "train.epochs=30"]
    ref = tmp_path / "ref"
    # the reference trains in this process with the thread count the rerun's workers get (OMP_NUM_THREADS unset:
    # max(1, cores // 2)): float results depend on the thread count, so only equal counts can give equal weights
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, available_cores() // 2))
    try:
        run_train(compose_cfg(base_overrides(lib, ref, *over)), ref / "run")
    finally:
        torch.set_num_threads(threads)
    cfg = base_overrides(lib, tmp_path, *over, "jobs=2")
    lib_dir = tmp_path / "library"
    proc = subprocess.Popen(_train_cmd(cfg), env=_env(tmp_path), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _wait(lambda: any(lib_dir.rglob("last.ckpt")), proc, what="a checkpoint")
        workers = [c for c in psutil.Process(proc.pid).children(recursive=True)]
        t0 = time.time()
        os.kill(proc.pid, signal.SIGTERM)  # the main PID only, as `kill` or a scheduler does
        _, err = proc.communicate(timeout=60)
        seconds = time.time() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    # every child (the two workers, multiprocessing's resource tracker) is gone within 20 s of the signal
    _, alive = psutil.wait_procs(workers, timeout=max(0.1, 20 - (time.time() - t0)))
    line = [ln for ln in err.splitlines() if ln.startswith("thor2-train:")]
    assert proc.returncode == 143 and seconds < 20 and not alive, (proc.returncode, seconds, alive, err[-3000:])
    assert len(workers) >= 2 and len(line) == 1 and "stopped by SIGTERM" in line[0]
    named = _named_checkpoints(line[0], lib_dir)
    assert named and all(p.is_file() for p in named) and sorted(named) == sorted(lib_dir.rglob("last.ckpt")), line
    assert not list(lib_dir.rglob("*tmp*")) and not list(lib_dir.rglob(".lock"))
    assert not list(lib_dir.rglob("weights.safetensors"))  # stopped mid-way: nothing finished yet
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    s = run_train(compose_cfg(cfg), tmp_path / "rerun")
    want = max(1, available_cores() // 2)
    assert s["parallel"]["threads_per_job"] == want and s["parallel"]["worker_threads"] == [want], s["parallel"]
    resumed = {(t["family"], t["view_set"]) for t in s["trained"]
               if json.loads((lib_dir / t["family"] / t["view_set"] / f"L{t['layers']}" / "model.json").read_text())["resumed"]}
    assert resumed and s["parallel"]["jobs"] == 2
    a, b = _weights(ref / "library"), _weights(lib_dir)
    assert len(a) == 4 and a.keys() == b.keys() and all(a[k] == b[k] for k in a), [k for k in a if a[k] != b.get(k)]


@pytest.mark.slow  # ~14 s (CI runs it; the default suite stops every app while it starts, test_app_errors)
def test_ctrl_c_early_with_jobs_2_names_no_checkpoint_that_does_not_exist(lib, tmp_path):
    """SIGINT to the process group (a terminal's Ctrl-C) before any checkpoint: 130, no worker left, and the
    line says that no checkpoint was written (issue 21: it used to name checkpoints that did not exist)."""
    import psutil

    over = base_overrides(lib, tmp_path, "family=m1", "view_set=[front,top]", "layers=[1]", "train.epochs=300",
                          "jobs=2", "checkpoint_every_n_epochs=100")
    lib_dir = tmp_path / "library"
    proc = subprocess.Popen(_train_cmd(over), env=_env(tmp_path), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _wait(lambda: len(list(lib_dir.glob("m1/*/_work/L1/.lock"))) == 2, proc, what="both groups training")
        workers = psutil.Process(proc.pid).children(recursive=True)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    line = [ln for ln in err.splitlines() if ln.startswith("thor2-train:")]
    assert proc.returncode == 130 and len(line) == 1, err[-3000:]
    assert "no checkpoint written yet" in line[0] and not _named_checkpoints(line[0], lib_dir), line[0]
    assert not list(lib_dir.rglob("last.ckpt")) and not list(lib_dir.rglob("*tmp*"))
    _, alive = psutil.wait_procs(workers, timeout=20)
    assert len(workers) >= 2 and not alive, alive


@pytest.mark.slow  # ~20 s: a worker whose parent is SIGKILL-ed (no handler runs) stops by itself
def test_workers_never_outlive_a_killed_parent(lib, tmp_path):
    import psutil

    over = base_overrides(lib, tmp_path, "family=m1", "view_set=[front,top]", "layers=[1]", "train.epochs=300",
                          "jobs=2")
    lib_dir = tmp_path / "library"
    proc = subprocess.Popen(_train_cmd(over), env=_env(tmp_path), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    _wait(lambda: len(list(lib_dir.glob("m1/*/_work/L1/last.ckpt"))) == 2, proc, what="both checkpoints")
    workers = [w for w in psutil.Process(proc.pid).children(recursive=True)]
    proc.kill()
    proc.wait(10)
    gone, alive = psutil.wait_procs(workers, timeout=15)
    assert len(workers) >= 2 and not alive, [w.pid for w in alive]
    assert len(list(lib_dir.glob("m1/*/_work/L1/last.ckpt"))) == 2 and not list(lib_dir.rglob("*tmp*"))


def _stop_after(monkeypatch, epoch: int):
    """Make the next run_train stop (as a SIGTERM would) right after training epoch ``epoch`` (1-based), before
    that epoch's checkpoint (the test replaces the progress callback; the checkpoint callback runs after it)."""
    import lightning as L

    from thor2exp.interrupt import Interrupted
    from thor2exp.models import app as train_app

    def progress(report):
        class ProgressThenStop(L.Callback):
            def on_train_epoch_end(self, trainer, pl_module):
                report(trainer.current_epoch + 1, trainer.max_epochs)
                if trainer.current_epoch + 1 == epoch:
                    raise Interrupted(signal.SIGTERM)

        return ProgressThenStop()

    monkeypatch.setattr(train_app, "epoch_progress", progress)


@pytest.mark.slow  # ~15 s: four trainings (CI runs it)
def test_resume_is_bit_identical_before_and_after_the_first_checkpoint(lib, tmp_path, monkeypatch):
    """jobs=1, in-process: a run stopped after epoch 3 of 6 (the checkpoint of epoch 2 is the last) and one stopped
    after epoch 1 (no checkpoint yet) both finish, when rerun, with the uninterrupted run's weights, byte for byte; weights=best
    (the best states travel in the checkpoint) too."""
    from thor2exp.interrupt import Interrupted

    for extra in ((), ("train.weights=best",)):
        over = ["family=m1", "view_set=top", "layers=[1,2]", "train.epochs=6", "checkpoint_every_n_epochs=2", *extra]
        tag = "best" if extra else "last"
        ref = tmp_path / f"ref_{tag}"
        run_train(compose_cfg(base_overrides(lib, ref, *over)), ref / "run")
        for stop, ckpt_epoch in ((3, 2), (1, None)):
            root = tmp_path / f"{tag}_stop{stop}"
            cfg = compose_cfg(base_overrides(lib, root, *over))
            with monkeypatch.context() as m:
                _stop_after(m, stop)
                with pytest.raises(Interrupted) as e:
                    run_train(cfg, root / "run")
            ckpt = root / "library" / "m1" / "top" / "_work" / "L1-L2" / "last.ckpt"
            if ckpt_epoch is None:
                assert not ckpt.exists() and "no checkpoint written yet" in e.value.kept
            else:
                assert torch.load(str(ckpt), weights_only=True)["epoch"] + 1 == ckpt_epoch
                assert f"after epoch {ckpt_epoch} of 6" in e.value.kept
            s = run_train(cfg, root / "rerun")
            assert [t["layers"] for t in s["trained"]] == [1, 2]
            a, b = _weights(ref / "library"), _weights(root / "library")
            assert len(a) == 2 and a == b, (tag, stop)
            ia = json.loads((ref / "library" / "m1" / "top" / "L2" / "model.json").read_text())
            ib = json.loads((root / "library" / "m1" / "top" / "L2" / "model.json").read_text())
            assert ia["metrics"] == ib["metrics"] and ib["resumed"] is (ckpt_epoch is not None)


def test_a_changed_recipe_is_refused_naming_the_differing_keys(lib, tmp_path, caplog):
    over = ["family=m1", "view_set=side", "layers=[1]"]
    run_train(compose_cfg(base_overrides(lib, tmp_path, *over)), tmp_path / "r1")
    folder = tmp_path / "library" / "m1" / "side" / "L1"
    info = json.loads((folder / "model.json").read_text())
    assert info["format_version"] == 2 and info["recipe"]["train"]["epochs"] == 2 and info["recipe"]["batch_size"] == 16
    for change, expect in ((["train.epochs=3", "batch_size=8"], ["batch_size 16 -> 8", "train.epochs 2 -> 3"]),
                           (["train.weights=best"], ['train.weights "last" -> "best"']),
                           (["+trainer.limit_train_batches=2"], ["trainer.limit_train_batches <unset> -> 2"]),
                           (["split.val_fraction=0.3"], ["data.split.val_fraction 0.2 -> 0.3"]),
                           (["model=torch"], ["model.bn_momentum 0.01 -> 0.1"])):
        with pytest.raises(ConfigError) as e:
            run_train(compose_cfg(base_overrides(lib, tmp_path, *over, *change)), tmp_path / "r2")
        msg = str(e.value)
        assert str(folder) in msg and "another library_dir" in msg and "delete" in msg, msg
        assert all(x in msg for x in expect), (change, msg)
    # what does not change the weights does not count: group, jobs, logger, progress, checkpoint interval
    same = run_train(compose_cfg(base_overrides(lib, tmp_path, *over, "group=false", "logger.name=none",
                                                "checkpoint_every_n_epochs=5", "trainer.log_every_n_steps=1")),
                     tmp_path / "r3")
    assert same["trained"] == [] and same["jobs"][0]["skipped"] == [1]
    # a folder written before recipes and checksums (model.json v1): loads with a warning, never reused
    old = {k: v for k, v in info.items() if k not in ("recipe", "recipe_key", "sha256")}
    (folder / "model.json").write_text(json.dumps(dict(old, format_version=1)))
    with caplog.at_level("WARNING"):
        assert load_model(folder).layers == 1
    assert "cannot be checked" in caplog.text
    with pytest.raises(ConfigError, match="earlier thor2-train.*v1.*delete"):
        run_train(compose_cfg(base_overrides(lib, tmp_path, *over)), tmp_path / "r4")


def test_weights_checksum_json_shape_and_file_modes(lib, tmp_path):
    from thor2exp.errors import DatasetError

    old_mask = os.umask(0o002)
    try:
        run_train(compose_cfg(base_overrides(lib, tmp_path, "family=m1", "view_set=side", "layers=[1]")),
                  tmp_path / "run")
    finally:
        os.umask(old_mask)
    folder = tmp_path / "library" / "m1" / "side" / "L1"
    w, mj, bn = folder / "weights.safetensors", folder / "model.json", folder / "bn_recalibrated.safetensors"
    modes = {f.name: f.stat().st_mode & 0o777 for f in (w, mj, bn)}
    assert set(modes.values()) == {0o664}, modes  # 0666 minus the umask, every file of the folder
    info = json.loads(mj.read_text())
    import hashlib

    assert info["sha256"] == {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in (w, bn)}
    blob = bytearray(bn.read_bytes())
    blob[-3] ^= 0x01  # the recalibrated BN statistics are checked where they are used
    bn.write_bytes(bytes(blob))
    assert load_model(folder).layers == 1
    with pytest.raises(DatasetError, match=r"bn_recalibrated.safetensors: SHA-256 .* differs"):
        load_model(folder, "recalibrated")
    blob = bytearray(w.read_bytes())
    blob[-5] ^= 0x10  # one flipped bit inside a tensor: same size, still a valid safetensors file
    w.write_bytes(bytes(blob))
    for load in (lambda: load_model(folder), lambda: ModelLibrary.load(tmp_path / "library")):
        with pytest.raises(DatasetError, match=r"weights.safetensors: SHA-256 .* differs .*model.json"):
            load()
    # a rerun of the same recipe into that library does not reuse the changed model: it names the file
    with pytest.raises(DatasetError, match=r"L1/(weights|bn_recalibrated).safetensors: SHA-256 .* differs .*"
                                           r"train the model again"):
        run_train(compose_cfg(base_overrides(lib, tmp_path, "family=m1", "view_set=side", "layers=[1]")),
                  tmp_path / "run2")
    mj.write_text("[1, 2]")
    with pytest.raises(ConfigError, match=r"model.json: holds a JSON list, not the object"):
        load_model(folder)


def test_a_full_disk_while_checkpointing_or_exporting_is_named_and_leaves_no_temporary_file(lib, tmp_path,
                                                                                           monkeypatch):
    import errno
    import tempfile

    from thor2exp.errors import DiskFullError
    from thor2exp.models import checkpoint as ck
    from thor2exp.models import library as lm

    systmp = tmp_path / "systmp"
    systmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(systmp))
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=top", "layers=[1]")

    class Full:  # a file that takes 4 KB, then reports ENOSPC (as a full disk does)
        def __init__(self, f):
            self.f, self.n = f, 0

        def write(self, b):
            self.n += len(b)
            if self.n > 4096:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.f.write(b)

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

    monkeypatch.setattr(ck, "open", lambda p, mode="r": Full(open(p, mode)), raising=False)
    with pytest.raises(DiskFullError) as e:
        run_train(compose_cfg(over), tmp_path / "run")
    ckpt = tmp_path / "library" / "m1" / "top" / "_work" / "L1" / "last.ckpt"
    assert str(e.value) == f"disk full while writing {ckpt}: free space or point library_dir elsewhere"
    assert not list((tmp_path / "library").rglob("*tmp*")) and not list(systmp.iterdir())
    monkeypatch.undo()
    monkeypatch.setattr(tempfile, "tempdir", str(systmp))

    def full(path, data, unchanged_ok=False):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(lm, "atomic_write_bytes", full)
    with pytest.raises(DiskFullError, match=r"disk full while writing .*m1/top/L1: free space or point library_dir"):
        run_train(compose_cfg(over), tmp_path / "run2")
    assert not (tmp_path / "library" / "m1" / "top" / "L1").exists()
    assert not [p for p in (tmp_path / "library").rglob("*") if "tmp" in p.name] and not list(systmp.iterdir())
    assert ckpt.is_file()  # the final checkpoint stays: the rerun only exports


_FULL_DISK_SCRIPT = r"""
import errno, sys
import thor2exp.models.checkpoint as ck
class Full:
    def __init__(self, f): self.f, self.n = f, 0
    def write(self, b):
        self.n += len(b)
        if self.n > 4096:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.f.write(b)
    def __getattr__(self, k): return getattr(self.f, k)
    def __enter__(self): return self
    def __exit__(self, *a): self.f.close()
ck.open = lambda p, mode="r": Full(open(p, mode))
from thor2exp.cli import train
sys.argv[0] = "thor2-train"
train()
"""


@pytest.mark.slow  # ~11 s (CI runs it; the in-process full-disk tests stay)
def test_full_disk_as_a_subprocess_one_line_exit_2(lib, tmp_path):
    script = tmp_path / "full.py"
    script.write_text(_FULL_DISK_SCRIPT)
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=top", "layers=[1]", "train.epochs=1")
    p = subprocess.run([sys.executable, str(script), *over], env=_env(tmp_path), cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    ckpt = tmp_path / "library" / "m1" / "top" / "_work" / "L1" / "last.ckpt"
    first = [ln for ln in p.stderr.splitlines() if ln.startswith("thor2-train:")]
    assert p.returncode == 2 and first[0] == (f"thor2-train: disk full while writing {ckpt}: free space or "
                                              f"point library_dir elsewhere"), p.stderr[-3000:]
    assert "Traceback" not in p.stderr and not list((tmp_path / "library").rglob("*tmp*"))


@pytest.mark.slow  # ~11 s: a subprocess training (CI runs it)
def test_output_is_quiet_one_bar_and_one_line_per_group(lib, tmp_path):
    """No Lightning boilerplate, our models bar only (progress=false: none, checked by the signal tests), one
    summary line per trained (family, view set)."""
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=[front,top]", "layers=[1,2]") + ["progress=true"]
    p = subprocess.run(_train_cmd(over), env=_env(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    text = p.stdout + p.stderr
    assert not any(b in text for b in BOILERPLATE), text[-3000:]
    assert "Epoch" not in text and "models: 100%" in text  # our bar only, Lightning's none
    groups = [ln for ln in p.stdout.splitlines() if ln.startswith("thor2-train: m1/")]
    assert [ln.split()[1] for ln in groups] == ["m1/front", "m1/top"], p.stdout[-3000:]
    assert all("val acc (eval mode) L1" in ln and " L2 " in ln for ln in groups)


def test_thread_plan_and_quiet_lightning_keep_real_warnings():
    import warnings

    from thor2exp.models.console import quiet_lightning
    from thor2exp.models.workers import thread_plan

    assert thread_plan(2, {}, cores=2)["threads"] == 1 and thread_plan(2, {}, cores=16)["threads"] == 8
    assert thread_plan(3, {}, cores=2)["threads"] == 1
    assert thread_plan(2, {}, cores=8)["env"] == {"OMP_NUM_THREADS": "4", "MKL_NUM_THREADS": "4",
                                                  "OPENBLAS_NUM_THREADS": "4"}
    user = thread_plan(2, {"OMP_NUM_THREADS": "3"}, cores=16)
    assert user["threads"] == 3 and user["env"] == {} and "set by the user" in user["source"]
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with quiet_lightning():
            warnings.warn("The number of training batches (8) is smaller than the logging interval Trainer(...)")
            warnings.warn("`isinstance(treespec, LeafSpec)` is deprecated, use ...", FutureWarning)
            warnings.warn("a real problem")
    assert [str(w.message) for w in seen] == ["a real problem"]
