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

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np
import yaml

from ..camera import Intrinsics
from ..config import params_to_dict
from ..errors import ConfigError, Thor2Error
from ..hashing import stable_hash
from ..data.uwis import CATEGORIES, ENVIRONMENTS, OCCLUSION_NAMES, UWIS_VIDEO_CELLS
from ..runinfo import atomic_write_text, write_temp_beside
from .mesh import ObjectSpec, TexturedMesh, transform_points
from .raycast import Camera, Light, Renderer, colour_temperature_rgb, look_at
from .sensor import SensorParams, apply_sensor, depth_to_millimetres

__all__ = [
    "UWIS_SCENE_VIDEOS",
    "LEVEL_NAMES",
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
    "DATASET_FORMAT",
]

DATASET_FORMAT = "thor2exp.scenes"
DATASET_VERSION = 1
#: Bumped whenever the generator's output for the same parameters changes (enters the dataset key).
GENERATOR_VERSION = 1

#: Occlusion level (UW-IS "separation" level) -> the paper's name, and the spec §7 video-id table: the reader's
#: own definitions, so generated scenes decode exactly like real UW-IS data.
LEVEL_NAMES = OCCLUSION_NAMES
_LEVEL_IDS = {v: k for k, v in LEVEL_NAMES.items()}
_ENVIRONMENTS = ENVIRONMENTS
_CATEGORIES = CATEGORIES
UWIS_SCENE_VIDEOS = UWIS_VIDEO_CELLS

# Instance ids of the static background meshes in the renderer (objects use 1..k; labels.png maps these to 0).
_TABLE_ID, _WALL_ID, _FLOOR_ID = 1001, 1002, 1003


class OcclusionTargetMissed(Thor2Error):
    """No arrangement meeting the frame's occlusion level was found within the attempt budget."""


def uwis_video_id(environment: str, light: int, level: int, category: str, index: int = 0) -> int:
    """The UW-IS video id (spec §7) of a condition; ``index`` 0 / 1 picks the first / second video of the cell."""
    if environment not in _ENVIRONMENTS:
        raise ConfigError(f"environment {environment!r} is not one of {list(_ENVIRONMENTS)}")
    if (light, level) not in UWIS_SCENE_VIDEOS:
        raise ConfigError(f"light {light!r} / level {level!r}: lights are 1, 2 and levels 1, 2, 3 (spec §7)")
    if category not in _CATEGORIES:
        raise ConfigError(f"category {category!r} is not one of {list(_CATEGORIES)}")
    if index not in (0, 1):
        raise ConfigError(f"video index {index!r} must be 0 or 1 (UW-IS has two videos per condition)")
    ids = UWIS_SCENE_VIDEOS[(light, level)][category]
    return ids[(0 if environment == "warehouse" else 2) + index]


# ======================================================================================================================
# Parameters


@dataclass(frozen=True)
class OcclusionLevels:
    """Visible-fraction thresholds of the occlusion levels (min over the frame's objects).

    Level 1 (none): min >= ``none_min``; level 2 (low): ``low_min`` <= min < ``none_min``; level 3 (high):
    ``floor`` <= min < ``low_min``. Frames with an object below ``floor`` are never written.
    """

    none_min: float = 0.95
    low_min: float = 0.6
    floor: float = 0.15

    def __post_init__(self) -> None:
        if not 0.0 <= self.floor < self.low_min < self.none_min <= 1.0:
            raise ConfigError("scenes.occlusion: need 0 <= floor < low_min < none_min <= 1 "
                              f"(got floor={self.floor}, low_min={self.low_min}, none_min={self.none_min})")

    def level(self, min_visible: float) -> int | None:
        """Level 1 / 2 / 3 of a frame whose least visible object shows ``min_visible``; None below ``floor``."""
        if min_visible < self.floor:
            return None
        if min_visible >= self.none_min:
            return 1
        if min_visible >= self.low_min:
            return 2
        return 3

    def instance_level(self, visible: float) -> str:
        """Per-instance class by the same thresholds: ``none`` / ``low`` / ``high``."""
        if visible >= self.none_min:
            return "none"
        if visible >= self.low_min:
            return "low"
        return "high"


_TEXTURE_KINDS = ("noise", "wood", "blocks", "stripes")


@dataclass(frozen=True)
class TextureParams:
    """A procedural, tileable surface texture.

    kind : ``noise`` (concrete, plaster, carpet, laminate), ``wood`` (grain along u), ``blocks`` (brick / cinder-block
        courses, ``colour2`` = mortar), ``stripes`` (corrugated sheet).
    colour, colour2 : sRGB 0..255. tile_m : metres covered by one texture repeat. feature_m : grain / block /
        stripe size in metres. contrast : amplitude of the noise (0..1). resolution : texture pixels per side.
    """

    kind: str = "noise"
    colour: tuple[int, int, int] = (128, 128, 128)
    colour2: tuple[int, int, int] = (96, 96, 96)
    tile_m: float = 1.0
    feature_m: float = 0.05
    contrast: float = 0.15
    resolution: int = 512
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in _TEXTURE_KINDS:
            raise ConfigError(f"texture kind {self.kind!r} is not one of {list(_TEXTURE_KINDS)}")
        for c in (self.colour, self.colour2):
            if len(c) != 3 or min(c) < 0 or max(c) > 255:
                raise ConfigError(f"texture colours must be 3 values in 0..255, got {c!r}")
        if not (self.tile_m > 0 and self.feature_m > 0 and 16 <= self.resolution <= 4096):
            raise ConfigError("texture: need tile_m > 0, feature_m > 0 and 16 <= resolution <= 4096")
        if not 0 <= self.contrast <= 1:
            raise ConfigError(f"texture contrast must be in [0, 1], got {self.contrast}")


