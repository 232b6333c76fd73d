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

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Mapping

from ..config import build_params, check_bool, check_folder_target, check_workers, to_plain, user_path
from ..errors import ConfigError
from ..runinfo import atomic_write_text, write_run_info
from .contact import ContactSheetParams, write_contact_sheet
from .objects import ObjectSetParams
from .scenes import SceneParams
from .sphere import ViewSphereParams

__all__ = ["RenderAppConfig", "RenderGroups", "run_render"]

_JOBS = ("views", "scenes", "both")


@dataclasses.dataclass(frozen=True)
class RenderGroups:
    """``render.objects`` / ``render.views`` / ``render.scenes`` of the render app."""

    objects: ObjectSetParams = dataclasses.field(default_factory=ObjectSetParams)
    views: ViewSphereParams = dataclasses.field(default_factory=ViewSphereParams)
    scenes: SceneParams = dataclasses.field(default_factory=SceneParams)


@dataclasses.dataclass(frozen=True)
class RenderAppConfig:
    """``conf/render_app.yaml``, validated before any work (a misspelt key fails naming itself).

    Paths (``views_root``, ``scenes_root``, ``render.objects.manifest``) become absolute: relative = to the
    working folder. ``workers`` follows the shared rule (:func:`thor2exp.config.check_workers`)."""

    views_root: str
    scenes_root: str
    job: str = "both"
    workers: int = 1
    progress: bool = True
    overwrite: bool = False
    contact: ContactSheetParams = dataclasses.field(default_factory=ContactSheetParams)
    render: RenderGroups = dataclasses.field(default_factory=RenderGroups)
    paths: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.job not in _JOBS:
            raise ConfigError(f"job: {self.job!r} is not one of {list(_JOBS)}")
        object.__setattr__(self, "workers", check_workers(self.workers, "workers"))
        for k in ("progress", "overwrite"):
            check_bool(getattr(self, k), k)
        for k in ("views_root", "scenes_root"):
            object.__setattr__(self, k, user_path(getattr(self, k), k))
        if self.do_views:
            check_folder_target(self.views_root, "views_root")
        if self.do_scenes:
            check_folder_target(self.scenes_root, "scenes_root")
        objects = self.render.objects
        if objects.manifest is not None:
            manifest = user_path(objects.manifest, "render.objects.manifest")
            object.__setattr__(self, "render", dataclasses.replace(
                self.render, objects=dataclasses.replace(objects, manifest=manifest)))

    @property
    def do_views(self) -> bool:
        return self.job in ("views", "both")

    @property
    def do_scenes(self) -> bool:
        return self.job in ("scenes", "both")


def run_render(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Run the configured render job(s); print a summary; return it (also written to ``render_summary.json``)."""
    from .library import render_view_library
    from .objects import load_object_set
    from .scenes import generate_scenes

    t0 = time.perf_counter()
    c = to_plain(cfg)
    if not isinstance(c, Mapping):
        raise ConfigError(f"render app: expected a mapping config, got {type(cfg).__name__}")
    c = dict(c)
    c.pop("hydra", None)
    # Every parameter object is built before any work, so a typo fails in a second, not after an hour of views.
    app = build_params(RenderAppConfig, c, "render_app")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    views_root, scenes_root = Path(app.views_root), Path(app.scenes_root)
    write_run_info(run_dir, c)
    objects = load_object_set(app.render.objects)
    summary: dict[str, Any] = {"job": app.job, "objects": [o.name for o in objects]}
    if app.do_views:
        s = render_view_library(objects, views_root, app.render.views, workers=app.workers, progress=app.progress)
        summary["views"] = {"root": str(views_root), "n_objects": s.n_objects, "n_views_total": s.n_views_total,
                            "rendered": s.rendered, "skipped": s.skipped, "seconds": round(s.seconds, 3),
                            "views_per_second": None if s.rendered == 0 else round(s.views_per_second, 3)}
    if app.do_scenes:
        s = generate_scenes(objects, scenes_root, app.render.scenes, progress=app.progress,
                            overwrite=app.overwrite, workers=app.workers)
        summary["scenes"] = {"root": str(scenes_root), "n_videos": s.n_videos, "n_frames_total": s.n_frames_total,
                             "rendered": s.rendered, "skipped": s.skipped, "failed": list(s.failed),
                             "seconds": round(s.seconds, 3), "attempts": s.attempts,
                             "seconds_per_frame": None if s.rendered == 0 else round(s.seconds_per_frame, 3)}
    sheet = write_contact_sheet(run_dir / "contact_sheet.png", views_root if app.do_views else None,
                                scenes_root if app.do_scenes else None, app.contact)
    summary["contact_sheet"] = None if sheet is None else str(sheet)
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    summary["run_dir"] = str(run_dir)
    atomic_write_text(run_dir / "render_summary.json", json.dumps(summary, indent=2, sort_keys=True))
    print(_format_summary(summary), flush=True)
    return summary


def _format_summary(s: Mapping[str, Any]) -> str:
    objects = s["objects"]
    rows = [("job", s["job"]),
            ("objects", f"{len(objects)} ({', '.join(objects[:8])}{', ...' if len(objects) > 8 else ''})")]
    if "views" in s:
        v = s["views"]
        rate = "" if v["views_per_second"] is None else f", {v['views_per_second']:.1f} views/s"
        rows.append(("views", f"{v['n_views_total']} views of {v['n_objects']} objects: rendered {v['rendered']}, "
                              f"already there {v['skipped']} ({v['seconds']:.1f} s{rate})"))
        rows.append(("", v["root"]))
    if "scenes" in s:
        sc = s["scenes"]
        rows.append(("scenes", f"{sc['n_frames_total']} frames of {sc['n_videos']} videos: rendered "
                               f"{sc['rendered']}, already there {sc['skipped']}, missed their occlusion level "
                               f"{len(sc['failed'])} ({sc['seconds']:.1f} s)"))
        rows.append(("", sc["root"]))
        if sc["failed"]:
            rows.append(("not written", ", ".join(sc["failed"][:10]) + (" ..." if len(sc["failed"]) > 10 else "")
                         + " (render_summary.json lists all)"))
    rows.append(("run folder", s["run_dir"]))
    rows.append(("seconds", f"{s['seconds']:.1f}"))
    return "thor2-render summary\n" + "\n".join(f"  {k:<12} {v}" for k, v in rows)
