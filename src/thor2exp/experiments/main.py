"""The end-to-end main job (``thor2-main``) on the embedded default: data the project makes itself.

Stages, each a plain call of the stage's own app function with its own sub-config, each writing into its own
numbered sub-folder of the run folder (so nothing a stage wrote is overwritten by a later one):

1. ``01_colornet``: build (or load from the cache) the Mapper colour network; draw it.
2. ``02_render``: write the procedural object set, render THOR's view-sphere library of it (the training data)
   and cluttered tabletop scenes in the UW-IS layout (the test data); a contact sheet.
3. ``03_prepare_views``: TOPS / TOPS2 of every training view and flip augmentation, into the descriptor cache.
4. ``04_prepare_scenes``: TOPS / TOPS2 and THOR's view facts of every object of every scene frame.
5. ``main_summary.json`` + a printed report: what was made, how many descriptors, skipped objects by reason.

Every stage resumes: a rerun with the same config reuses the colour network, the rendered views and frames and
the cached descriptors, and only computes what is missing. Training the M1 / M2 view-set libraries, the THOR2
decision and the paper-style tables are not part of this job; the composed pipeline ``thor2-run``
(:mod:`thor2exp.experiments.pipeline`) runs them, and the summary points there rather than printing numbers it did
not compute.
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

__all__ = ["MainAppConfig", "run_main"]

#: Stages of the full THOR2 pipeline that this job does not run yet (reported, never faked).
PENDING_STAGES = (
    "train the M1 (TOPS) and M2 (TOPS2) view-set libraries",
    "THOR2 decision (object unity, M1/M2 fusion) on the scene objects",
    "metrics and paper-style tables over seeds",
)


@dataclasses.dataclass(frozen=True)
class MainAppConfig:
    """``conf/main.yaml``, validated before any stage runs (a misspelt key fails naming itself).

    ``datasets.views`` / ``datasets.scenes`` are the composed ``dataset/`` groups the render stage writes and the
    prepare stages read; ``workers`` (every stage) follows the shared rule; paths become absolute."""

    data_root: str
    cache_dir: str
    datasets: Mapping[str, Any]
    colornet: Mapping[str, Any]
    descriptor: Mapping[str, Any]
    render: Mapping[str, Any]
    contact: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    workers: int = 2
    progress: bool = True
    paths: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        for k in ("data_root", "cache_dir"):
            object.__setattr__(self, k, user_path(getattr(self, k), k))
            check_folder_target(getattr(self, k), k)
        object.__setattr__(self, "workers", check_workers(self.workers, "workers"))
        check_bool(self.progress, "progress")
        if not isinstance(self.datasets, Mapping) or sorted(self.datasets) != ["scenes", "views"]:
            raise ConfigError(f"datasets: expected the two dataset configs `views` and `scenes`, got "
                              f"{sorted(self.datasets) if isinstance(self.datasets, Mapping) else self.datasets!r}")

    def stage_configs(self) -> dict[str, dict[str, Any]]:
        """The plain config of every stage app, in run order."""
        common = {"descriptor": self.descriptor, "colornet": self.colornet, "cache_dir": self.cache_dir,
                  "workers": self.workers, "shard": None, "strict": False, "verify": "checksum",
                  "assemble_only": False, "progress": self.progress}
        views, scenes = dict(self.datasets["views"]), dict(self.datasets["scenes"])
        return {
            "01_colornet": {"colornet": self.colornet, "cache_dir": str(Path(self.cache_dir) / "colornet"),
                            "plot": True, "workers": self.workers, "progress": self.progress},
            "02_render": {"job": "both", "views_root": views.get("root"), "scenes_root": scenes.get("root"),
                          "workers": self.workers, "progress": self.progress, "overwrite": False,
                          "contact": self.contact, "render": self.render},
            "03_prepare_views": dict(common, dataset=views),
            "04_prepare_scenes": dict(common, dataset=scenes),
        }


def run_main(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Run every stage of the default pipeline that exists; return (and write) the summary."""
    from ..color.app import ColornetAppConfig, run_colornet
    from ..data.app import PrepareAppConfig, run_prepare
    from ..render.app import RenderAppConfig, run_render

    t_start = time.perf_counter()
    c = dict(to_plain(cfg) or {})
    c.pop("hydra", None)
    app = build_params(MainAppConfig, c, "main")
    stages = app.stage_configs()
    # Validate every stage's config before the first one runs (a typo fails in a second, not after the render).
    for name, cls, where in (("01_colornet", ColornetAppConfig, "main (colour network)"),
                             ("02_render", RenderAppConfig, "main (render)"),
                             ("03_prepare_views", PrepareAppConfig, "main (views)"),
                             ("04_prepare_scenes", PrepareAppConfig, "main (scenes)")):
        build_params(cls, stages[name], where)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_info(run_dir, c)

    data_root, cache_dir = Path(app.data_root), Path(app.cache_dir)
    timings: dict[str, float] = {}

    def stage(name: str, fn) -> dict[str, Any]:
        print(f"\n=== thor2-main: {name} ===", flush=True)
        t0 = time.perf_counter()
        out = fn(stages[name], run_dir / name)
        timings[name] = round(time.perf_counter() - t0, 3)
        return out

    colornet = stage("01_colornet", run_colornet)
    render = stage("02_render", run_render)
    views = stage("03_prepare_views", run_prepare)
    scenes = stage("04_prepare_scenes", run_prepare)

    summary = {
        "colornet": {k: colornet.get(k) for k in ("n_regions", "n_edges", "coverage", "artifact")},
        "render": render,
        "training_descriptors": views,
        "scene_descriptors": scenes,
        "pending_stages": list(PENDING_STAGES),
        "seconds": dict(timings, total=round(time.perf_counter() - t_start, 3)),
        "outputs": {"data_root": str(data_root), "cache_dir": str(cache_dir), "run_dir": str(run_dir)},
    }
    atomic_write_text(run_dir / "main_summary.json", json.dumps(summary, indent=2, sort_keys=True, default=str))
    print(_report(summary), flush=True)
    return summary


def _report(s: Mapping[str, Any]) -> str:
    cn, tv, sc = s["colornet"], s["training_descriptors"], s["scene_descriptors"]

    def skipped(d: Mapping[str, Any]) -> str:
        reasons = ", ".join(f"{r}={n}" for r, n in d.get("skipped_by_reason", {}).items())
        return f"{d.get('skipped', 0)}" + (f" ({reasons})" if reasons else "")

    lines = [
        "",
        "=== thor2-main summary ===",
        f"colour network     {cn['n_regions']} regions, {cn['n_edges']} edges, "
        f"coverage {100 * float(cn['coverage']):.4f} % of 256^3",
        f"training views     {tv['descriptors']} descriptors (views x 4 flips), skipped views {skipped(tv)}",
        f"scene objects      {sc['descriptors']} descriptors, skipped objects {skipped(sc)}",
        f"run folder         {s['outputs']['run_dir']}",
        f"data / cache       {s['outputs']['data_root']}  /  {s['outputs']['cache_dir']}",
        "seconds            " + ", ".join(f"{k}={v:.1f}" for k, v in s["seconds"].items()),
        "not run yet        " + "; ".join(s["pending_stages"]) + " (thor2-run runs them: docs/experiments.md)",
    ]
    return "\n".join(lines)
