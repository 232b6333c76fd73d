"""The thor2-render app (run_render) and its contact sheet, composed from conf/render_app.yaml in-process."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from thor2exp.errors import ConfigError
from thor2exp.render.app import run_render
from thor2exp.render.contact import colorize_depth, colorize_labels, tile_rows

REPO = Path(__file__).resolve().parents[1]

TINY_SCENES = [
    "render@render.scenes=scenes_small",
    "render.scenes.environments=[lounge]",
    "render.scenes.levels=[2]",
    "render.scenes.frames_per_video=1",
    "render.scenes.placement.n_objects=[3,3]",
]
TINY_VIEWS = [
    "render.objects.include=[can_red,mug_blue]",
    "render.views.width=160",
    "render.views.height=120",
    "render.views.azimuth_step_deg=120",
    "render.views.polar_start_deg=50",
    "render.views.polar_stop_deg=130",
    "render.views.polar_step_deg=80",
]


def _cfg(tmp_path: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        return compose(config_name="render_app", overrides=[
            f"views_root={tmp_path / 'views'}", f"scenes_root={tmp_path / 'scenes'}", "progress=false",
            "contact.tile_width=160", *overrides])


def test_app_config_composes_with_hydra_defaults():
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose(config_name="render_app", return_hydra_config=True)
    assert cfg.job == "both" and cfg.render.objects.source == "procedural"
    assert cfg.hydra.job.chdir is False  # conf/hydra/default.yaml is in the defaults
    assert str(cfg.views_root).endswith("data/views") and str(cfg.scenes_root).endswith("data/scenes")


def test_scenes_job_writes_run_info_summary_and_contact_sheet(tmp_path):
    run = tmp_path / "run"
    summary = run_render(_cfg(tmp_path, "job=scenes", *TINY_SCENES), run)
    s = summary["scenes"]
    assert (s["rendered"], s["skipped"], s["failed"]) == (1, 0, [])
    assert (tmp_path / "scenes" / "179" / "images" / "000000_poses.yaml").is_file()  # lounge, light 1, low, kitchen
    info = json.loads((run / "run_info.json").read_text())
    assert info["config"]["job"] == "scenes" and "versions" in info
    assert json.loads((run / "render_summary.json").read_text()) == summary
    sheet = cv2.imread(str(run / "contact_sheet.png"), cv2.IMREAD_UNCHANGED)
    assert sheet is not None and sheet.ndim == 3 and sheet.shape[1] == 6 + 3 * (160 + 6)  # rgb | depth | labels
    again = run_render(_cfg(tmp_path, "job=scenes", *TINY_SCENES), tmp_path / "run2")
    assert (again["scenes"]["rendered"], again["scenes"]["skipped"]) == (0, 1)  # resumed


def test_both_jobs(tmp_path):
    run = tmp_path / "run"
    summary = run_render(_cfg(tmp_path, "job=both", *TINY_SCENES, *TINY_VIEWS), run)
    assert summary["objects"] == ["can_red", "mug_blue"]
    assert summary["views"]["rendered"] == 2 * 3 * 2 and summary["views"]["skipped"] == 0
    assert summary["scenes"]["rendered"] == 1
    assert (tmp_path / "views" / "library.json").is_file()
    sheet = cv2.imread(str(run / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[0] > 3 * 100  # two view rows and one scene row


@pytest.mark.parametrize("override,match", [("job=everything", "job"), ("+colour=1", "unknown key"),
                                            ("+render.scenes.seeed=1", "seeed")])
def test_bad_config_fails_before_any_work(tmp_path, override, match):
    with pytest.raises(ConfigError, match=match):
        run_render(_cfg(tmp_path, override), tmp_path / "run")
    assert not (tmp_path / "scenes").exists() and not (tmp_path / "views").exists()


def test_depth_and_label_colouring():
    z = np.array([[0.0, 1.0], [1.5, 2.0]])
    c = colorize_depth(z)
    assert c.dtype == np.uint8 and c.shape == (2, 2, 3)
    assert (c[0, 0] == 0).all() and not (c[1, 1] == 0).all()
    assert not np.array_equal(c[0, 1], c[1, 1])
    assert (colorize_depth(np.zeros((3, 3))) == 0).all()
    lab = np.array([[0, 1, 2, 3]])
    col = colorize_labels(lab)
    assert (col[0, 0] == 0).all() and len({tuple(x) for x in col[0, 1:]}) == 3
    over = colorize_labels(lab, np.full((1, 4, 3), 200, np.uint8))
    assert over[0, 0].max() < 200  # background dimmed under the overlay
    sheet = tile_rows([("a", [np.zeros((10, 20, 3), np.uint8)] * 2)], tile_width=40)
    assert sheet.shape[1] == 6 + 2 * 46


def test_view_crop_keeps_the_object_and_the_aspect():
    from thor2exp.render.contact import _crop_box

    m = np.zeros((600, 800), bool)
    m[280:320, 390:420] = True
    r0, r1, c0, c1 = _crop_box(m)
    assert r0 <= 280 and r1 >= 320 and c0 <= 390 and c1 >= 420
    assert (c1 - c0) / (r1 - r0) == pytest.approx(800 / 600, rel=0.02)
    assert _crop_box(np.zeros((6, 8), bool)) == (0, 6, 0, 8)
