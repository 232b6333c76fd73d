"""The thor2-prepare app (composed with Hydra, run in-process) and the datamodule configs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from fabricate import make_synthetic_library
from thor2exp.data.app import run_prepare
from thor2exp.errors import ConfigError

CONF = Path(__file__).resolve().parents[1] / "conf"


def compose_cfg(name: str, overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(name, overrides=overrides)


@pytest.fixture(scope="module")
def lib(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("applib") / "views"
    make_synthetic_library(root, azimuths=(0, 45, 90, 135), polars=(40, 140), size=(100, 75))
    return root


def test_prepare_app_computes_then_hits(lib, tmp_path, capsys):
    over = [f"dataset.root={lib}", f"cache_dir={tmp_path / 'cache'}", "~colornet", "progress=false"]
    cfg = compose_cfg("prepare_app", over)
    s = run_prepare(cfg, tmp_path / "run1")
    out = capsys.readouterr().out
    assert s["complete"] and s["descriptors"] == 2 * 4 * 2 * 4 and s["skipped"] == 0
    assert s["units"]["computed"] == 4 and len(s["entries"]) == 1
    assert "descriptors" in out and "skipped" in out and s["entries"][0]["key"] in out
    info = json.loads((tmp_path / "run1" / "run_info.json").read_text())
    assert info["prepare"]["n_records"] == s["descriptors"] and info["config"]["cache_dir"] == str(tmp_path / "cache")
    assert json.loads((tmp_path / "run1" / "prepare_summary.json").read_text()) == s
    again = run_prepare(compose_cfg("prepare_app", over + ["workers=2"]), tmp_path / "run2")
    assert again["units"]["computed"] == 0 and again["entries"][0]["key"] == s["entries"][0]["key"]


def test_prepare_app_shards_then_assembles(lib, tmp_path):
    over = [f"dataset.root={lib}", f"cache_dir={tmp_path / 'cache'}", "~colornet", "progress=false"]
    s0 = run_prepare(compose_cfg("prepare_app", over + ["shard=0/2"]), tmp_path / "r0")
    assert not s0["complete"] and s0["units"]["computed"] == 2 and s0["units"]["missing"] == 2
    s1 = run_prepare(compose_cfg("prepare_app", over + ["shard=1/2"]), tmp_path / "r1")
    assert s1["complete"] and s1["units"]["computed"] == 2
    s2 = run_prepare(compose_cfg("prepare_app", over + ["assemble_only=true"]), tmp_path / "r2")
    assert s2["complete"] and s2["units"]["computed"] == 0 and s2["descriptors"] == s1["descriptors"]


def test_prepare_app_rejects_bad_config(lib, tmp_path):
    over = [f"cache_dir={tmp_path / 'cache'}", "~colornet", "progress=false"]
    with pytest.raises(ConfigError, match="dataset.root"):
        run_prepare(compose_cfg("prepare_app", over), tmp_path / "r")
    with pytest.raises(ConfigError, match="workers"):
        run_prepare(compose_cfg("prepare_app", over + [f"dataset.root={lib}", "workers=0"]), tmp_path / "r")
    with pytest.raises(ConfigError, match="shard"):
        run_prepare(compose_cfg("prepare_app", over + [f"dataset.root={lib}", "shard=3/2"]), tmp_path / "r")
    with pytest.raises(ConfigError, match="descriptor"):
        run_prepare(compose_cfg("prepare_app", over + [f"dataset.root={lib}", "+descriptor.no_such_key=1"]),
                    tmp_path / "r")


@pytest.mark.parametrize("dm_name", ["library", "eval"])
def test_datamodule_configs_compose_and_instantiate(lib, tmp_path, dm_name):
    dataset = "synthetic" if dm_name == "library" else "scenes"
    cfg = compose_cfg("prepare_app", [f"+datamodule={dm_name}", f"dataset={dataset}", f"dataset.root={lib}",
                                      f"cache_dir={tmp_path / 'cache'}"])
    dm = instantiate(cfg.datamodule)
    assert dm.cache_dir == str(tmp_path / "cache")
    assert dm.colornet is not None  # the default colour network config is passed through
    if dm_name == "library":
        assert dm.view_set == "front" and dm.layers == 7 and dm.split.seed == 2022
        assert dm.root == str(lib)
    else:
        assert dm.dataset_cfg["root"] == str(lib) and dm.layers == 7


def test_prepare_app_on_a_frame_dataset_reports_skips_by_reason(tmp_path, capsys):
    from test_datamodules import make_scene_tree

    from thor2exp.errors import DatasetError

    make_scene_tree(tmp_path / "scenes2", videos=(41, 176), frames=1)  # 176's frame is corrupt
    over = [f"cache_dir={tmp_path / 'cache'}", "~colornet", "progress=false", "dataset=scenes",
            f"dataset.root={tmp_path / 'scenes2'}", "+dataset.aliases.mug_3=mug"]
    s = run_prepare(compose_cfg("prepare_app", over), tmp_path / "run")
    assert s["complete"] and s["descriptors"] == 2 and s["entries"][0]["stage"] == "frames"
    assert s["skipped_by_reason"]["too_few_points"] == 1 and s["skipped_by_reason"]["unknown_class"] == 1
    assert s["skipped_by_reason"]["corrupt_input"] >= 1
    assert "too_few_points=1" in capsys.readouterr().out
    with pytest.raises(DatasetError, match="strict"):
        run_prepare(compose_cfg("prepare_app", over + ["strict=true", f"cache_dir={tmp_path / 'c2'}"]),
                    tmp_path / "run2")
