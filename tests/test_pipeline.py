"""thor2-run: every experiment config composes; the smoke experiment runs end to end, reuses its stages, and the
same seed twice gives byte-identical metrics.json."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from thor2exp.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
#: the thor2-run experiments (conf/experiment/ also holds thor2-vit's vit_*.yaml, diffs over vit_app.yaml)
EXPERIMENTS = ("demo", "demo_quick", "smoke", "uwis_table2", "ocid_table1", "custom")


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("run", overrides=overrides, return_hydra_config=False)


def test_the_experiments_exist():
    assert set(EXPERIMENTS) <= {p.stem for p in (CONF / "experiment").glob("*.yaml")}


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_experiment_composes(name):
    from omegaconf import OmegaConf

    cfg = _compose([f"experiment={name}", "seed=7"])
    assert cfg.experiment == name and cfg.seed == 7
    if name in ("demo", "demo_quick", "smoke"):
        assert cfg.dataset.root.endswith("scenes") and cfg.render_job == "both"
    if name == "demo":  # THOR's schedule (issue 20): batch 32, 100 epochs, lr 1e-2 -> 1e-3 after epoch 50, last epoch
        assert (cfg.train.epochs, cfg.train.lr, cfg.train.lr_decayed, cfg.train.decay_after_epoch, cfg.train.weights,
                cfg.train_stage.batch_size) == (100, 0.01, 0.001, 50, "last", 32)
        assert cfg.vit.enabled and any("THOR's training schedule" in n for n in cfg.experiment_notes)
    if name == "demo_quick":  # the old reduced recipe, labelled unconverged in every printout
        assert (cfg.train.epochs, cfg.train_stage.batch_size) == (10, 64)
        assert any("UNCONVERGED" in n for n in cfg.experiment_notes)
    plain = OmegaConf.to_container(cfg, resolve=False)
    assert set(plain) >= {"render", "train", "eval", "dataset", "train_stage", "eval_stage"}
    if name in ("uwis_table2", "ocid_table1"):
        assert cfg.render_job == "views" and OmegaConf.is_missing(cfg.dataset, "root")
        assert cfg.render.objects.source == "manifest"
    if name == "custom":  # your meshes; THOR's recipe; the grid stated in the file (15° x 15°, THOR: 5° x 5°)
        assert cfg.render.objects.source == "manifest" and OmegaConf.is_missing(cfg.render.objects, "manifest")
        assert cfg.render_job == "auto" and cfg.dataset.root.endswith("run_data/scenes")
        assert (cfg.render.views.azimuth_step_deg, cfg.render.views.polar_step_deg) == (15, 15)
        assert (cfg.render.views.width, cfg.render.views.height) == (800, 600)
        assert "15° x 15°" in (CONF / "experiment" / "custom.yaml").read_text()
        assert (cfg.train.epochs, cfg.train.lr, cfg.train.lr_decayed, cfg.train.decay_after_epoch,
                cfg.train_stage.batch_size) == (100, 0.01, 0.001, 50, 32)
        assert cfg.render.scenes.categories == "auto" and cfg.rules.dimensions == "library"
        assert cfg.eval.classes == "library"


def test_custom_experiment_takes_any_dataset_on_the_command_line():
    for ds, target in (("uwis", "thor2exp.data.uwis.UWISReader"), ("ocid_ycb10", "thor2exp.data.ocid.OCIDReader")):
        cfg = _compose(["experiment=custom", "render.objects.manifest=m.yaml", f"dataset={ds}", "dataset.root=/rec"])
        assert cfg.dataset._target_ == target and cfg.dataset.root == "/rec" and cfg.dataset.classes is None


def test_render_job_auto_renders_the_scenes_only_when_they_are_evaluated(tmp_path, monkeypatch, capsys):
    """``render_job=auto``: thor2-render gets job=both when dataset.root is this run's scenes folder, else views."""
    import thor2exp.render.app as render_app
    from thor2exp.experiments.pipeline import run_pipeline

    jobs = []

    class Stop(Exception):
        pass

    def fake_render(cfg, run_dir):
        jobs.append(cfg["job"])
        raise Stop

    monkeypatch.setattr(render_app, "run_render", fake_render)
    monkeypatch.setattr("thor2exp.color.app.run_colornet", lambda cfg, run_dir: {})
    for root, want in ((str(tmp_path / "data" / "scenes"), "both"), (str(tmp_path / "rec"), "views")):
        with pytest.raises(Stop):
            run_pipeline(_compose(_smoke(tmp_path, ["render_job=auto", f"dataset.root={root}"])), tmp_path / "r")
        assert jobs[-1] == want
    assert "not this run's scenes folder: rendering the training views only" in capsys.readouterr().out


