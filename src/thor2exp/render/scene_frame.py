"""One generated frame: search an arrangement that meets the frame's occlusion level, render it at full
resolution, record the measured visible fractions, and pass the depth through the sensor model (docs/scenes.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..errors import ConfigError, Thor2Error
from ..formats.uwis import OCCLUSION_NAMES
from .arrangement import PlacedObject, SceneObject, initial_layout, repair_layout
from .backdrop import background_meshes
from .raycast import Camera, Renderer
from .scene_camera import camera_at_scale, measure_visibility, sample_camera, scene_intrinsics, visible_fractions
from .scene_params import EnvironmentParams, OcclusionLevels, SceneParams, light_from_dict
from .sensor import apply_sensor

__all__ = ["OcclusionTargetMissed", "SceneFrame", "generate_frame"]


class OcclusionTargetMissed(Thor2Error):
    """No arrangement meeting the frame's occlusion level was found within the attempt budget."""


@dataclass(frozen=True, eq=False)
class SceneFrame:
    """One generated frame.

    rgb (H, W, 3) uint8; depth (H, W) float32 metres after the sensor model (0 = invalid); depth_ideal (H, W)
    float32 rendered depth; labels (H, W) uint8 (0 background, k = instance k); placed[k - 1] is instance k;
    visible / alone (k,) int64 pixel counts at full resolution; level 1 / 2 / 3; camera + its sampled
    parameters; light (the video's light dict); attempts = arrangements tried.
    """

    rgb: np.ndarray
    depth: np.ndarray
    depth_ideal: np.ndarray
    labels: np.ndarray
    placed: tuple[PlacedObject, ...]
    visible: np.ndarray
    alone: np.ndarray
    level: int
    camera: Camera
    camera_info: dict[str, Any]
    light: dict[str, float]
    attempts: int

    @property
    def visible_fraction(self) -> np.ndarray:
        return visible_fractions(self.visible, self.alone)

    def poses_yaml(self, levels: OcclusionLevels) -> dict[str, dict[str, Any]]:
        """The UW-IS ``poses.yaml`` mapping (object name -> {label, ...}) with the generator's extra keys."""
        out: dict[str, dict[str, Any]] = {}
        frac = self.visible_fraction
        w2c = self.camera.world_to_camera
        for k, p in enumerate(self.placed):
            c = w2c @ p.pose
            out[p.obj.name] = {
                "label": k + 1,
                "class": p.obj.class_name,
                "class_id": int(p.obj.class_id),
                "visible_fraction": round(float(frac[k]), 6),
                "visible_pixels": int(self.visible[k]),
                "full_pixels": int(self.alone[k]),
                "occlusion": levels.instance_level(float(frac[k])),
                "camera_from_object": [[round(float(x), 9) for x in row] for row in c],
                "world_from_object": [[round(float(x), 9) for x in row] for row in p.pose],
            }
        return out


def generate_frame(objs: Sequence[SceneObject], env: EnvironmentParams, light: dict[str, float], level: int,
                   params: SceneParams, rng: np.random.Generator, background=None, nthreads: int = 0) -> SceneFrame:
    """Generate one frame of ``objs`` at occlusion ``level`` (1 / 2 / 3) in ``env`` under ``light``.

    ``background`` : precomputed :func:`background_meshes` of ``env`` (built when None); ``nthreads`` : Open3D
    threads (0 = all cores). Raises
    :class:`OcclusionTargetMissed` when ``params.placement.max_attempts`` arrangements all miss the level.
    """
    if level not in (1, 2, 3):
        raise ConfigError(f"level must be 1, 2 or 3, got {level!r}")
    pp, lv = params.placement, params.occlusion
    K = scene_intrinsics(params.camera.image_scale)
    s_img = params.camera.image_scale
    margin = pp.frame_margin_px * s_img
    min_px = pp.min_object_px * s_img * s_img
    background = background_meshes(env) if background is None else background
    lt = light_from_dict(light)
    best_miss = None
    for attempt in range(1, pp.max_attempts + 1):
        cam, cam_info = sample_camera(params.camera, K, rng)
        order = [objs[i] for i in rng.permutation(len(objs))]
        placed = initial_layout(order, level, cam, pp, margin, rng)
        if placed is None:
            continue
        placed.sort(key=lambda p: objs.index(p.obj))  # instance k = k-th object of the video, every frame
        small = camera_at_scale(cam, pp.search_scale)
        got = None
        cache: dict = {}
        for move in range(pp.max_moves + 1):
            vis, alone, _ = measure_visibility(placed, small, alone_cache=cache, nthreads=nthreads)
            frac = visible_fractions(vis, alone)
            got = lv.level(float(frac.min())) if alone.min() >= min_px * pp.search_scale ** 2 else None
            if got == level or move == pp.max_moves:
                break
            nxt = repair_layout(placed, frac, level, got, cam, pp, margin, rng)
            if nxt is None:
                break
            placed = nxt
        if got != level:
            best_miss = got
            continue
        # full resolution: the rendered frame itself gives the recorded fractions
        scene = Renderer(list(background) + [(p.obj.mesh, p.pose, k + 1) for k, p in enumerate(placed)],
                         nthreads=nthreads)
        res = scene.render(cam, lt)
        inst = np.where(res.instance <= len(placed), res.instance, 0)
        vis, alone, _ = measure_visibility(placed, cam, instance=inst, nthreads=nthreads)
        frac = visible_fractions(vis, alone)
        if alone.min() < min_px or lv.level(float(frac.min())) != level:
            best_miss = lv.level(float(frac.min()))
            continue
        sensor_seed = int(rng.integers(2**63 - 1))
        depth = apply_sensor(res.depth, params.sensor, sensor_seed).depth
        rgb = res.rgb
        if params.rgb_noise_std > 0:
            noise = rng.standard_normal(rgb.shape) * params.rgb_noise_std
            rgb = np.clip(np.rint(rgb.astype(np.float64) + noise), 0, 255).astype(np.uint8)
        return SceneFrame(rgb, depth, res.depth, inst.astype(np.uint8), tuple(placed), vis, alone, level, cam,
                          cam_info, dict(light), attempt)
    raise OcclusionTargetMissed(
        f"no arrangement of {[o.name for o in objs]} reached occlusion level {level} ({OCCLUSION_NAMES[level]}) in "
        f"{pp.max_attempts} attempts (last result: {best_miss}); raise scenes.placement.max_attempts, widen "
        f"scenes.occlusion thresholds or use fewer / smaller objects")
