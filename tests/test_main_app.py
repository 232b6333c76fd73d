"""The end-to-end main job (thor2-main) on a tiny version of the embedded default, and config composition."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from thor2exp.errors import ConfigError

CONF = Path(__file__).resolve().parents[1] / "conf"


def _compose(name: str, overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(name, overrides=overrides, return_hydra_config=False)


@pytest.mark.parametrize("name", ["main", "colornet_app", "render_app", "prepare_app"])
def test_every_app_config_composes(name):
    cfg = _compose(name, [])
    assert cfg is not None and len(cfg) > 0


def _tiny(tmp_path: Path) -> list[str]:
    return [
        "colornet=grid8",
        f"data_root={tmp_path / 'data'}",
        f"cache_dir={tmp_path / 'cache'}",
        "workers=1",
        "progress=false",
        "render@render.scenes=scenes_small",
        "render.scenes.levels=[1]",
        "render.scenes.frames_per_video=1",
        "render.scenes.environments=[warehouse]",
        "render.views.azimuth_step_deg=120",
        "render.views.polar_step_deg=80",
        "render.views.width=200",
        "render.views.height=150",
        "render.objects.include=[can_red,can_blue,mug_red]",
        "contact.n_views=2",
        "contact.n_scenes=1",
    ]


def test_main_job_runs_end_to_end_and_resumes(tmp_path, capsys):
    from thor2exp.experiments.main import run_main

    cfg = _compose("main", _tiny(tmp_path))
    first = run_main(cfg, tmp_path / "run1")
    out = capsys.readouterr().out
    assert "thor2-main summary" in out and "not run yet" in out
    # 3 objects x 3 azimuths x 3 polar angles, 4 flips each, minus the counted skips
    tv = first["training_descriptors"]
    assert tv["complete"] and tv["descriptors"] + tv["skipped"] == 3 * 3 * 3 * 4
    sc = first["scene_descriptors"]
    assert sc["complete"] and sc["descriptors"] + sc["skipped"] >= 3
    for sub in ("01_colornet", "02_render", "03_prepare_views", "04_prepare_scenes"):
        assert (tmp_path / "run1" / sub / "run_info.json").is_file()
    assert (tmp_path / "run1" / "01_colornet" / "colornet.png").stat().st_size > 0
    assert (tmp_path / "run1" / "02_render" / "contact_sheet.png").stat().st_size > 0
    saved = json.loads((tmp_path / "run1" / "main_summary.json").read_text())
    assert saved["training_descriptors"]["descriptors"] == tv["descriptors"]

    # A second run reuses everything: nothing rendered or computed again, same counts; run1 is untouched.
    second = run_main(cfg, tmp_path / "run2")
    assert second["render"]["views"]["rendered"] == 0 and second["render"]["scenes"]["rendered"] == 0
    assert second["training_descriptors"]["units"]["computed"] == 0
    assert second["scene_descriptors"]["units"]["computed"] == 0
    assert second["training_descriptors"]["descriptors"] == tv["descriptors"]
    assert json.loads((tmp_path / "run1" / "main_summary.json").read_text()) == saved


def test_main_job_rejects_a_misspelt_key(tmp_path):
    from thor2exp.experiments.main import run_main

    cfg = _compose("main", _tiny(tmp_path) + ["+wokers=2"])
    with pytest.raises(ConfigError, match="wokers"):
        run_main(cfg, tmp_path / "run")