@pytest.mark.parametrize("ablation", ["thor", "m2_only", "fusion_per_set"])
def test_ablations_compose_over_an_experiment(ablation):
    cfg = _compose(["experiment=smoke", f"ablation={ablation}"])
    assert cfg.ablation == ablation and cfg.experiment == "smoke"


def _smoke(tmp_path: Path, extra=()) -> list[str]:
    return ["experiment=smoke", f"data_root={tmp_path / 'data'}", f"cache_dir={tmp_path / 'cache'}", *extra]


def test_a_misspelt_key_or_missing_dataset_fails_naming_it(tmp_path):
    from thor2exp.experiments.pipeline import run_pipeline

    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['sed'\]"):
        run_pipeline(_compose(_smoke(tmp_path, ["+sed=1"])), tmp_path / "r")
    with pytest.raises(ConfigError, match="render_job='scenes'"):
        run_pipeline(_compose(_smoke(tmp_path, ["render_job=scenes"])), tmp_path / "r")
    with pytest.raises(ConfigError, match="dataset.root"):
        run_pipeline(_compose(["experiment=uwis_table2", f"data_root={tmp_path}", f"cache_dir={tmp_path}",
                               "render.objects.manifest=x.yaml"]), tmp_path / "r")


@pytest.mark.slow  # ~50 s: the smoke pipeline twice (CI runs it; thor2-main end to end stays in the default suite)
def test_smoke_runs_end_to_end_reuses_stages_and_is_deterministic(tmp_path, capsys):
    from thor2exp.experiments.pipeline import run_pipeline

    cfg = _compose(_smoke(tmp_path))
    first = run_pipeline(cfg, tmp_path / "run1")
    out = capsys.readouterr().out
    assert "thor2-run summary: experiment=smoke seed=0" in out
    # the smoke experiment's minimal ViT stage: its row, and the plain statement that it is not the paper's ViT
    assert set(first["accuracy"]) == {"thor", "m2_only", "thor2", "vit"}
    assert "not the paper's pretrained ViT-B/16" in out.split("thor2-run summary")[1]
    assert first["vit"]["trained"] and Path(first["vit"]["dir"], "model.safetensors").is_file()
    assert (tmp_path / "run1" / "05b_vit" / "vit_summary.json").is_file()
    assert first["counts"]["evaluated"] > 0
    assert all(0.0 <= row["All"] <= 1.0 for row in first["accuracy"].values())
    # same-shape / different-colour groups of the procedural objects: can (red, blue) and mug (red, blue)
    assert set(first["shape_groups"]["thor"]) == {"shape:can", "shape:mug", "same_shape_groups"}
    m1 = (tmp_path / "run1" / "06_eval" / "metrics.json").read_bytes()
    assert json.loads((tmp_path / "run1" / "run_summary.json").read_text())["seed"] == 0
    assert first["stages_reused"] == []

    # the same config again: library and evaluation reused, identical metrics
    second = run_pipeline(cfg, tmp_path / "run2")
    assert second["stages_reused"] == ["05_train", "05b_vit", "06_eval"]
    assert (tmp_path / "run2" / "06_eval" / "metrics.json").read_bytes() == m1

    # the same seed retrained from scratch (fresh library + evaluation folders, shared descriptor cache):
    # byte-identical metrics.json
    cfg3 = _compose(_smoke(tmp_path, [f"data_root={tmp_path / 'data'}"]))
    import shutil

    shutil.rmtree(tmp_path / "data" / "library")
    shutil.rmtree(tmp_path / "data" / "eval")
    shutil.rmtree(tmp_path / "data" / "vit")
    third = run_pipeline(cfg3, tmp_path / "run3")
    assert third["stages_reused"] == []
    assert (tmp_path / "run3" / "06_eval" / "metrics.json").read_bytes() == m1

    # another seed trains a new library in the same content-keyed folder family, reusing the descriptors
    fourth = run_pipeline(_compose(_smoke(tmp_path, ["seed=1"])), tmp_path / "run4")
    assert fourth["library"]["key"] == first["library"]["key"] and fourth["library"]["dir"].endswith("seed1")
    assert fourth["stages_reused"] == []
    assert fourth["vit"]["dir"].endswith("seed1") and fourth["vit"]["trained"]


