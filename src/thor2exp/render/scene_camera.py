"""The scene camera and what it sees: UW-IS intrinsics at any image scale, camera poses looking down at the table,
and the visible / unoccluded pixel counts of placed objects (the occlusion measure of docs/scenes.md).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from ..camera import Intrinsics
from .arrangement import PlacedObject
from .raycast import Camera, Renderer, look_at
from .scene_params import CameraParams

__all__ = ["scene_intrinsics", "sample_camera", "camera_at_scale", "measure_visibility", "visible_fractions"]


def scene_intrinsics(scale: float = 1.0) -> Intrinsics:
    """UW-IS intrinsics (1280 x 720, spec §6.1) scaled by ``scale`` (:meth:`Intrinsics.scaled`)."""
    return Intrinsics.uwis().scaled(scale)


def sample_camera(p: CameraParams, K: Intrinsics, rng: np.random.Generator) -> tuple[Camera, dict[str, Any]]:
    """A camera looking down at the table (6 draws from ``rng``); returns it and its sampled parameters."""
    u = rng.uniform(size=6)
    lerp = lambda r, x: r[0] + (r[1] - r[0]) * x  # noqa: E731
    dist, el, az, roll = lerp(p.distance_m, u[0]), lerp(p.elevation_deg, u[1]), lerp(p.azimuth_deg, u[2]), \
        lerp(p.roll_deg, u[3])
    target = np.array([p.target_jitter_m * (2 * u[4] - 1), p.target_jitter_m * (2 * u[5] - 1), 0.0])
    a, e = math.radians(az), math.radians(el)
    # azimuth 0: the camera on the -y side looking towards +y (the wall)
    eye = target + dist * np.array([math.cos(e) * math.sin(a), -math.cos(e) * math.cos(a), math.sin(e)])
    m = look_at(eye, target, (0.0, 0.0, 1.0))
    r = math.radians(roll)
    rz = np.eye(4)
    rz[:2, :2] = [[math.cos(r), -math.sin(r)], [math.sin(r), math.cos(r)]]
    cam = Camera(K, rz @ m)
    info = {"distance_m": dist, "elevation_deg": el, "azimuth_deg": az, "roll_deg": roll,
            "target_m": target.tolist(), "position_m": cam.position.tolist()}
    return cam, info


def camera_at_scale(cam: Camera, s: float) -> Camera:
    """The same camera pose with the image resized by ``s`` (:meth:`Intrinsics.scaled`)."""
    return cam if s == 1.0 else Camera(cam.intrinsics.scaled(s), cam.world_to_camera)


def measure_visibility(placed: Sequence[PlacedObject], cam: Camera, instance: np.ndarray | None = None,
                       alone_cache: dict | None = None, nthreads: int = 0
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Visible and unoccluded pixel counts of each placed object from ``cam``.

    ``instance`` : the scene's (H, W) int32 instance map with object k (0-based) labelled k + 1; rendered from the
    objects alone (nothing else can occlude an object resting on the table) when not given.
    Returns (visible (k,) int64, alone (k,) int64, instance (H, W) int32): ``alone[k]`` = pixels of object k
    rendered by itself from the same camera; visible fraction = visible / alone. ``alone_cache`` (a dict owned by
    the caller, valid for one camera) keeps the alone counts of unmoved objects between calls.
    """
    if instance is None:
        scene = Renderer([(p.obj.mesh, p.pose, k + 1) for k, p in enumerate(placed)], nthreads=nthreads)
        instance = scene.render(cam).instance
    counts = np.bincount(instance.ravel().clip(0, len(placed) + 1), minlength=len(placed) + 2)
    visible = np.array([counts[k + 1] for k in range(len(placed))], dtype=np.int64)
    alone = np.empty(len(placed), dtype=np.int64)
    for k, p in enumerate(placed):
        if alone_cache is not None and p in alone_cache:
            alone[k] = alone_cache[p]
            continue
        hits = Renderer([(p.obj.mesh, p.pose, 1)], nthreads=nthreads).cast(cam)
        alone[k] = 0 if hits["window"] is None else int(np.isfinite(hits["t_hit"]).sum())
        if alone_cache is not None:
            alone_cache[p] = alone[k]
    return visible, alone, instance


def visible_fractions(visible: np.ndarray, alone: np.ndarray) -> np.ndarray:
    """Visible fraction per object, visible / alone (0 where the object has no pixel alone), (k,) float64."""
    return np.where(alone > 0, visible / np.maximum(alone, 1), 0.0)
