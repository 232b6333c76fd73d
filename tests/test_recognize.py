"""The robot recogniser: it reproduces thor2-eval's predictions.csv for the same frames, bad frames give
per-instance reasons, a dead describer worker is replaced and the frame retried once."""

from __future__ import annotations

import csv
import os
import signal
import time

import numpy as np
import pytest

from test_eval_app import K, compose_cfg, eval_over, setup  # noqa: F401 (the trained library fixture)


def _frames(scenes):
    from thor2exp.data.frames import build_reader

    reader = build_reader({"_target_": "uwis", "root": str(scenes), "classes": ["red_box", "blue_slab", "mug"],
                           "intrinsics": K.to_dict()})
    return {fid: reader.load(fid) for fid in reader.frame_ids()}


@pytest.fixture(scope="module")
def frames(setup):  # noqa: F811
    return _frames(setup["scenes"])


@pytest.fixture(scope="module")
def rec(setup):  # noqa: F811
    from thor2exp.robot.recognize import Recognizer

    r = Recognizer.load(setup["train_run"], method="thor2", rules={"dimensions": str(setup["dims"])})
    yield r
    r.close()


def _f(x):
    return f"{float(x):.6f}"


def test_reproduces_eval_predictions(setup, frames, rec, tmp_path):  # noqa: F811
    from thor2exp.eval.app import run_eval

    run_eval(compose_cfg("eval_app", eval_over(setup, "figures=false")), tmp_path / "ev")
    with open(tmp_path / "ev" / "predictions.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["status"] == "evaluated"]
    assert len(rows) == 8
    got = {fid: {r.instance_id: r for r in rec(f.rgb, f.depth_m, f.labels, f.intrinsics)}
           for fid, f in frames.items()}
    for row in rows:
        r = got[row["frame_id"]][int(row["instance_id"])]
        assert r.recognised, r
        assert r.label == row["thor2_label"] and _f(r.probability) == row["thor2_prob"]
        assert r.decided_by == row["thor2_decided_by"]
        assert "+".join(r.view_sets) == row["m1_sets"] and str(r.layers) == row["m1_layers"]
        fam = {f: (lab, p, path) for f, lab, p, path in r.families}
        for f in ("m1", "m2"):
            assert fam[f][0] == row[f"{f}_label"] and _f(fam[f][1]) == row[f"{f}_prob"]
            assert fam[f][2] == row[f"{f}_path"]
        assert r.path == row[f"{r.decided_by}_path"]
    # the unknown-class mug (excluded by the evaluation) is still recognised as one of the library's classes
    mug = got[rows[0]["frame_id"]][3]
    assert mug.recognised and mug.label in rec.class_names
    assert set(rec.last_timing) == {"describe", "features", "models", "decision", "total"}


def test_bad_frames_give_reasons(frames, rec):
    f = next(iter(frames.values()))
    rgb, depth, labels = f.rgb, f.depth_m, f.labels
    # shapes that disagree: every instance of the mask gets bad_frame
    out = rec(rgb[:-1], depth, labels, f.intrinsics)
    assert [r.instance_id for r in out] == [1, 2, 3] and {r.reason for r in out} == {"bad_frame"}
    assert "rgb" in out[0].message
    out = rec(rgb, depth, labels[:, :-2], f.intrinsics)
    assert {r.reason for r in out} == {"bad_frame"} and len(out) == 3
    # an unusable mask (float): one frame-level record
    out = rec(rgb, depth, labels.astype(np.float32), f.intrinsics)
    assert len(out) == 1 and out[0].instance_id == 0 and out[0].reason == "bad_frame"
    # no valid depth anywhere
    out = rec(rgb, np.full_like(depth, np.nan), labels, f.intrinsics)
    assert [r.reason for r in out] == ["no_valid_depth"] * 3
    # an empty mask: nothing to recognise; a requested id with no pixel is an empty_mask
    assert rec(rgb, depth, np.zeros_like(labels), f.intrinsics) == []
    out = rec(rgb, depth, labels, f.intrinsics, instance_ids=[2, 9])
    assert out[0].recognised and out[1].reason == "empty_mask" and out[1].label is None
    # ids > 255 (a 16-bit label image) are instances like any other
    big = labels.astype(np.uint16) * 300
    out = rec(rgb, depth, big, f.intrinsics)
    ref = rec(rgb, depth, labels, f.intrinsics)
    assert [r.instance_id for r in out] == [300, 600, 900]
    assert [(r.label, r.probability) for r in out] == [(r.label, r.probability) for r in ref]


def test_dead_worker_replaced_and_frame_retried(setup, frames, rec):  # noqa: F811
    from thor2exp.robot.recognize import Recognizer

    f = next(iter(frames.values()))
    ref = rec(f.rgb, f.depth_m, f.labels, f.intrinsics)
    with Recognizer.load(setup["train_run"], rules={"dimensions": str(setup["dims"])}, workers=2) as r2:
        pids = list(r2.describer._pool._processes)
        os.kill(pids[0], signal.SIGKILL)
        time.sleep(0.5)
        out = r2(f.rgb, f.depth_m, f.labels, f.intrinsics)
        assert r2.retries == 1
        assert out == ref  # the retried frame gives the in-process results exactly
        assert r2.describer._pool is not None and pids[0] not in r2.describer._pool._processes


def test_load_errors(setup, tmp_path):  # noqa: F811
    from thor2exp.errors import ConfigError
    from thor2exp.robot.recognize import Recognizer

    with pytest.raises(ConfigError, match="no such folder"):
        Recognizer.load(tmp_path / "nope")
    with pytest.raises(ConfigError, match="methods"):
        Recognizer.load(setup["train_run"], method="thor3")


@pytest.mark.slow  # ~14 s (CI runs it; the recogniser's in-process tests stay)
def test_recognize_app_subprocess(setup, frames, rec, tmp_path):  # noqa: F811
    import json
    import subprocess
    import sys
    from pathlib import Path

    import cv2

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    args = [f"input={setup['scenes']}", f"library={setup['train_run']}", f"rules.dimensions={setup['dims']}"]
    cmd = [sys.executable, "-c", "from thor2exp.cli import recognize; recognize()"]
    proc = subprocess.run(cmd + args, capture_output=True, text=True, env=env, cwd=root, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "4 frames, 12/12 objects recognised" in proc.stdout
    assert "frames" in proc.stderr  # the progress bar
    (run,) = list((tmp_path / "out" / "recognize_app").glob("*/predictions.jsonl"))
    lines = [json.loads(s) for s in run.read_text().splitlines()]
    assert sorted(d["frame_id"] for d in lines) == sorted(frames)
    for d in lines:
        f = frames[d["frame_id"]]
        ref = rec(f.rgb, f.depth_m, f.labels, f.intrinsics)
        assert [o["label"] for o in d["objects"]] == [r.label for r in ref]
        assert [o["probability"] for o in d["objects"]] == [r.probability for r in ref]
        assert [o["true_class"] for o in d["objects"]] == ["red_box", "blue_slab", "mug"]
        img = cv2.imread(str(run.parent / "images" / (d["frame_id"].replace("/", "_") + ".png")))[..., ::-1]
        for o in d["objects"]:  # the box colour at the top-left corner of each instance's bounding box
            ys, xs = np.nonzero(f.labels == o["instance_id"])
            px = tuple(int(v) for v in img[ys.min(), xs.min()])
            if o["true_class"] == "mug" or o["label"] == o["true_class"]:
                # the mug is no library class: always wrong (red); known classes green when right
                assert px == ((220, 0, 0) if o["true_class"] == "mug" else (0, 200, 0)), (o, px)
            else:
                assert px == (220, 0, 0)
    summ = json.loads((run.parent / "recognize_summary.json").read_text())
    assert summ["counts"]["frames"] == 4 and summ["counts"]["with_truth"] == 12
    bad = subprocess.run(cmd + args + ["workres=2"], capture_output=True, text=True, env=env, cwd=root, timeout=120)
    assert bad.returncode != 0 and "workres" in bad.stderr
    # a Hydra sweep: one run folder per job
    multi = subprocess.run(cmd + ["-m", *args, "method=thor,thor2", "images=false", "max_frames=1", "progress=false"],
                           capture_output=True, text=True, env=env, cwd=root, timeout=300)
    assert multi.returncode == 0, multi.stderr[-2000:]
    sums = sorted((tmp_path / "out" / "recognize_app_multirun").glob("*/*/recognize_summary.json"))
    assert [json.loads(p.read_text())["method"] for p in sums] == ["thor", "thor2"]


def test_bundled_library_needs_no_training_cache(setup, frames, rec, tmp_path):  # noqa: F811
    import json
    import shutil

    from thor2exp.errors import ConfigError
    from thor2exp.robot.recognize import Recognizer, bundle_library

    lib = tmp_path / "lib"
    shutil.copytree(setup["lib"], lib)
    bundle_library(lib)
    assert (lib / "describe.json").is_file() and len(list((lib / "colornet").iterdir())) == 1
    broken = tmp_path / "broken"
    shutil.copytree(setup["lib"], broken)
    for p in [*lib.rglob("model.json"), *broken.rglob("model.json")]:  # as on a robot: no training cache
        info = json.loads(p.read_text())
        info["cache_path"] = str(tmp_path / "gone" / "frames" / "x")
        p.write_text(json.dumps(info))
    with pytest.raises(ConfigError, match="bundle_library"):
        Recognizer.load(broken, rules={"dimensions": str(setup["dims"])})
    f = next(iter(frames.values()))
    # (and the forward passes on 2 model threads give the same recognitions, probabilities included)
    with Recognizer.load(lib, rules={"dimensions": str(setup["dims"])}, model_threads=2) as r2:
        assert r2.predictor._pool is not None
        assert r2(f.rgb, f.depth_m, f.labels, f.intrinsics) == rec(f.rgb, f.depth_m, f.labels, f.intrinsics)


def test_onnx_export_and_backend(setup, frames, rec, tmp_path):  # noqa: F811
    import shutil

    from thor2exp.errors import ConfigError
    from thor2exp.robot.onnx_export import export_onnx
    from thor2exp.robot.recognize import Recognizer

    lib = tmp_path / "lib"
    shutil.copytree(setup["lib"], lib)
    with pytest.raises(ConfigError, match="export_onnx"):
        Recognizer.load(lib, backend="onnx")
    files = export_onnx(lib)
    assert len(files) == 24 and all(p.is_file() for p in files)
    f = next(iter(frames.values()))
    ref = rec(f.rgb, f.depth_m, f.labels, f.intrinsics)
    with Recognizer.load(lib, backend="onnx", rules={"dimensions": str(setup["dims"])}, model_threads=2) as r2:
        got = r2(f.rgb, f.depth_m, f.labels, f.intrinsics)
    assert [r.label for r in got] == [r.label for r in ref]
    assert np.allclose([r.probability for r in got], [r.probability for r in ref], atol=1e-5)


@pytest.mark.slow  # ~10 s: SIGINT to thor2-recognize (CI runs it; the app's subprocess test stays default)
def test_recognize_app_sigint_keeps_written_frames(setup, tmp_path):  # noqa: F811
    import json
    import subprocess
    import sys
    from pathlib import Path

    from test_eval_app import make_scenes

    root = Path(__file__).resolve().parents[1]
    scenes = make_scenes(tmp_path / "scenes", videos=(41,), frames=60)
    env = dict(os.environ, PYTHONPATH=str(root / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-c", "from thor2exp.cli import recognize; recognize()", f"input={scenes}",
           f"library={setup['train_run']}", f"rules.dimensions={setup['dims']}", "progress=false"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=root)
    pred = None
    t0 = time.time()
    while time.time() - t0 < 240:
        found = list((tmp_path / "out" / "recognize_app").glob("*/predictions.jsonl"))
        if found and found[0].read_text().count("\n") >= 2:
            pred = found[0]
            break
        time.sleep(0.2)
    assert pred is not None, "no frame was written"
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "stopped by SIGINT" in err
    lines = pred.read_text().splitlines()
    assert 2 <= len(lines) < 60 and all(json.loads(s)["objects"] for s in lines)
    summ = json.loads((pred.parent / "recognize_summary.json").read_text())
    assert summ["interrupted"] and summ["counts"]["frames"] == len(lines)


def test_the_older_import_path_reexports_the_recogniser():
    """``from thor2exp.recognize import Recognizer`` (the path before the robot package) names the same objects."""
    import thor2exp.recognize as old
    from thor2exp.robot import recognize as new

    assert old.__all__ == new.__all__ and all(getattr(old, n) is getattr(new, n) for n in new.__all__)