@dataclass(frozen=True)
class LightParams:
    """One lighting condition: a directional Lambertian light plus ambient.

    azimuth_deg / elevation_deg : direction *towards* the light in the world frame (azimuth 0 = +x, 90 = +y = the
    wall side; elevation 90 = straight above). colour_temperature_k : blackbody colour of the light (1667-25000 K).
    The ``*_jitter`` values perturb each video's light uniformly within +-jitter (seeded, recorded per video).
    """

    azimuth_deg: float = 0.0
    elevation_deg: float = 60.0
    intensity: float = 0.8
    ambient: float = 0.3
    colour_temperature_k: float = 5000.0
    direction_jitter_deg: float = 10.0
    intensity_jitter: float = 0.1
    temperature_jitter_k: float = 300.0

    def __post_init__(self) -> None:
        if not 0 < self.elevation_deg <= 90:
            raise ConfigError(f"light elevation_deg must be in (0, 90], got {self.elevation_deg}")
        if self.intensity < 0 or self.ambient < 0:
            raise ConfigError("light intensity and ambient must be >= 0")
        if not 1667 + self.temperature_jitter_k <= self.colour_temperature_k <= 25000 - self.temperature_jitter_k:
            raise ConfigError("light colour_temperature_k +- temperature_jitter_k must stay in [1667, 25000] K")

    def jittered(self, rng: np.random.Generator) -> dict[str, float]:
        """One video's realisation (plain floats, 4 draws from ``rng``)."""
        u = rng.uniform(-1.0, 1.0, size=4)
        return {
            "azimuth_deg": float(self.azimuth_deg + self.direction_jitter_deg * u[0]),
            "elevation_deg": float(np.clip(self.elevation_deg + self.direction_jitter_deg * u[1], 5.0, 90.0)),
            "intensity": float(max(self.intensity * (1.0 + self.intensity_jitter * u[2]), 0.0)),
            "ambient": float(self.ambient),
            "colour_temperature_k": float(self.colour_temperature_k + self.temperature_jitter_k * u[3]),
        }


def light_from_dict(d: dict[str, float]) -> Light:
    """A :class:`Light` (world frame) from a :meth:`LightParams.jittered` dict."""
    az, el = math.radians(d["azimuth_deg"]), math.radians(d["elevation_deg"])
    towards = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return Light(direction=tuple(-towards), intensity=d["intensity"], ambient=d["ambient"],
                 colour=colour_temperature_rgb(d["colour_temperature_k"]), frame="world")


@dataclass(frozen=True)
class EnvironmentParams:
    """An environment: table, wall and floor textures and its two lighting conditions (UW-IS light 1 and 2).

    table_size_m : (x, y) of the table top (z = 0), centred at the origin. wall_y_m : the back wall is the plane
    y = wall_y_m (the camera stands on the -y side). floor_z_m : floor height (the table top is at 0).
    """

    table: TextureParams = TextureParams()
    wall: TextureParams = TextureParams()
    floor: TextureParams = TextureParams()
    light1: LightParams = LightParams()
    light2: LightParams = LightParams()
    table_size_m: tuple[float, float] = (1.8, 1.2)
    wall_y_m: float = 1.4
    floor_z_m: float = -0.75

    def __post_init__(self) -> None:
        if min(self.table_size_m) <= 0:
            raise ConfigError(f"environment table_size_m must be positive, got {self.table_size_m}")
        if self.wall_y_m <= self.table_size_m[1] / 2:
            raise ConfigError("environment wall_y_m must lie behind the table (> table_size_m[1] / 2)")
        if self.floor_z_m >= 0:
            raise ConfigError("environment floor_z_m must be below the table top (< 0)")

    def light(self, k: int) -> LightParams:
        if k not in (1, 2):
            raise ConfigError(f"light {k!r}: UW-IS lights are 1 and 2")
        return self.light1 if k == 1 else self.light2


def _warehouse() -> EnvironmentParams:
    return EnvironmentParams(
        table=TextureParams("noise", (150, 152, 150), (118, 120, 120), 1.0, 0.03, 0.12, 512, 11),
        wall=TextureParams("blocks", (172, 170, 162), (118, 116, 110), 1.6, 0.2, 0.1, 512, 12),
        floor=TextureParams("noise", (112, 110, 104), (84, 82, 78), 2.0, 0.12, 0.2, 512, 13),
        light1=LightParams(-60.0, 75.0, 0.7, 0.35, 5200.0, 10.0, 0.1, 300.0),  # overhead fluorescent
        light2=LightParams(200.0, 35.0, 0.9, 0.2, 4000.0, 10.0, 0.1, 300.0),   # low work lamp from the side
    )


