"""Cluttered tabletop test scenes with controlled occlusion, written in the UW-IS Occluded layout.

A generated dataset mirrors UW-IS Occluded (spec §7, docs/FORMATS.md): videos whose ids encode environment
(warehouse < 167 <= lounge), light (1 / 2), occlusion level (1 / 2 / 3 = none / low / high) and object category
(kitchen / food / tools), so that the UW-IS reader evaluates real and generated data alike.

One **frame** = 3-8 objects of the video's category resting on a textured table in front of a textured wall and
floor, seen by a RealSense-like camera looking down at the table from 0.8-1.4 m, lit by the video's light, with the
depth passed through the sensor model (:mod:`thor2exp.render.sensor`). Each frame of a video is an independent
arrangement of the video's object set (a real UW-IS video is a moving camera around one static arrangement; here
every frame is controlled and resumable on its own; docs/DEVIATIONS.md).

**Occlusion.** The visible fraction of an object = its pixels in the scene's instance map / its pixels when it is
rendered alone from the same camera (so image truncation never counts: every object must lie inside the frame).
A frame has level 1 (none) when every object keeps >= ``none_min``, level 2 (low) when the minimum is in
[``low_min``, ``none_min``), level 3 (high) when the minimum is in [``floor``, ``low_min``); no object ever drops
below ``floor`` (it would be unrecognisable). The generator samples arrangements with a level-specific strategy
(spread out for none, objects put behind / in front of each other along the line of sight for low / high), measures
the fractions (at ``search_scale`` resolution), moves single objects to repair misses, and finally re-measures at full
resolution: only frames whose recorded full-resolution fractions satisfy the target level are written.

Frames are written atomically (temporary files, ``poses.yaml`` renamed last; a frame counts as done only when all
four files exist) and a rerun skips finished frames. Randomness: ``np.random.default_rng([seed, video, ...])``,
so each video and frame has its own stream and the output does not depend on which frames already exist.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import yaml

from ..config import params_to_dict
from ..errors import ConfigError
from ..formats.uwis import (CATEGORIES, DATASET_YAML, DEPTH_UNITS_PER_M, OCCLUSION_NAMES, SCENES_FORMAT,
                            SCENES_VERSION, frame_id, images_dir, uwis_video_id)
from ..hashing import stable_hash
from ..runinfo import atomic_write_text
from .arrangement import PlacedObject, SceneObject, polygons_overlap, prepare_objects, resting_rotations
from .backdrop import background_meshes, make_texture
from .mesh import ObjectSpec
from .scene_camera import measure_visibility, sample_camera, scene_intrinsics
from .scene_frame import OcclusionTargetMissed, SceneFrame, generate_frame
from .scene_params import (CameraParams, EnvironmentParams, LightParams, OcclusionLevels, PlacementParams, SceneParams,
                           TextureParams, light_from_dict)
from .sensor import depth_to_millimetres
from .uwis_writer import frame_complete, write_uwis_frame

# The generator's public API; the pieces live in scene_params, backdrop, arrangement, scene_camera, scene_frame and
# uwis_writer (docs/ARCHITECTURE.md), and are re-exported here.
__all__ = [
    "OcclusionLevels",
    "TextureParams",
    "LightParams",
    "EnvironmentParams",
    "CameraParams",
    "PlacementParams",
    "SceneParams",
    "SceneObject",
    "PlacedObject",
    "SceneFrame",
    "VideoPlan",
    "ScenesSummary",
    "OcclusionTargetMissed",
    "uwis_video_id",
    "plan_videos",
    "scene_categories",
    "prepare_objects",
    "make_texture",
    "background_meshes",
    "light_from_dict",
    "dataset_key",
    "scene_intrinsics",
    "sample_camera",
    "resting_rotations",
    "polygons_overlap",
    "measure_visibility",
    "generate_frame",
    "write_uwis_frame",
    "frame_complete",
    "frame_id",
    "generate_scenes",
    "GENERATOR_VERSION",
]

#: Bumped whenever the generator's output for the same parameters changes (enters the dataset key).
GENERATOR_VERSION = 1


@dataclass(frozen=True)
class VideoPlan:
    """What one video holds: its conditions, its objects (names in instance order) and its light."""

    video: int
    environment: str
    light: int
    level: int
    category: str
    index: int
    objects: tuple[SceneObject, ...]
    light_params: dict

    def to_dict(self, frames: int) -> dict[str, Any]:
        return {
            "environment": self.environment, "light": self.light, "occlusion_level": self.level,
            "occlusion": OCCLUSION_NAMES[self.level], "category": self.category, "index_in_condition": self.index,
            "objects": [o.name for o in self.objects], "classes": [o.class_name for o in self.objects],
            "light_params": {k: round(v, 6) for k, v in self.light_params.items()},
            "frames": [frame_id(i) for i in range(frames)],
        }


def _video_objects(pool: Sequence[SceneObject], all_names: set[str], n: int, duplicates: bool,
                   rng: np.random.Generator) -> tuple[SceneObject, ...]:
    n_unique = min(n, len(pool))
    first = [pool[i] for i in sorted(rng.choice(len(pool), size=n_unique, replace=False))]
    chosen = list(first)
    if duplicates and n > len(pool):
        chosen += [pool[i] for i in rng.choice(len(pool), size=n - len(pool), replace=True)]
    used: set[str] = set()
    out = []
    for o in chosen:
        name, k = o.name, 1
        while name in used:
            k += 1
            name = f"{o.name}_{k}"
            while name in all_names and name not in used:  # never shadow a real class name
                name += "_dup"
        used.add(name)
        out.append(o if name == o.name else o.renamed(name))
    return tuple(out)


def scene_categories(objs: Sequence[SceneObject], params: SceneParams) -> tuple[str, ...]:
    """``params.categories``, or with ``"auto"`` the UW-IS categories of the object set's objects (in the UW-IS
    order); an object whose category is none of them raises (it would be in no video)."""
    if params.categories != "auto":
        return tuple(params.categories)
    other = sorted({f"{o.class_name} ({o.category!r})" for o in objs if o.category not in CATEGORIES})
    if other:
        raise ConfigError(f"scenes.categories=auto: object(s) {other} have no UW-IS category; a scene video holds "
                          f"objects of one category among {list(CATEGORIES)}: give each object one (`category:` in "
                          f"the mesh manifest), or list scenes.categories explicitly")
    present = {o.category for o in objs}
    return tuple(c for c in CATEGORIES if c in present)


def plan_videos(objs: Sequence[SceneObject], params: SceneParams) -> list[VideoPlan]:
    """Every video of the dataset in ascending id, deterministic from ``params.seed``."""
    plans = []
    names = {o.name for o in objs}
    categories = scene_categories(objs, params)
    for env in params.environments:
        for light in params.lights:
            for level in params.levels:
                for cat in categories:
                    pool = [o for o in objs if o.category == cat]
                    if not pool:
                        raise ConfigError(
                            f"scenes.categories: the object set has no object of category {cat!r} (categories "
                            f"present: {sorted({o.category for o in objs})}); remove it from scenes.categories")
                    for idx in range(params.videos_per_condition):
                        vid = uwis_video_id(env, light, level, cat, idx)
                        rng = np.random.default_rng([int(params.seed), vid, 0])
                        n = int(rng.integers(params.placement.n_objects[0], params.placement.n_objects[1] + 1))
                        chosen = _video_objects(pool, names, n, params.placement.duplicates, rng)
                        lp = params.environment(env).light(light).jittered(rng)
                        plans.append(VideoPlan(vid, env, light, level, cat, idx, chosen, lp))
    return sorted(plans, key=lambda p: p.video)


@dataclass(frozen=True)
class ScenesSummary:
    """What :func:`generate_scenes` did."""

    root: Path
    n_videos: int
    n_frames_total: int
    rendered: int
    skipped: int
    failed: tuple[str, ...]
    seconds: float
    attempts: int

    @property
    def seconds_per_frame(self) -> float:
        return self.seconds / self.rendered if self.rendered else float("nan")


def dataset_key(objs: Sequence[SceneObject], params: SceneParams) -> str:
    """Hash of the parameters, the objects' meshes and the generator version (a dataset is only resumed with it)."""
    return stable_hash("scenes", GENERATOR_VERSION, params_to_dict(params),
                       [(o.name, o.category, o.mesh.content_hash()) for o in objs])


