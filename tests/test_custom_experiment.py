"""Your own objects (docs/your-objects.md): ``thor2-run experiment=custom`` from a folder of meshes to the table, as a
subprocess on the three real scanned meshes of the shared assets, with cluttered test scenes rendered from them
(reduced grid, image size and epochs: the numbers mean nothing, every stage runs); the class-list check; scenes of
your meshes with ``thor2-render job=scenes``. These tests need ``<shared>/assets/meshes`` (tests/conftest.py): they
skip without it locally and fail in CI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from fabricate import markdown_cells

ROOT = Path(__file__).resolve().parents[1]
MESHES = (("soap", "kitchen"), ("stapler_1", "tools"), ("toothpaste_1", "kitchen"))
#: the tutorial's reduced run: a 90° x 40° sphere at 320 x 240 (20 views per object), 1 epoch, 2 scene frames at
#: 640 x 360 (warehouse, no / high occlusion, your two categories), the 8³ colour network
REDUCED = ["render.views.azimuth_step_deg=90", "render.views.polar_step_deg=40", "render.views.width=320",
           "render.views.height=240", "render@render.scenes=scenes_small", "render.scenes.environments=[warehouse]",
           "render.scenes.levels=[1,3]", "render.scenes.lights=[1]", "render.scenes.videos_per_condition=1",
           "render.scenes.frames_per_video=1", "render.scenes.camera.image_scale=0.5", "train.epochs=1",
           "train.decay_after_epoch=0", "train_stage.checkpoint_every_n_epochs=10", "colornet=grid8",
           "eval.bootstrap_resamples=50", "eval_stage.figures=false", "progress=false", "workers=1"]


def write_manifest(folder: Path, meshes: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    m = folder / "manifest.yaml"
    m.write_text(yaml.safe_dump({"root": str(meshes), "objects": [
        {"name": n, "path": f"{n}/textured.obj", "category": c} for n, c in MESHES]}, sort_keys=False))
    return m


def _env(tmp_path: Path) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
                THOR2EXP_OUTPUTS=str(tmp_path / "outputs"), OMP_NUM_THREADS="1")


def _app(name: str, args: list[str], tmp_path: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", f"from thor2exp.cli import {name}; {name}()", *args],
                          capture_output=True, text=True, env=_env(tmp_path), cwd=tmp_path, timeout=timeout)


@pytest.mark.slow
def test_custom_experiment_from_meshes_to_the_table(shared_meshes, tmp_path):
    from thor2exp.render.library import posed_extent
    from thor2exp.render.mesh import load_textured_obj

    manifest = write_manifest(tmp_path / "my_meshes", shared_meshes)
    proc = _app("run", ["experiment=custom", f"render.objects.manifest={manifest}", "data_root=data",
                        "cache_dir=cache", *REDUCED], tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    # the scenes were rendered from the manifest's objects because they are what gets evaluated (render_job=auto)
    assert "render_job=auto: the evaluation dataset" in out and "this run's scenes folder" in out
    scenes = yaml.safe_load((tmp_path / "data" / "scenes" / "dataset.yaml").read_text())
    assert scenes["classes"] == [n for n, _ in MESHES]
    assert sorted({v["category"] for v in scenes["videos"].values()}) == ["kitchen", "tools"]  # categories: auto
    # the table per environment x occlusion, then the summary
    table = out.split("accuracy (%), micro-average over objects")[1]
    assert "warehouse/high" in table.splitlines()[1] and "warehouse/none" in table.splitlines()[1]
    assert all(any(line.startswith(m) for line in table.splitlines()) for m in ("thor ", "m2_only", "thor2"))
    # rule codes derived from the meshes: the library's classes.json holds each mesh's extent in its rendered pose
    lib = next((tmp_path / "data" / "library").glob("*/seed0"))
    doc = json.loads((lib / "classes.json").read_text())
    assert doc["class_names"] == [n for n, _ in MESHES]
    for n, _ in MESHES:
        mesh = load_textured_obj(shared_meshes / n / "textured.obj")
        assert doc["extent_m"][n] == posed_extent(mesh.vertices, mesh.triangles, (0, 0, 0), 1.0)
    rule_line = [x for x in out.splitlines() if x.startswith("rule codes: ")]
    assert len(rule_line) == 1 and rule_line[0].startswith("rule codes: derived from the class extents in ")
    assert f"{lib.relative_to(tmp_path)}/classes.json (0.2 tolerance, spec §6.6): soap [" in rule_line[0]
    assert "classes: the library's 3 classes ['soap', 'stapler_1', 'toothpaste_1']" in out
    summary_path = next((tmp_path / "outputs" / "run").glob("*/run_summary.json"))
    s = json.loads(summary_path.read_text())
    assert s["experiment"] == "custom" and set(s["accuracy"]) == {"thor", "m2_only", "thor2"}
    assert s["counts"]["evaluated"] > 0 and all(0 <= r["All"] <= 1 for r in s["accuracy"].values())
    assert "classes.json" in s["rules"] and s["classes"]["policy"] == "library"
    assert s["classes"]["library"] == s["class_names"] == [n for n, _ in MESHES]
    # THOR's recipe apart from the epochs overridden here: batch 32, lr 1e-2 -> 1e-3 (conf/run.yaml)
    info = json.loads(next(lib.glob("m1/front/L1/model.json")).read_text())
    assert info["batch_size"] == 32 and info["train"]["lr"] == 0.01 and info["train"]["lr_decayed"] == 0.001
    metrics = json.loads((tmp_path / s["eval"]["dir"] / "metrics.json").read_text())
    assert metrics["settings"]["rules"]["source"].startswith("derived:") and \
        set(metrics["settings"]["rules"]["codes"]) == {n for n, _ in MESHES}


@pytest.mark.slow  # ~11 s (CI runs it; thor2-eval's class-list refusal stays in the default suite)
def test_custom_experiment_refuses_a_dataset_of_other_classes(shared_meshes, tmp_path):
    manifest = write_manifest(tmp_path / "my_meshes", shared_meshes)
    other = tmp_path / "other_scenes"
    other.mkdir()
    (other / "dataset.yaml").write_text(yaml.safe_dump({"classes": ["soap", "mug", "hammer"]}))
    proc = _app("run", ["experiment=custom", f"render.objects.manifest={manifest}", f"dataset.root={other}",
                        "data_root=data", "cache_dir=cache", *REDUCED], tmp_path, timeout=300)
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    line = proc.stderr.strip().splitlines()[-2]
    assert line == (f"thor2-run: config error: the dataset's classes are not the library's: the library lacks "
                    f"['mug', 'hammer'] (dataset {other}: ['soap', 'mug', 'hammer']; library: ['soap', 'stapler_1', "
                    f"'toothpaste_1']); train a library with them, map them with dataset.aliases, or score only the "
                    f"library's classes with eval.classes=subset")
    assert not (tmp_path / "data").exists()  # refused before anything was rendered or computed


def test_thor2_render_scenes_of_your_meshes(shared_meshes, tmp_path):
    from thor2exp.data.uwis import UWISReader

    manifest = write_manifest(tmp_path / "my_meshes", shared_meshes)
    proc = _app("render", ["job=scenes", f"render.objects.manifest={manifest}", "render@render.scenes=scenes_small",
                           "render.scenes.categories=auto", "render.scenes.environments=[warehouse]",
                           "render.scenes.levels=[1]", "render.scenes.frames_per_video=1", "scenes_root=scenes",
                           "progress=false"], tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "objects      3 (soap, stapler_1, toothpaste_1)" in proc.stdout
    reader = UWISReader(tmp_path / "scenes")
    assert reader.classes == ("soap", "stapler_1", "toothpaste_1")
    frames = list(reader)
    assert len(frames) == 2 and {f.tags["category"] for f in frames} == {"kitchen", "tools"}
    names = {n for f in frames for n in f.instances.values()}
    assert names == {"soap", "stapler_1", "toothpaste_1"}
    assert all(np.count_nonzero(f.labels) > 0 for f in frames)


@pytest.mark.slow
def test_custom_experiment_sweeps_seeds_and_aggregates(shared_meshes, tmp_path):
    """``-m seed=...`` as for the other experiments: one run folder per seed, the views and descriptors shared, one
    library per seed, and thor2-aggregate's table over them (~75 s on 2 loaded cores)."""
    manifest = write_manifest(tmp_path / "my_meshes", shared_meshes)
    proc = _app("run", ["-m", "experiment=custom", f"render.objects.manifest={manifest}", "seed=1,2",
                        "data_root=data", "cache_dir=cache", *REDUCED], tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    (sweep,) = list((tmp_path / "outputs" / "run_multirun").iterdir())
    sums = [json.loads((sweep / j / "run_summary.json").read_text()) for j in ("0", "1")]
    assert [s["seed"] for s in sums] == [1, 2] and sums[0]["library"]["key"] == sums[1]["library"]["key"]
    assert sorted(p.name for p in (tmp_path / "data" / "library" / sums[0]["library"]["key"]).iterdir()) == \
        ["seed1", "seed2"]
    assert "02_render" not in sums[0]["stages_reused"] and sums[1]["descriptors"] == sums[0]["descriptors"]
    agg = subprocess.run([sys.executable, "-c", "from thor2exp.cli import aggregate; aggregate()", str(sweep),
                          "--no-plot"], capture_output=True, text=True, env=_env(tmp_path), cwd=tmp_path, timeout=120)
    assert agg.returncode == 0, agg.stderr[-2000:]
    assert "mean ± std over seeds [1, 2] (experiment custom)" in agg.stdout
    assert {"THOR", "M2 only", "THOR2"} <= markdown_cells(agg.stdout)