def _lounge() -> EnvironmentParams:
    return EnvironmentParams(
        table=TextureParams("wood", (156, 104, 62), (112, 70, 40), 1.2, 0.012, 0.15, 512, 21),
        wall=TextureParams("noise", (214, 200, 172), (196, 180, 150), 1.5, 0.08, 0.08, 512, 22),
        floor=TextureParams("noise", (96, 72, 84), (70, 52, 62), 1.0, 0.006, 0.3, 512, 23),
        light1=LightParams(-140.0, 45.0, 0.8, 0.3, 2900.0, 10.0, 0.1, 300.0),  # warm lamp, front left
        light2=LightParams(-30.0, 25.0, 1.0, 0.25, 6500.0, 10.0, 0.1, 300.0),  # daylight, window front right
    )


@dataclass(frozen=True)
class CameraParams:
    """Camera poses: a RealSense on a robot looking down at the table.

    distance_m : distance from the camera centre to the look-at point on the table. elevation_deg : angle of the
    optical axis below the horizontal. azimuth_deg : where around the table the camera stands (0 = on the -y side
    looking at the wall, +y). roll_deg : rotation about the optical axis. target_jitter_m : look-at point offset on
    the table. image_scale : the image is (1280 x 720) * scale with the UW-IS intrinsics scaled accordingly (tests use
    0.25 -> 320 x 180). Each range (lo, hi) is sampled uniformly.
    """

    distance_m: tuple[float, float] = (0.8, 1.4)
    elevation_deg: tuple[float, float] = (35.0, 65.0)
    azimuth_deg: tuple[float, float] = (-35.0, 35.0)
    roll_deg: tuple[float, float] = (-3.0, 3.0)
    target_jitter_m: float = 0.05
    image_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("distance_m", "elevation_deg", "azimuth_deg", "roll_deg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"scenes.camera.{name}: range ({lo}, {hi}) has lo > hi")
        if self.distance_m[0] <= 0.1:
            raise ConfigError("scenes.camera.distance_m must be > 0.1 m")
        if not (5 <= self.elevation_deg[0] and self.elevation_deg[1] <= 89):
            raise ConfigError("scenes.camera.elevation_deg must lie in [5, 89]")
        if not 0.05 <= self.image_scale <= 2.0:
            raise ConfigError(f"scenes.camera.image_scale must be in [0.05, 2], got {self.image_scale}")


@dataclass(frozen=True)
class PlacementParams:
    """Object selection and placement.

    n_objects : (min, max) objects per video (all frames of a video show the same objects). duplicates : when the
    category has fewer objects than drawn, repeat some (suffixed ``_2``, ``_3``, ...; base class recorded); if
    False the count is capped at the category size. region_m : half extents (lateral, along the view) of the
    placement area around the look-at point. min_gap_m : minimum gap between object footprints (no
    interpenetration). upright_prob : probability of an object's natural (modelled) resting pose when other stable
    poses exist. contact_tol_m : height band of the support polygon used for the stability test.
    frame_margin_px : every object lies this far inside the image (full-resolution pixels). min_object_px : least
    pixel area of an object rendered alone (full resolution). search_scale : resolution factor of the occlusion
    search (the recorded fractions are always measured at full resolution). max_attempts / max_moves :
    arrangements tried per frame / single-object repair moves per arrangement.
    """

    n_objects: tuple[int, int] = (3, 8)
    duplicates: bool = True
    region_m: tuple[float, float] = (0.32, 0.22)
    min_gap_m: float = 0.005
    upright_prob: float = 0.7
    contact_tol_m: float = 0.003
    frame_margin_px: int = 12
    min_object_px: int = 600
    search_scale: float = 0.5
    max_attempts: int = 40
    max_moves: int = 6

    def __post_init__(self) -> None:
        lo, hi = self.n_objects
        if not 1 <= lo <= hi <= 20:
            raise ConfigError(f"scenes.placement.n_objects must satisfy 1 <= min <= max <= 20, got {self.n_objects}")
        if min(self.region_m) <= 0 or self.min_gap_m < 0 or self.contact_tol_m <= 0:
            raise ConfigError("scenes.placement: region_m > 0, min_gap_m >= 0 and contact_tol_m > 0 are required")
        if not 0 <= self.upright_prob <= 1:
            raise ConfigError("scenes.placement.upright_prob must be a probability")
        if not 0.05 <= self.search_scale <= 1:
            raise ConfigError("scenes.placement.search_scale must be in [0.05, 1]")
        if self.max_attempts < 1 or self.max_moves < 0 or self.frame_margin_px < 0 or self.min_object_px < 1:
            raise ConfigError("scenes.placement: max_attempts >= 1, max_moves >= 0, frame_margin_px >= 0, "
                              "min_object_px >= 1")


@dataclass(frozen=True)
class SceneParams:
    """Everything that determines a generated scene dataset (the dataset key hashes it with the objects).

    Which videos: every combination of ``environments`` x ``lights`` x ``levels`` x ``categories`` and the first
    ``videos_per_condition`` (1 or 2) ids of each spec §7 cell, ``frames_per_video`` frames each.
    ``rgb_noise_std`` : Gaussian colour noise (8-bit units) of the colour sensor.
    """

    seed: int = 0
    environments: tuple[str, ...] = _ENVIRONMENTS
    lights: tuple[int, ...] = (1, 2)
    levels: tuple[int, ...] = (1, 2, 3)
    categories: tuple[str, ...] = _CATEGORIES
    videos_per_condition: int = 2
    frames_per_video: int = 4
    rgb_noise_std: float = 1.5
    occlusion: OcclusionLevels = OcclusionLevels()
    camera: CameraParams = CameraParams()
    placement: PlacementParams = PlacementParams()
    sensor: SensorParams = SensorParams()
    warehouse: EnvironmentParams = field(default_factory=_warehouse)
    lounge: EnvironmentParams = field(default_factory=_lounge)

    def __post_init__(self) -> None:
        for name, allowed in (("environments", _ENVIRONMENTS), ("lights", (1, 2)), ("levels", (1, 2, 3)),
                              ("categories", _CATEGORIES)):
            vals = tuple(getattr(self, name))
            if name == "levels":
                vals = tuple(_LEVEL_IDS.get(v, v) if isinstance(v, str) else v for v in vals)
            bad = [v for v in vals if v not in allowed]
            if bad or not vals or len(set(vals)) != len(vals):
                raise ConfigError(f"scenes.{name}: {list(vals)} must be distinct values among {list(allowed)}")
            object.__setattr__(self, name, vals)
        if self.videos_per_condition not in (1, 2):
            raise ConfigError("scenes.videos_per_condition must be 1 or 2 (UW-IS has two videos per condition)")
        if not 1 <= self.frames_per_video <= 9999:
            raise ConfigError("scenes.frames_per_video must be in 1..9999")
        if self.rgb_noise_std < 0:
            raise ConfigError("scenes.rgb_noise_std must be >= 0")

    def environment(self, name: str) -> EnvironmentParams:
        if name not in _ENVIRONMENTS:
            raise ConfigError(f"environment {name!r} is not one of {list(_ENVIRONMENTS)}")
        return self.warehouse if name == "warehouse" else self.lounge


# ======================================================================================================================
# Textures and the static background


def _periodic_noise(n: int, feature_px: float, rng: np.random.Generator, aspect: float = 1.0) -> np.ndarray:
    """Tileable smooth noise (n, n) float64, zero mean, unit std: white noise low-passed in the Fourier domain."""
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n)
    fy, fx = np.meshgrid(f, f, indexing="ij")
    sigma = max(feature_px, 0.5)
    # Gaussian blur with std sigma (pixels) along x and sigma * aspect along y, periodic by construction
    g = np.exp(-2.0 * (math.pi ** 2) * ((fx * sigma) ** 2 + (fy * sigma * aspect) ** 2))
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * g))
    s = out.std()
    return (out - out.mean()) / (s if s > 0 else 1.0)