def _dataset_yaml(objs: Sequence[SceneObject], plans: Sequence[VideoPlan], params: SceneParams) -> dict[str, Any]:
    K = scene_intrinsics(params.camera.image_scale)
    return {
        "format": SCENES_FORMAT,
        "version": SCENES_VERSION,
        "classes": [o.name for o in objs],
        "ignored_classes": [],
        "intrinsics": K.to_dict(),
        "depth_units_per_m": DEPTH_UNITS_PER_M,
        "generator": {
            "name": "thor2exp.render.scenes",
            "generator_version": GENERATOR_VERSION,
            "key": dataset_key(objs, params),
            "seed": int(params.seed),
            "params": params_to_dict(params),
            "objects": [{"name": o.name, "class_id": o.class_id, "category": o.category,
                         "mesh_sha256": o.mesh.content_hash()} for o in objs],
            "occlusion_levels": {"1": f"none: every object visible_fraction >= {params.occlusion.none_min}",
                                 "2": f"low: min visible_fraction in [{params.occlusion.low_min}, "
                                      f"{params.occlusion.none_min})",
                                 "3": f"high: min visible_fraction in [{params.occlusion.floor}, "
                                      f"{params.occlusion.low_min})"},
            "duplicate_names": {o.name: o.class_name for p in plans for o in p.objects if o.name != o.class_name},
        },
        "videos": {int(p.video): p.to_dict(params.frames_per_video) for p in plans},
    }


