"""Parameters of the cluttered-scene generator (:mod:`thor2exp.render.scenes`): occlusion thresholds, textures,
lights, environments, camera poses, object placement, and :class:`SceneParams`, which holds them all.

Frozen dataclasses; the Hydra group ``render/scenes*.yaml`` holds the same keys (docs/scenes.md). Invalid
values raise a ConfigError naming the key (``scenes.<group>.<key>``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from ..formats.uwis import CATEGORIES, ENVIRONMENTS, OCCLUSION_NAMES
from .raycast import Light, colour_temperature_rgb
from .sensor import SensorParams

__all__ = [
    "OcclusionLevels",
    "TextureParams",
    "LightParams",
    "EnvironmentParams",
    "CameraParams",
    "PlacementParams",
    "SceneParams",
    "light_from_dict",
]

_LEVEL_IDS = {v: k for k, v in OCCLUSION_NAMES.items()}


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
    ``categories="auto"``: the categories of the object set's objects (every object must then have one of the UW-IS
    categories, so that every object appears in some video; your own meshes: ``category:`` in the manifest).
    ``rgb_noise_std`` : Gaussian colour noise (8-bit units) of the colour sensor.
    """

    seed: int = 0
    environments: tuple[str, ...] = ENVIRONMENTS
    lights: tuple[int, ...] = (1, 2)
    levels: tuple[int, ...] = (1, 2, 3)
    categories: tuple[str, ...] | str = CATEGORIES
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
        for name, allowed in (("environments", ENVIRONMENTS), ("lights", (1, 2)), ("levels", (1, 2, 3)),
                              ("categories", CATEGORIES)):
            if name == "categories" and self.categories == "auto":
                continue
            vals = getattr(self, name)
            if isinstance(vals, str):
                raise ConfigError(f"scenes.{name}={vals!r}: a list of values among {list(allowed)}"
                                  + (" or auto (the object set's categories)" if name == "categories" else ""))
            vals = tuple(vals)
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
        if name not in ENVIRONMENTS:
            raise ConfigError(f"environment {name!r} is not one of {list(ENVIRONMENTS)}")
        return self.warehouse if name == "warehouse" else self.lounge