def make_texture(p: TextureParams) -> np.ndarray:
    """(resolution, resolution, 3) uint8 sRGB texture, tileable, deterministic from ``p`` (incl. its seed)."""
    n = int(p.resolution)
    rng = np.random.default_rng([int(p.seed), 7])
    px_per_m = n / p.tile_m
    feat = p.feature_m * px_per_m
    c1 = np.asarray(p.colour, np.float64)
    c2 = np.asarray(p.colour2, np.float64)
    yy, xx = np.meshgrid(np.arange(n) / n, np.arange(n) / n, indexing="ij")
    if p.kind == "noise":
        coarse = _periodic_noise(n, feat * 4, rng)
        fine = _periodic_noise(n, feat, rng)
        t = np.clip(0.5 + 0.15 * coarse, 0, 1)[..., None]
        img = c1 * (1 - t) + c2 * t
        img = img * (1.0 + p.contrast * 0.5 * fine[..., None])
    elif p.kind == "wood":
        # grain runs along u: rings in v distorted by stretched noise; an integer number of rings per tile
        warp = _periodic_noise(n, feat * 3, rng, aspect=0.15)
        rings = max(1, round(1.0 / max(p.feature_m / p.tile_m * 4, 1e-3)))
        phase = 2 * math.pi * (rings * yy + 0.08 * warp)
        t = (0.5 + 0.5 * np.sin(phase)) ** 3
        img = c1 * (1 - t[..., None]) + c2 * t[..., None]
        fine = _periodic_noise(n, max(feat * 0.3, 0.5), rng, aspect=0.1)
        img = img * (1.0 + p.contrast * 0.4 * fine[..., None])
    elif p.kind == "blocks":
        rows = max(1, round(p.tile_m / p.feature_m))  # course height = feature_m
        cols = max(1, rows // 2)  # blocks twice as long as high
        v = yy * rows
        course = np.floor(v)
        u = xx * cols + 0.5 * (course % 2)
        fu, fv = u - np.floor(u), v - course
        mortar_u = 0.03 * 2
        mortar_v = 0.03 * 2 * 0.5 * 2
        mortar = (fu < mortar_u / 2) | (fu > 1 - mortar_u / 2) | (fv < mortar_v / 2) | (fv > 1 - mortar_v / 2)
        block_shade = rng.uniform(-1, 1, size=(rows, 2 * cols + 2))
        shade = block_shade[course.astype(int) % rows, np.floor(u).astype(int) % (2 * cols + 2)]
        img = c1[None, None, :] * (1.0 + p.contrast * 0.5 * shade[..., None]) * np.ones((n, n, 1))
        img[mortar] = c2
        fine = _periodic_noise(n, 1.0, rng)
        img = img * (1.0 + p.contrast * 0.3 * fine[..., None])
    else:  # stripes
        k = max(1, round(p.tile_m / p.feature_m))
        t = 0.5 + 0.5 * np.sin(2 * math.pi * k * xx)
        img = c1 * (1 - t[..., None]) + c2 * t[..., None]
        fine = _periodic_noise(n, feat, rng)
        img = img * (1.0 + p.contrast * 0.3 * fine[..., None])
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _quad(corners: np.ndarray, uv: np.ndarray, texture: np.ndarray, name: str) -> TexturedMesh:
    """Two-triangle textured rectangle; ``corners`` (4, 3) counter-clockwise seen from the front, ``uv`` (4, 2)."""
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    return TexturedMesh(np.asarray(corners, np.float64), tri, np.asarray(uv, np.float32)[tri], texture, name)


def background_meshes(env: EnvironmentParams) -> list[tuple[TexturedMesh, np.ndarray, int]]:
    """Table top, back wall and floor of an environment as renderer entries ``(mesh, pose, instance id)``."""
    sx, sy = env.table_size_m[0] / 2, env.table_size_m[1] / 2
    t_tab, t_wall, t_floor = (make_texture(p) for p in (env.table, env.wall, env.floor))
    table = _quad(np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]]),
                  np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / env.table.tile_m, t_tab, "table")
    W, Hw, yw, zf = 8.0, 3.5, env.wall_y_m, env.floor_z_m
    wall = _quad(np.array([[-W / 2, yw, zf], [W / 2, yw, zf], [W / 2, yw, zf + Hw], [-W / 2, yw, zf + Hw]]),
                 np.array([[0, 0], [W, 0], [W, Hw], [0, Hw]]) / env.wall.tile_m, t_wall, "wall")
    F = 8.0
    floor = _quad(np.array([[-F / 2, -F / 2, zf], [F / 2, -F / 2, zf], [F / 2, yw, zf], [-F / 2, yw, zf]]),
                  np.array([[0, 0], [F, 0], [F, yw + F / 2], [0, yw + F / 2]]) / env.floor.tile_m, t_floor, "floor")
    eye = np.eye(4)
    return [(table, eye, _TABLE_ID), (wall, eye, _WALL_ID), (floor, eye, _FLOOR_ID)]