def _check_root(root: Path, meta: dict[str, Any], overwrite: bool) -> None:
    ds = root / DATASET_YAML
    if ds.is_file() and not overwrite:
        try:
            old = yaml.safe_load(ds.read_text())
        except yaml.YAMLError as e:
            raise ConfigError(f"{ds}: unreadable ({e}); delete it or pass overwrite=true") from None
        old_gen = old.get("generator") if isinstance(old, dict) else None
        old_key = old_gen.get("key") if isinstance(old_gen, dict) else None
        if old_key != meta["generator"]["key"]:
            raise ConfigError(
                f"{ds}: this folder holds scenes generated with other parameters or objects (key {old_key!r}, now "
                f"{meta['generator']['key']!r}); choose another scenes_root or set overwrite=true to regenerate")


@dataclass
class _Context:
    """Per-process state of a generation run (objects, plans, backgrounds built once per environment)."""

    params: SceneParams
    root: Path
    plans: list[VideoPlan]
    nthreads: int
    fresh: bool
    backgrounds: dict[str, list] = field(default_factory=dict)

    def frame(self, plan_idx: int, i: int) -> tuple[str, int, SceneFrame | None]:
        """Render and write frame ``i`` of plan ``plan_idx``: ("rendered" | "skipped" | "failed", attempts, frame)."""
        plan = self.plans[plan_idx]
        fid = frame_id(i)
        images = images_dir(self.root, plan.video)
        if not self.fresh and frame_complete(images, fid):
            return "skipped", 0, None
        env = self.params.environment(plan.environment)
        if plan.environment not in self.backgrounds:
            self.backgrounds[plan.environment] = background_meshes(env)
        rng = np.random.default_rng([int(self.params.seed), plan.video, 1, i])
        try:
            fr = generate_frame(plan.objects, env, plan.light_params, plan.level, self.params, rng,
                                self.backgrounds[plan.environment], nthreads=self.nthreads)
        except OcclusionTargetMissed:
            return "failed", self.params.placement.max_attempts, None
        write_uwis_frame(images, fid, fr.rgb, depth_to_millimetres(fr.depth), fr.labels,
                         fr.poses_yaml(self.params.occlusion))
        return "rendered", fr.attempts, fr


