"""Realistic cluttered frame sets for the benchmarks, generated once with the project's scene renderer and cached.

Two sets, both 1280 x 720 in the UW-IS layout (so ``UWISReader`` reads them as it reads UW-IS Occluded):

* ``procedural``: the 16 procedural objects, both environments, light 1, every occlusion level (none / low / high)
  and category, 2 frames per video: 36 frames (quick: 6, one category).
* ``meshes``: the real scanned meshes of ``../shared/assets/meshes`` (``conf/render/manifests/shared_meshes.yaml``:
  soap, toothpaste = kitchen, stapler = tools), both environments and lights, every level, 3 frames per video:
  72 frames (quick: 6). Skipped (``None``) when the meshes are absent.

The sets live under ``$THOR2EXP_OUTPUTS/bench_frames`` (default ``<repo>/outputs/bench_frames``). The scene
generator resumes: a rerun with the same parameters renders nothing and only checks that every frame is there; a
set cached by other generator parameters is rendered again. First generation: ~20 s (quick) / ~3 min (full).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "conf" / "render" / "manifests" / "shared_meshes.yaml"


def cache_dir() -> Path:
    base = os.environ.get("THOR2EXP_OUTPUTS")
    return (Path(base) if base else ROOT / "outputs") / "bench_frames"


def _params(kind: str, quick: bool):
    from thor2exp.render.scenes import SceneParams

    p = SceneParams()
    if kind == "procedural":
        return dataclasses.replace(p, environments=("warehouse", "lounge"), lights=(1,), levels=(1, 2, 3),
                                   categories=("kitchen",) if quick else ("kitchen", "food", "tools"),
                                   videos_per_condition=1, frames_per_video=1 if quick else 2)
    return dataclasses.replace(p, environments=("warehouse", "lounge"), lights=(1,) if quick else (1, 2),
                               levels=(1, 2, 3), categories=("kitchen",) if quick else ("kitchen", "tools"),
                               videos_per_condition=1, frames_per_video=1 if quick else 3)


def frame_set(kind: str, quick: bool = False, workers: int = 1) -> Path | None:
    """Root of the cached ``kind`` set (``"procedural"`` or ``"meshes"``), generated if needed; None if the
    real meshes are absent."""
    from thor2exp.render import load_mesh_manifest, procedural_objects
    from thor2exp.render.scenes import generate_scenes

    if kind == "procedural":
        objects = procedural_objects(0)
    elif kind == "meshes":
        try:
            objects = load_mesh_manifest(MANIFEST)
        except Exception:  # the shared meshes are absent on a user's machine
            return None
    else:
        raise ValueError(f"unknown frame set {kind!r}")
    from thor2exp.errors import ConfigError

    root = cache_dir() / f"{kind}{'_quick' if quick else ''}"
    params = _params(kind, quick)
    try:
        s = generate_scenes(objects, root, params, progress=False, workers=workers, overwrite=False)
    except ConfigError:  # cached with other generator parameters / objects: render the set again
        s = generate_scenes(objects, root, params, progress=False, workers=workers, overwrite=True)
    if s.failed:
        print(f"[bench frames] {kind}: {len(s.failed)} frames missed their occlusion target: {list(s.failed)[:5]}")
    return root


if __name__ == "__main__":  # pre-generate: python -m benchmarks.frames [--quick]
    import sys

    q = "--quick" in sys.argv
    for k in ("procedural", "meshes"):
        print(k, frame_set(k, quick=q, workers=int(os.environ.get("BENCH_WORKERS", "1"))))
