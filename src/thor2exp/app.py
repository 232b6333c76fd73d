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
(:mod:`thor2exp.pipeline`) runs them, and the summary points there rather than printing numbers it did not compute.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping

from .config import to_plain
from .errors import ConfigError, require_keys
from .runinfo import atomic_write_text, write_run_info

__all__ = ["run_main"]

_KEYS = ("data_root", "cache_dir", "workers", "progress", "colornet", "descriptor", "render", "contact", "hydra")

#: Stages of the full THOR2 pipeline that this job does not run yet (reported, never faked).
PENDING_STAGES = (
    "train the M1 (TOPS) and M2 (TOPS2) view-set libraries",
    "THOR2 decision (object unity, M1/M2 fusion) on the scene objects",
    "metrics and paper-style tables over seeds",
)


def run_main(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Run every stage of the default pipeline that exists; return (and write) the summary."""
    from .color.app import run_colornet
    from .data.app import run_prepare
    from .render.app import run_render

    t_start = time.perf_counter()
    c = dict(to_plain(cfg) or {})
    c.pop("hydra", None)
    require_keys(c, _KEYS, "main")
    for key in ("data_root", "cache_dir"):
        if c.get(key) in (None, "", "???"):
            raise ConfigError(f"main.{key}: required, e.g. {key}=outputs/default")
    workers = c.get("workers", 1)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"main.workers={workers!r}: must be an integer >= 1")
    progress = bool(c.get("progress", True))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_info(run_dir, c)

    data_root = Path(c["data_root"])
    cache_dir = Path(c["cache_dir"])
    views_root, scenes_root = data_root / "views", data_root / "scenes"
    timings: dict[str, float] = {}

    def stage(name: str, fn, sub_cfg: Mapping[str, Any]) -> dict[str, Any]:
        print(f"\n=== thor2-main: {name} ===", flush=True)
        t0 = time.perf_counter()
        out = fn(sub_cfg, run_dir / name)
        timings[name] = round(time.perf_counter() - t0, 3)
        return out

    colornet = stage("01_colornet", run_colornet, {
        "colornet": c.get("colornet"), "cache_dir": str(cache_dir / "colornet"), "plot": True,
        "workers": workers, "progress": progress})
    render = stage("02_render", run_render, {
        "job": "both", "views_root": str(views_root), "scenes_root": str(scenes_root), "workers": workers,
        "progress": progress, "overwrite": False, "contact": c.get("contact") or {}, "render": c.get("render") or {}})
    common = {"descriptor": c.get("descriptor"), "colornet": c.get("colornet"), "cache_dir": str(cache_dir),
              "workers": workers, "shard": None, "strict": False, "verify": "checksum", "assemble_only": False,
              "progress": progress}
    views = stage("03_prepare_views", run_prepare, dict(common, dataset={
        "_target_": "thor2exp.data.synthetic.SyntheticLibrary", "root": str(views_root)}))
    scenes = stage("04_prepare_scenes", run_prepare, dict(common, dataset={
        "_target_": "thor2exp.data.uwis.UWISReader", "root": str(scenes_root)}))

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
