"""The config layout (conf/: groups, the paths group, variants as diffs) and each app's frozen, typed config."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from fabricate import make_synthetic_library
from thor2exp.color import ColorNetworkParams
from thor2exp.config import build_params, check_workers, config_dir, config_search_path, user_path
from thor2exp.errors import ConfigError, DatasetError

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
APPS = ("colornet_app", "render_app", "prepare_app", "main")


def _compose(name: str, overrides: list[str] = (), hydra: bool = False):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(name, overrides=list(overrides), return_hydra_config=hydra)


def test_the_outputs_folder_is_named_in_one_place():
    hits = sorted(str(p.relative_to(CONF)) for p in CONF.rglob("*.yaml") if "THOR2EXP_OUTPUTS" in p.read_text())
    assert hits == ["paths/default.yaml"]
    for name in APPS:
        cfg = _compose(name)
        assert cfg.paths.output_root == os.environ["THOR2EXP_OUTPUTS"]


@pytest.mark.parametrize("name", APPS)
def test_run_and_sweep_folders_resolve_without_a_running_hydra(name):
    """hydra.sweep.dir is resolved by the launcher before any job runs (no HydraConfig yet): it must not use the
    ${hydra:...} resolver (this failed every `-m` run)."""
    cfg = _compose(name, hydra=True)
    assert str(cfg.hydra.sweep.dir).startswith(os.path.join(os.environ["THOR2EXP_OUTPUTS"], f"{name}_multirun", ""))
    assert OmegaConf.to_container(cfg.hydra.sweep)["subdir"] == "${hydra.job.num}"
    assert cfg.hydra.job.name.startswith("thor2-")  # the run's log file is <run folder>/<app>.log


@pytest.mark.parametrize("variant, changed", [("grid8", {"grid_levels": 8}), ("grid16", {"grid_levels": 16}),
                                              ("grid64", {"grid_levels": 64}), ("arctan", {"hue_mode": "arctan"})])
def test_colornet_variants_are_diffs_of_the_default(variant, changed):
    doc = yaml.safe_load((CONF / "colornet" / f"{variant}.yaml").read_text())
    assert doc.pop("defaults") == ["default", "_self_"] and doc == changed
    p = build_params(ColorNetworkParams, _compose("colornet_app", [f"colornet={variant}"]).colornet, "colornet")
    assert p == dataclasses.replace(ColorNetworkParams(), **changed)


def test_the_group_layout_leaves_room_for_the_next_groups():
    groups = {p.name for p in CONF.iterdir() if p.is_dir() and not p.name.startswith("__")}
    assert {"paths", "dataset", "descriptor", "colornet", "hydra", "render", "datamodule"} <= groups
    assert (CONF / "__init__.py").is_file()  # conf/ is the package thor2exp.conf of a wheel


def test_configs_come_from_the_checkout_in_a_source_tree():
    assert config_search_path() == str(CONF) and config_dir() == CONF
    assert user_path("pkg://thor2exp.conf/render/manifests/shared_meshes.yaml", "m") == \
        str(CONF / "render" / "manifests" / "shared_meshes.yaml")


def test_one_rule_for_workers_and_paths(tmp_path, monkeypatch):
    assert check_workers(3, "workers") == 3 and check_workers(-1, "workers") == (os.cpu_count() or 1)
    for bad in (0, -2, 1.5, "2", True):
        with pytest.raises(ConfigError, match="workers"):
            check_workers(bad, "workers")
    monkeypatch.chdir(tmp_path)
    assert user_path("a/b", "x") == str(tmp_path / "a" / "b")
    assert user_path("~/q", "x") == os.path.expanduser("~/q")
    with pytest.raises(ConfigError, match="x: no value set"):
        user_path("???", "x")


def test_every_app_builds_one_frozen_typed_config(tmp_path, monkeypatch):
    from thor2exp.experiments.main import MainAppConfig
    from thor2exp.color.app import ColornetAppConfig
    from thor2exp.data.app import PrepareAppConfig
    from thor2exp.describe import DescribeParams
    from thor2exp.render.app import RenderAppConfig
    from thor2exp.render.sphere import ViewSphereParams

    monkeypatch.chdir(tmp_path)
    plain = lambda name, *ov: OmegaConf.to_container(_compose(name, ["workers=-1", *ov]), resolve=True)  # noqa: E731
    cn = build_params(ColornetAppConfig, plain("colornet_app", "cache_dir=cn"), "colornet_app")
    assert cn.colornet == ColorNetworkParams() and cn.cache_dir == str(tmp_path / "cn")
    rd = build_params(RenderAppConfig, plain("render_app", "views_root=v"), "render_app")
    assert isinstance(rd.render.views, ViewSphereParams) and rd.views_root == str(tmp_path / "v")
    pr = build_params(PrepareAppConfig, plain("prepare_app", "dataset.root=lib"), "prepare_app")
    assert isinstance(pr.descriptor, DescribeParams) and pr.dataset["root"] == str(tmp_path / "lib")
    assert pr.colornet == ColorNetworkParams()
    assert build_params(PrepareAppConfig, plain("prepare_app", "dataset.root=lib", "~colornet"), "p").colornet is None
    mn = build_params(MainAppConfig, plain("main"), "main")
    for app in (cn, rd, pr, mn):
        assert app.workers == (os.cpu_count() or 1)  # the shared rule: -1 = one per core
        with pytest.raises(dataclasses.FrozenInstanceError):
            app.workers = 1
    with pytest.raises(ConfigError, match="progres"):
        build_params(PrepareAppConfig, {**plain("prepare_app", "dataset.root=lib"), "progres": False}, "prepare_app")


def test_main_composes_the_dataset_group_for_its_stages():
    from thor2exp.experiments.main import MainAppConfig

    cfg = OmegaConf.to_container(_compose("main", ["data_root=/d"]), resolve=True)
    assert cfg["datasets"]["views"]["_target_"] == "thor2exp.data.synthetic.SyntheticLibrary"
    assert cfg["datasets"]["scenes"]["_target_"] == "thor2exp.data.uwis.UWISReader"
    stages = build_params(MainAppConfig, cfg, "main").stage_configs()
    assert stages["02_render"]["views_root"] == stages["03_prepare_views"]["dataset"]["root"] == "/d/views"
    assert stages["02_render"]["scenes_root"] == stages["04_prepare_scenes"]["dataset"]["root"] == "/d/scenes"


def test_dataset_check_files_reaches_the_reader(tmp_path):
    from thor2exp.data.app import run_prepare

    lib = tmp_path / "views"
    make_synthetic_library(lib, azimuths=(0, 90), polars=(40,), size=(60, 45))
    victim = next(lib.rglob("*.png"))
    victim.unlink()
    cfg = _compose("prepare_app", [f"dataset.root={lib}", f"cache_dir={tmp_path / 'cache'}", "~colornet",
                                   "progress=false", "dataset.check_files=true"])
    with pytest.raises(DatasetError, match="missing view file") as e:
        run_prepare(cfg, tmp_path / "run")
    assert e.value.path == str(victim)
