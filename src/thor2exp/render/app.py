"""The ``thor2-render`` app: the synthetic view library and / or cluttered test scenes, plus a contact sheet.

``thor2exp.cli.render`` (Hydra, ``config_name="render_app"``) calls :func:`run_render` with the composed config
and the run folder. The function is plain, so tests call it in-process with a composed config.

Config (``conf/render_app.yaml``)::

    job: both                  # views | scenes | both
    views_root: .../data/views
    scenes_root: .../data/scenes
    workers: 1                 # processes (views: per-view pool; scenes: per-frame pool)
    progress: true
    overwrite: false           # scenes: regenerate a folder made with other parameters
    contact: {tile_width, n_views, n_scenes}
    render:
      objects: {...}           # thor2exp.render.ObjectSetParams (group render/objects)
      views: {...}             # thor2exp.render.ViewSphereParams (render/views.yaml)
      scenes: {...}            # thor2exp.render.scenes.SceneParams (render/scenes*.yaml)

Writes into the run folder: ``run_info.json`` (resolved config, versions, git), ``render_summary.json`` (what
was rendered / skipped / failed, timings) and ``contact_sheet.png``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

from ..config import build_params, to_plain
from ..errors import ConfigError, require_keys
from ..runinfo import atomic_write_text, write_run_info
from .contact import ContactSheetParams, write_contact_sheet

__all__ = ["run_render", "REPO_ROOT"]

#: The checkout holding ``conf/`` (relative object-manifest paths are resolved against it).
REPO_ROOT = Path(__file__).resolve().parents[3]
_TOP_KEYS = ("job", "views_root", "scenes_root", "workers", "progress", "overwrite", "contact", "render")
_JOBS = ("views", "scenes", "both")


def _plain(cfg: Any) -> dict[str, Any]:
    c = to_plain(cfg)
    if not isinstance(c, Mapping):
        raise ConfigError(f"render app: expected a mapping config, got {type(cfg).__name__}")
    return dict(c)


def run_render(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Run the configured render job(s); returns the summary also written to ``render_summary.json``."""
    from .library import render_view_library
    from .objects import ObjectSetParams, load_object_set
    from .scenes import SceneParams, generate_scenes
    from .sphere import ViewSphereParams

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    c = _plain(cfg)
    c.pop("hydra", None)
    require_keys(c, _TOP_KEYS, "render_app")
    job = c.get("job", "both")
    if job not in _JOBS:
        raise ConfigError(f"render_app.job: {job!r} is not one of {list(_JOBS)}")
    render_cfg = c.get("render") or {}
    require_keys(render_cfg, ("objects", "views", "scenes"), "render_app.render")
    workers = int(c.get("workers", 1))
    if workers < 0:
        raise ConfigError("render_app.workers must be >= 0")
    progress = bool(c.get("progress", True))
    contact = build_params(ContactSheetParams, c.get("contact"), "render_app.contact")
    obj_params = build_params(ObjectSetParams, render_cfg.get("objects"), "render_app.render.objects")
    do_views, do_scenes = job in ("views", "both"), job in ("scenes", "both")
    # Build every parameter object before any work, so a typo fails in a second, not after an hour of views.
    view_params = build_params(ViewSphereParams, render_cfg.get("views"), "render_app.render.views") \
        if do_views else None
    scene_params = build_params(SceneParams, render_cfg.get("scenes"), "render_app.render.scenes") \
        if do_scenes else None
    views_root = Path(str(c.get("views_root") or "outputs/data/views"))
    scenes_root = Path(str(c.get("scenes_root") or "outputs/data/scenes"))

    write_run_info(run_dir, cfg)
    objects = load_object_set(obj_params, base_dir=REPO_ROOT)
    summary: dict[str, Any] = {"job": job, "objects": [o.name for o in objects]}
    if do_views:
        s = render_view_library(objects, views_root, view_params, workers=workers, progress=progress)
        summary["views"] = {"root": str(views_root), "n_objects": s.n_objects, "n_views_total": s.n_views_total,
                            "rendered": s.rendered, "skipped": s.skipped, "seconds": round(s.seconds, 3),
                            "views_per_second": None if s.rendered == 0 else round(s.views_per_second, 3)}
    if do_scenes:
        s = generate_scenes(objects, scenes_root, scene_params, progress=progress,
                            overwrite=bool(c.get("overwrite", False)), workers=workers)
        summary["scenes"] = {"root": str(scenes_root), "n_videos": s.n_videos, "n_frames_total": s.n_frames_total,
                             "rendered": s.rendered, "skipped": s.skipped, "failed": list(s.failed),
                             "seconds": round(s.seconds, 3), "attempts": s.attempts,
                             "seconds_per_frame": None if s.rendered == 0 else round(s.seconds_per_frame, 3)}
    sheet = write_contact_sheet(run_dir / "contact_sheet.png", views_root if do_views else None,
                                scenes_root if do_scenes else None, contact)
    summary["contact_sheet"] = None if sheet is None else str(sheet)
    atomic_write_text(run_dir / "render_summary.json", json.dumps(summary, indent=2, sort_keys=True))
    if do_scenes and summary["scenes"]["failed"]:
        print(f"thor2-render: {len(summary['scenes']['failed'])} scene frame(s) missed their occlusion level and "
              f"were not written: {summary['scenes']['failed'][:10]} (see render_summary.json)")
    return summary