def test_vit_stage_is_off_by_default_and_keys_are_checked(tmp_path):
    from thor2exp.experiments.pipeline import run_pipeline

    cfg = _compose(["experiment=uwis_table2", "render.objects.manifest=x.yaml"])
    assert cfg.vit.enabled is False and cfg.vit.model.init_seed == cfg.seed
    assert _compose(["experiment=demo"]).vit.enabled is True
    with pytest.raises(ConfigError, match=r"run.vit: unknown key\(s\) \['epochs'\]"):
        run_pipeline(_compose(_smoke(tmp_path, ["+vit.epochs=3"])), tmp_path / "r")


def test_thor2_run_alone_is_the_demo():
    assert _compose([]).experiment == "demo"


@pytest.mark.parametrize("launcher,target,key,value", [
    ("basic", "BasicLauncher", None, None),
    ("joblib", "JoblibLauncher", "n_jobs", 2),
    ("submitit_local", "LocalLauncher", "cpus_per_task", 1),
    ("submitit_slurm", "SlurmLauncher", "timeout_min", 600),
])
def test_launcher_configs_are_ours(launcher, target, key, value, tmp_path):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("run", overrides=["experiment=smoke", f"hydra/launcher={launcher}",
                                        f"hydra.sweep.dir={tmp_path}"], return_hydra_config=True)
    assert cfg.hydra.launcher._target_.endswith(target)
    if key:
        assert cfg.hydra.launcher[key] == value


@pytest.mark.slow
def test_submitit_local_launcher_runs_a_smoke_job(tmp_path):
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"), THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-c", "from thor2exp.cli import run; run()", "-m", "experiment=smoke", "seed=3",
           f"data_root={tmp_path / 'data'}", f"cache_dir={tmp_path / 'cache'}", f"hydra.sweep.dir={sweep}",
           "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=20"]
    p = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=1500)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads((sweep / "0" / "run_summary.json").read_text())["seed"] == 3
    assert any((sweep / ".submitit").rglob("*_result.pkl")) or any((sweep / ".submitit").iterdir())


def test_no_object_unity_reuses_the_training_side():
    """view.occlusion_flip is test time only: thor2-run's library key and the synthetic-view cache key ignore it,
    so the no_object_unity ablation reuses the library and the training descriptors of the default run."""
    from omegaconf import OmegaConf

    from thor2exp.data.stages import _training_describe
    from thor2exp.describe import DescribeParams
    from thor2exp.geometry import ViewParams
    from thor2exp.hashing import stable_hash
    from thor2exp.experiments.pipeline import _training_descriptor

    base = OmegaConf.to_container(_compose(["experiment=smoke"]).descriptor, resolve=True)
    abl = OmegaConf.to_container(_compose(["experiment=smoke", "ablation=no_object_unity"]).descriptor, resolve=True)
    assert abl["view"]["occlusion_flip"] is False and "occlusion_flip" not in base["view"]
    assert stable_hash(_training_descriptor(abl)) == stable_hash(_training_descriptor(base)) == stable_hash(base)
    off = DescribeParams(view=ViewParams(occlusion_flip=False))
    assert stable_hash(_training_describe(off)) == stable_hash(DescribeParams()) != stable_hash(off)
    tops2 = OmegaConf.to_container(_compose(["experiment=smoke", "ablation=tops2_no_delta"]).descriptor, resolve=True)
    assert stable_hash(_training_descriptor(tops2)) != stable_hash(base)  # Delta changes the training side


@pytest.mark.parametrize("ablation", ["fusion_product", "fusion_calibrated", "fusion_percentile", "fusion_mean",
                                      "fusion_per_set"])
def test_fusion_ablations_reuse_the_library(ablation):
    """The fusion study re-decides trained libraries: a fusion ablation changes only eval.fusion and the ablation
    name, none of what thor2-run's library key, the ViT key or the descriptor caches hash."""
    from omegaconf import OmegaConf

    def plain(over):
        return OmegaConf.to_container(_compose(["experiment=demo", *over]), resolve=True)

    base, abl = plain([]), plain([f"ablation={ablation}"])
    diff = {k for k in set(base) | set(abl) if base.get(k) != abl.get(k)}
    assert diff == {"eval", "ablation"}
    assert {k for k in base["eval"] if base["eval"][k] != abl["eval"][k]} == {"fusion"}