_POOL_CONTEXT: dict[str, _Context] = {}  # filled only inside scene-pool worker processes (one context each)


def _pool_init(objects: list[ObjectSpec], params: SceneParams, root: str, nthreads: int, fresh: bool) -> None:
    objs = prepare_objects(objects, params.placement)
    _POOL_CONTEXT["ctx"] = _Context(params, Path(root), plan_videos(objs, params), nthreads, fresh)


def _pool_frame(plan_idx: int, i: int) -> tuple[int, int, str, int]:
    status, attempts, _ = _POOL_CONTEXT["ctx"].frame(plan_idx, i)
    return plan_idx, i, status, attempts


def generate_scenes(objects: Sequence[ObjectSpec], root: str | Path, params: SceneParams = SceneParams(),
                    progress: bool = True, overwrite: bool = False, workers: int = 1, nthreads: int | None = None,
                    on_frame: Callable[[int, str, SceneFrame], None] | None = None) -> ScenesSummary:
    """Generate (or resume) a cluttered-scene dataset in the UW-IS layout under ``root``.

    ``objects`` : the object set (class id = position). Writes ``<root>/dataset.yaml`` first, then every missing
    frame ``<root>/<video>/images/<fid>_{rgb.png,depth.png,labels.png,poses.yaml}``. A ``root`` holding a dataset
    made with other parameters / objects raises ConfigError unless ``overwrite`` (which replaces ``dataset.yaml``
    and re-renders every frame). Frames whose occlusion target is missed are reported in ``failed``
    (``"<video>/<fid>"``) and not written. ``workers`` > 1 renders frames in a process pool (the output is the
    same, every frame has its own seed); ``nthreads`` = Open3D threads per process (default: all cores in-process,
    1 per pool worker). ``on_frame(video, fid, frame)`` is called after each frame written in-process.
    """
    t0 = time.perf_counter()
    root = Path(root)
    if workers < 0:
        raise ConfigError("generate_scenes: workers must be >= 0")
    objects = list(objects)
    objs = prepare_objects(objects, params.placement)
    plans = plan_videos(objs, params)
    meta = _dataset_yaml(objs, plans, params)
    _check_root(root, meta, overwrite)
    root.mkdir(parents=True, exist_ok=True)
    # Unchanged content is not rewritten: its mtime enters the input manifest of the descriptor cache.
    atomic_write_text(root / DATASET_YAML, yaml.safe_dump(meta, sort_keys=False, width=200), unchanged_ok=True)

    todo = [(k, i) for k in range(len(plans)) for i in range(params.frames_per_video)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="scenes", unit="frame")
    counts = {"rendered": 0, "skipped": 0, "failed": 0}
    attempts = 0
    failed: list[str] = []

    def record(k: int, i: int, status: str, n_att: int) -> None:
        nonlocal attempts
        counts[status] += 1
        attempts += n_att if status == "rendered" else 0
        if status == "failed":
            failed.append(f"{plans[k].video}/{frame_id(i)}")
        if bar is not None:
            bar.update(1)
            bar.set_postfix(video=plans[k].video, failed=len(failed))

    try:
        if workers <= 1:
            ctx = _Context(params, root, plans, 0 if nthreads is None else int(nthreads), overwrite)
            for k, i in todo:
                status, n_att, fr = ctx.frame(k, i)
                record(k, i, status, n_att)
                if fr is not None and on_frame is not None:
                    on_frame(plans[k].video, frame_id(i), fr)
        else:
            from concurrent.futures import ProcessPoolExecutor
            from multiprocessing import get_context

            nt = 1 if nthreads is None else int(nthreads)
            with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_pool_init,
                                     initargs=(objects, params, str(root), nt, overwrite)) as pool:
                futures = [pool.submit(_pool_frame, k, i) for k, i in todo]
                for f in futures:
                    record(*f.result())
    finally:
        if bar is not None:
            bar.close()
    failed.sort()
    return ScenesSummary(root, len(plans), len(todo), counts["rendered"], counts["skipped"], tuple(failed),
                         time.perf_counter() - t0, attempts)