# ======================================================================================================================
# Objects, resting poses, footprints


def _rx(deg: float) -> np.ndarray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _ry(deg: float) -> np.ndarray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def _rz(rad: float) -> np.ndarray:
    c, s = math.cos(rad), math.sin(rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def _surface_centroid(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted centroid of the surface (a proxy for the centre of mass of a shell), (3,)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        return vertices.mean(axis=0)
    return ((a + b + c) / 3.0 * area[:, None]).sum(axis=0) / area.sum()


def _hull2d(points: np.ndarray) -> np.ndarray:
    """Convex hull (H, 2) float64 of 2-D points, counter-clockwise (OpenCV)."""
    h = cv2.convexHull(np.ascontiguousarray(points, dtype=np.float32), clockwise=False)
    return h.reshape(-1, 2).astype(np.float64)


def resting_rotations(mesh: TexturedMesh, upright_prob: float = 0.7,
                      contact_tol_m: float = 0.003) -> list[tuple[np.ndarray, float]]:
    """Statically stable resting orientations of a mesh on a horizontal table, with sampling weights.

    Candidates are the six axis-aligned "face down" rotations of the mesh frame (identity = the modelled, natural
    pose). A candidate is stable when the horizontal projection of the surface centroid lies strictly inside the
    support polygon (convex hull of the vertices within ``contact_tol_m`` of the lowest point). The identity gets
    weight ``upright_prob`` (if stable), the other stable ones share the rest; if nothing is stable the identity is
    returned alone. Approximate: no physics, mass assumed on the surface.
    """
    v = mesh.vertices
    cands = [np.eye(3), _rx(90), _rx(-90), _rx(180), _ry(90), _ry(-90)]
    centroid = _surface_centroid(v, mesh.triangles)
    stable = []
    for k, R in enumerate(cands):
        w = v @ R.T
        zmin = w[:, 2].min()
        contact = w[w[:, 2] <= zmin + contact_tol_m, :2]
        ok = False
        if len(contact) >= 3:
            hull = _hull2d(contact)
            c = (R @ centroid)[:2]
            if len(hull) >= 3 and cv2.contourArea(hull.astype(np.float32)) > 1e-8:
                ok = cv2.pointPolygonTest(hull.astype(np.float32).reshape(-1, 1, 2),
                                          (float(c[0]), float(c[1])), True) > 0.0005
        stable.append(ok)
    others = [k for k in range(1, 6) if stable[k]]
    if not stable[0] and not others:
        return [(np.eye(3), 1.0)]
    if not stable[0]:
        return [(cands[k], 1.0 / len(others)) for k in others]
    if not others:
        return [(np.eye(3), 1.0)]
    rest = (1.0 - upright_prob) / len(others)
    return [(np.eye(3), upright_prob)] + [(cands[k], rest) for k in others]


@dataclass(frozen=True, eq=False)
class SceneObject:
    """An object as the scene generator uses it.

    name : unique within its frames (the poses.yaml key; duplicates get ``_2``, ``_3``, ...).
    class_name / class_id : the object-set entry (class id = position in the object set).
    mesh : the object's mesh with the object set's scale / HPR applied (metres, Z up).
    rest : stable resting rotations with weights (:func:`resting_rotations`).
    """

    name: str
    class_name: str
    class_id: int
    category: str
    mesh: TexturedMesh
    rest: tuple[tuple[np.ndarray, float], ...]


def prepare_objects(specs: Sequence[ObjectSpec], placement: PlacementParams = PlacementParams()
                    ) -> list[SceneObject]:
    """Object-set entries -> :class:`SceneObject` (class id = position in ``specs``), resting poses precomputed."""
    out = []
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError(f"scenes: object names must be unique, got duplicates in {names}")
    for k, s in enumerate(specs):
        mesh = s.load().transformed(s.pose, name=s.name)
        rest = tuple(resting_rotations(mesh, placement.upright_prob, placement.contact_tol_m))
        out.append(SceneObject(s.name, s.name, k, s.category, mesh, rest))
    return out


def _named(obj: SceneObject, name: str) -> SceneObject:
    return SceneObject(name, obj.class_name, obj.class_id, obj.category, obj.mesh, obj.rest)


def polygons_overlap(a: np.ndarray, b: np.ndarray, gap: float = 0.0) -> bool:
    """Separating-axis test for convex polygons (N, 2) / (M, 2): True when they are closer than ``gap``."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        lens = np.linalg.norm(normals, axis=1)
        normals = normals[lens > 1e-12] / lens[lens > 1e-12, None]
        pa = a @ normals.T
        pb = b @ normals.T
        sep = np.maximum(pb.min(axis=0) - pa.max(axis=0), pa.min(axis=0) - pb.max(axis=0))
        if np.any(sep >= gap):
            return False
    return True


@dataclass(frozen=True, eq=False)
class PlacedObject:
    """An object in a scene: ``pose`` (4, 4) maps its mesh coordinates to world metres (table top z = 0)."""

    obj: SceneObject
    pose: np.ndarray
    footprint: np.ndarray  # (H, 2) convex hull of the posed mesh on the table, world xy


def _pose_object(obj: SceneObject, rest_idx: int, yaw: float, xy: np.ndarray) -> PlacedObject:
    R = _rz(yaw) @ obj.rest[rest_idx][0]
    w = obj.mesh.vertices @ R.T
    lo, hi = w.min(axis=0), w.max(axis=0)
    centre = 0.5 * (lo[:2] + hi[:2])
    t = np.array([xy[0] - centre[0], xy[1] - centre[1], -lo[2]])
    pose = np.eye(4)
    pose[:3, :3] = R
    pose[:3, 3] = t
    foot = _hull2d(w[:, :2] + t[:2])
    return PlacedObject(obj, pose, foot)


def _moved(p: PlacedObject, xy: np.ndarray) -> PlacedObject:
    centre = 0.5 * (p.footprint.min(axis=0) + p.footprint.max(axis=0))
    d = np.asarray(xy, np.float64) - centre
    pose = p.pose.copy()
    pose[:2, 3] += d
    return PlacedObject(p.obj, pose, p.footprint + d)


def _radius(p: PlacedObject) -> float:
    c = 0.5 * (p.footprint.min(axis=0) + p.footprint.max(axis=0))
    return float(np.linalg.norm(p.footprint - c, axis=1).max())


def _centre(p: PlacedObject) -> np.ndarray:
    return 0.5 * (p.footprint.min(axis=0) + p.footprint.max(axis=0))


# ======================================================================================================================
# Camera


def scene_intrinsics(scale: float = 1.0) -> Intrinsics:
    """UW-IS intrinsics (1280 x 720, spec §6.1) scaled by ``scale`` (pixel-centre convention preserved)."""
    K = Intrinsics.uwis()
    if scale == 1.0:
        return K
    w, h = int(round(K.width * scale)), int(round(K.height * scale))
    sx, sy = w / K.width, h / K.height
    return Intrinsics(K.fx * sx, K.fy * sy, (K.cx + 0.5) * sx - 0.5, (K.cy + 0.5) * sy - 0.5, w, h)


def _scaled(K: Intrinsics, s: float) -> Intrinsics:
    if s == 1.0:
        return K
    w, h = max(int(round(K.width * s)), 1), max(int(round(K.height * s)), 1)
    sx, sy = w / K.width, h / K.height
    return Intrinsics(K.fx * sx, K.fy * sy, (K.cx + 0.5) * sx - 0.5, (K.cy + 0.5) * sy - 0.5, w, h)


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


def _view_axes(cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(target on the table, forward (2,), right (2,)): the optical axis projected on the table plane."""
    c = cam.position
    fwd3 = cam.rotation[2]  # camera z axis in world coordinates
    t = -c[2] / fwd3[2] if fwd3[2] < -1e-9 else 1.0
    target = c + t * fwd3
    f = fwd3[:2] / max(np.linalg.norm(fwd3[:2]), 1e-9)
    right = np.array([f[1], -f[0]])
    return target[:2], f, right


def _in_frame(p: PlacedObject, cam: Camera, margin_px: float) -> bool:
    pc = transform_points(cam.world_to_camera @ p.pose, p.obj.mesh.vertices)
    if pc[:, 2].min() < 0.1:
        return False
    K = cam.intrinsics
    u = K.fx * pc[:, 0] / pc[:, 2] + K.cx
    v = K.fy * pc[:, 1] / pc[:, 2] + K.cy
    return bool(u.min() >= margin_px and v.min() >= margin_px and u.max() <= K.width - 1 - margin_px
                and v.max() <= K.height - 1 - margin_px)


# ======================================================================================================================
# Visibility


def _camera_at_scale(cam: Camera, s: float) -> Camera:
    return cam if s == 1.0 else Camera(_scaled(cam.intrinsics, s), cam.world_to_camera)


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


def _fractions(visible: np.ndarray, alone: np.ndarray) -> np.ndarray:
    return np.where(alone > 0, visible / np.maximum(alone, 1), 0.0)


# ======================================================================================================================
# Placement strategies


def _free(cand: PlacedObject, others: Sequence[PlacedObject], gap: float) -> bool:
    return not any(polygons_overlap(cand.footprint, o.footprint, gap) for o in others)


def _random_pose(obj: SceneObject, rng: np.random.Generator) -> tuple[int, float]:
    w = np.array([r[1] for r in obj.rest], dtype=np.float64)
    k = int(rng.choice(len(w), p=w / w.sum()))
    return k, float(rng.uniform(0.0, 2.0 * math.pi))


def _uniform_spot(p: PlacedObject, others: Sequence[PlacedObject], cam: Camera, pp: PlacementParams,
                  margin: float, rng: np.random.Generator, tries: int = 30) -> PlacedObject | None:
    target, f, right = _view_axes(cam)
    for _ in range(tries):
        a, b = rng.uniform(-1, 1, size=2)
        cand = _moved(p, target + a * pp.region_m[0] * right + b * pp.region_m[1] * f)
        if _free(cand, others, pp.min_gap_m) and _in_frame(cand, cam, margin):
            return cand
    return None


def _line_of_sight_spot(p: PlacedObject, anchor: PlacedObject, others: Sequence[PlacedObject], cam: Camera,
                        level: int, pp: PlacementParams, margin: float, rng: np.random.Generator
                        ) -> PlacedObject | None:
    """Put ``p`` behind or in front of ``anchor`` along the view direction (lateral offset by level)."""
    _, f, right = _view_axes(cam)
    ra, rp = _radius(anchor), _radius(p)
    s = 1.0 if rng.uniform() < 0.5 else -1.0  # behind (p occluded) or in front (p occludes)
    lateral = rng.uniform(-0.35, 0.35) if level == 3 else rng.choice([-1.0, 1.0]) * rng.uniform(0.45, 1.0)
    base = _centre(anchor) + lateral * (ra + rp) * right
    for step in range(24):
        d = (0.3 + 0.1 * step) * (ra + rp)
        cand = _moved(p, base + s * d * f)
        if _free(cand, others, pp.min_gap_m):
            return cand if _in_frame(cand, cam, margin) else None
    return None


def _initial_layout(objs: Sequence[SceneObject], level: int, cam: Camera, pp: PlacementParams, margin: float,
                    rng: np.random.Generator) -> list[PlacedObject] | None:
    placed: list[PlacedObject] = []
    target, _, _ = _view_axes(cam)
    for obj in objs:
        k, yaw = _random_pose(obj, rng)
        p = _pose_object(obj, k, yaw, target)
        cand = None
        if level > 1 and placed and rng.uniform() < 0.75:
            cand = _line_of_sight_spot(p, placed[int(rng.integers(len(placed)))], placed, cam, level, pp, margin, rng)
        if cand is None:
            cand = _uniform_spot(p, placed, cam, pp, margin, rng)
        if cand is None:
            return None
        placed.append(cand)
    return placed


def _repair(placed: list[PlacedObject], frac: np.ndarray, target: int, got: int | None, cam: Camera,
            pp: PlacementParams, margin: float, rng: np.random.Generator) -> list[PlacedObject] | None:
    """Move one object towards the target level: the most occluded one away, or one behind / in front of another."""
    out = list(placed)
    if got is None or got > target:  # too occluded
        k = int(np.argmin(frac))
        others = out[:k] + out[k + 1:]
        cand = _uniform_spot(out[k], others, cam, pp, margin, rng)
    else:  # not occluded enough
        k = int(rng.integers(len(out)))
        others = out[:k] + out[k + 1:]
        anchor = others[int(rng.integers(len(others)))] if others else None
        cand = None if anchor is None else _line_of_sight_spot(out[k], anchor, others, cam, target, pp, margin, rng)
    if cand is None:
        return None
    out[k] = cand
    return out


# ======================================================================================================================
# Frame generation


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
        return _fractions(self.visible, self.alone)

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
        placed = _initial_layout(order, level, cam, pp, margin, rng)
        if placed is None:
            continue
        placed.sort(key=lambda p: objs.index(p.obj))  # instance k = k-th object of the video, every frame
        small = _camera_at_scale(cam, pp.search_scale)
        got = None
        cache: dict = {}
        for move in range(pp.max_moves + 1):
            vis, alone, _ = measure_visibility(placed, small, alone_cache=cache, nthreads=nthreads)
            frac = _fractions(vis, alone)
            got = lv.level(float(frac.min())) if alone.min() >= min_px * pp.search_scale ** 2 else None
            if got == level or move == pp.max_moves:
                break
            nxt = _repair(placed, frac, level, got, cam, pp, margin, rng)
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
        frac = _fractions(vis, alone)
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
        f"no arrangement of {[o.name for o in objs]} reached occlusion level {level} ({LEVEL_NAMES[level]}) in "
        f"{pp.max_attempts} attempts (last result: {best_miss}); raise scenes.placement.max_attempts, widen "
        f"scenes.occlusion thresholds or use fewer / smaller objects")


# ======================================================================================================================
# UW-IS writer


def frame_id(index: int) -> str:
    """File-name frame id of frame ``index`` (UW-IS: the name up to the first ``_``)."""
    return f"{index:06d}"


_SUFFIXES = ("rgb.png", "depth.png", "labels.png", "poses.yaml")


def frame_complete(images_dir: Path, fid: str) -> bool:
    """True when all four files of frame ``fid`` exist (``poses.yaml`` is renamed into place last)."""
    return all((Path(images_dir) / f"{fid}_{s}").is_file() for s in _SUFFIXES)


def _encode_png(img: np.ndarray, path_hint: str) -> bytes:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise OSError(f"cannot encode {path_hint} as PNG")
    return buf.tobytes()


def write_uwis_frame(images_dir: Path, fid: str, rgb: np.ndarray, depth_mm: np.ndarray, labels: np.ndarray,
                     poses: dict[str, dict[str, Any]]) -> None:
    """Write one frame in the UW-IS layout, all or nothing.

    rgb (H, W, 3) uint8 RGB, depth_mm (H, W) uint16 millimetres (0 invalid), labels (H, W) uint8, poses: the
    ``poses.yaml`` mapping. The four files are first written as hidden temporary files, then renamed into place
    with ``poses.yaml`` last, so an interrupted write leaves no complete-looking frame.
    """
    images_dir = Path(images_dir)
    images_dir.mkdir(parents=True, exist_ok=True)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ConfigError(f"write_uwis_frame: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth_mm.dtype != np.uint16 or depth_mm.shape != rgb.shape[:2]:
        raise ConfigError(f"write_uwis_frame: depth must be (H, W) uint16 mm, got {depth_mm.shape} {depth_mm.dtype}")
    if labels.dtype != np.uint8 or labels.shape != rgb.shape[:2]:
        raise ConfigError(f"write_uwis_frame: labels must be (H, W) uint8, got {labels.shape} {labels.dtype}")
    payload = [
        ("rgb.png", _encode_png(np.ascontiguousarray(rgb[:, :, ::-1]), "rgb")),
        ("depth.png", _encode_png(depth_mm, "depth")),
        ("labels.png", _encode_png(labels, "labels")),
        ("poses.yaml", yaml.safe_dump(poses, sort_keys=False, default_flow_style=None, width=200).encode()),
    ]
    tmps: list[tuple[str, str]] = []
    try:
        for suffix, data in payload:
            final = images_dir / f"{fid}_{suffix}"
            tmps.append((str(write_temp_beside(final, data)), str(final)))
        for tmp, final in tmps:
            os.replace(tmp, final)
    finally:
        for tmp, _ in tmps:
            Path(tmp).unlink(missing_ok=True)


# ======================================================================================================================
# The dataset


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
            "occlusion": LEVEL_NAMES[self.level], "category": self.category, "index_in_condition": self.index,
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
        out.append(o if name == o.name else _named(o, name))
    return tuple(out)


def plan_videos(objs: Sequence[SceneObject], params: SceneParams) -> list[VideoPlan]:
    """Every video of the dataset in ascending id, deterministic from ``params.seed``."""
    plans = []
    names = {o.name for o in objs}
    for env in params.environments:
        for light in params.lights:
            for level in params.levels:
                for cat in params.categories:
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
        "format": DATASET_FORMAT,
        "version": DATASET_VERSION,
        "classes": [o.name for o in objs],
        "ignored_classes": [],
        "intrinsics": K.to_dict(),
        "depth_units_per_m": 1000,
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
    ds = root / "dataset.yaml"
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
        images = self.root / f"{plan.video}" / "images"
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
    atomic_write_text(root / "dataset.yaml", yaml.safe_dump(meta, sort_keys=False, width=200), unchanged_ok=True)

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
