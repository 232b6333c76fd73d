"""THOR's view sphere (thor-reference-spec.md §1.2-1.3): camera poses, intrinsics and the render parameters.

Camera for azimuth a and polar angle b (degrees): centre ``(R sin b sin a, -R sin b cos a, R cos b)`` with
Panda3D orientation HPR = (a, b - 90, 0), i.e. it looks exactly at the origin, image-up is the projection
of world +Z for 0 < b < 180, and at the poles image-up is the horizontal direction ``(-sin a, cos a, 0)``
(b = 0, looking down) or ``(sin a, -cos a, 0)`` (b = 180, looking up): the continuous limit of the same
formula, so no special case is needed and the image does not flip near the poles. The pose is returned in
the OpenCV frame (x right, y down, z forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError
from .mesh import hpr_matrix
from .raycast import Camera, Light

__all__ = ["LightingParams", "ViewSphereParams", "sphere_camera", "view_grid"]


@dataclass(frozen=True)
class LightingParams:
    """Lighting of the rendered views.

    mode : ``"unlit"`` (THOR: raw texture colour, no lights; spec §1.1) or ``"lambert"`` (a directional light).
    direction, intensity, colour, ambient, frame : see :class:`thor2exp.render.raycast.Light` (used when lambert).
    colour_temperature_k : if set (1667-25000), overrides ``colour`` with blackbody RGB gains.
    """

    mode: str = "unlit"
    direction: tuple[float, float, float] = (0.3, 0.5, 1.0)
    intensity: float = 0.8
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.3
    frame: str = "camera"
    colour_temperature_k: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("unlit", "lambert"):
            raise ConfigError(f"lighting.mode must be 'unlit' or 'lambert', got {self.mode!r}")
        self.to_light()  # validates the light fields

    def to_light(self) -> Light | None:
        """The :class:`Light` for ``mode == "lambert"``, ``None`` when unlit."""
        if self.mode == "unlit":
            # still validate the (unused) fields so that a typo fails early
            Light(self.direction, self.intensity, self.colour, self.ambient, self.frame)
            return None
        if self.colour_temperature_k is not None:
            return Light.from_colour_temperature(self.colour_temperature_k, direction=self.direction,
                                                 intensity=self.intensity, ambient=self.ambient, frame=self.frame)
        return Light(self.direction, self.intensity, self.colour, self.ambient, self.frame)

    def to_dict(self) -> dict:
        """The ``lighting`` block of ``library.json`` (only ``mode`` when unlit)."""
        if self.mode == "unlit":
            return {"mode": "unlit"}
        light = self.to_light()
        assert light is not None
        return {"mode": "lambert", "direction": list(light.direction), "intensity": light.intensity,
                "colour": list(light.colour), "ambient": light.ambient, "frame": light.frame}


@dataclass(frozen=True)
class ViewSphereParams:
    """Parameters of the synthetic view library (defaults = THOR, spec §1.2-1.3 / §3.1).

    Angles are integer degrees (they name the files). Ranges are inclusive: azimuth 0..355 and polar
    10..170 in 5° steps give 72 x 33 = 2376 views per object. ``depth_scale`` = uint16 units per metre in
    the depth PNGs (10000: 0.1 mm steps, up to 6.55 m). ``center_objects`` moves each (scaled, rotated)
    mesh's bounding-box centre to the origin (THOR: False, meshes are used as loaded).
    """

    radius_m: float = 1.5
    azimuth_start_deg: int = 0
    azimuth_stop_deg: int = 355
    azimuth_step_deg: int = 5
    polar_start_deg: int = 10
    polar_stop_deg: int = 170
    polar_step_deg: int = 5
    width: int = 800
    height: int = 600
    hfov_deg: float = 40.0
    depth_scale: int = 10000
    lighting: LightingParams = field(default_factory=LightingParams)
    background_rgb: tuple[int, int, int] = (0, 0, 0)
    center_objects: bool = False

    def __post_init__(self) -> None:
        for k in ("azimuth_start_deg", "azimuth_stop_deg", "azimuth_step_deg", "polar_start_deg",
                  "polar_stop_deg", "polar_step_deg", "width", "height", "depth_scale"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                if isinstance(v, float) and v.is_integer():
                    object.__setattr__(self, k, int(v))
                else:
                    what = ("whole degrees (the angles name the view files)" if k.endswith("_deg") else
                            "whole pixels" if k in ("width", "height") else "depth PNG units per metre")
                    raise ConfigError(f"render.views.{k}={v!r}: must be an integer ({what}), e.g. "
                                      f"render.views.{k}={getattr(type(self), k, 1)}")
        if self.azimuth_step_deg <= 0 or self.polar_step_deg <= 0:
            raise ConfigError("render.views.azimuth_step_deg and polar_step_deg must be > 0 (THOR: 5)")
        if not 0 <= self.azimuth_start_deg <= self.azimuth_stop_deg < 360:
            raise ConfigError("render.views: need 0 <= azimuth_start_deg <= azimuth_stop_deg < 360 (THOR: 0..355)")
        if not 0 <= self.polar_start_deg <= self.polar_stop_deg <= 180:
            raise ConfigError("render.views: need 0 <= polar_start_deg <= polar_stop_deg <= 180 (THOR: 10..170)")
        if not (self.radius_m > 0 and math.isfinite(self.radius_m)):
            raise ConfigError(f"render.views.radius_m must be > 0, got {self.radius_m}")
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"render.views.width/height must be > 0, got {self.width}x{self.height}")
        if not 0 < self.hfov_deg < 180:
            raise ConfigError(f"render.views.hfov_deg must be in (0, 180), got {self.hfov_deg}")
        if self.depth_scale <= 0 or (self.radius_m + 0.5) * self.depth_scale > 65535:
            raise ConfigError(f"render.views.depth_scale={self.depth_scale}: (radius_m + 0.5) * depth_scale must fit "
                              "uint16 (<= 65535); use a smaller depth_scale (e.g. 10000 for radius 1.5 m)")
        bg = tuple(int(x) for x in self.background_rgb)
        if len(bg) != 3 or min(bg) < 0 or max(bg) > 255:
            raise ConfigError(f"render.views.background_rgb must be 3 values in 0..255, got {self.background_rgb!r}")
        object.__setattr__(self, "background_rgb", bg)
        if isinstance(self.lighting, dict):  # convenience for direct construction
            object.__setattr__(self, "lighting", LightingParams(**self.lighting))

    @property
    def azimuths(self) -> tuple[int, ...]:
        return tuple(range(self.azimuth_start_deg, self.azimuth_stop_deg + 1, self.azimuth_step_deg))

    @property
    def polars(self) -> tuple[int, ...]:
        return tuple(range(self.polar_start_deg, self.polar_stop_deg + 1, self.polar_step_deg))

    @property
    def n_views(self) -> int:
        return len(self.azimuths) * len(self.polars)

    @property
    def intrinsics(self) -> Intrinsics:
        """Square pixels, principal point at the centre: 800x600, 40° -> fx = fy = 400 / tan 20° ≈ 1099.0."""
        return Intrinsics.from_hfov(self.width, self.height, self.hfov_deg)

    def camera_dict(self) -> dict:
        """The ``camera`` block of ``library.json`` (docs/FORMATS.md)."""
        K = self.intrinsics
        return {"width": K.width, "height": K.height, "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
                "hfov_deg": float(self.hfov_deg), "radius_m": float(self.radius_m)}


def view_grid(params: ViewSphereParams) -> list[tuple[int, int]]:
    """All (polar, azimuth) pairs in library order: polar-major, then azimuth (integer degrees)."""
    return [(b, a) for b in params.polars for a in params.azimuths]


def sphere_camera(azimuth_deg: float, polar_deg: float, radius_m: float, intrinsics: Intrinsics) -> Camera:
    """THOR's camera for one view (spec §1.2), as an OpenCV-frame :class:`Camera`.

    Panda3D camera axes: right = M e_x, forward = M e_y, up = M e_z with M = hpr_matrix(a, b - 90, 0);
    OpenCV axes: x = right, y = -up, z = forward.
    """
    a = math.radians(azimuth_deg)
    b = math.radians(polar_deg)
    eye = radius_m * np.array([math.sin(b) * math.sin(a), -math.sin(b) * math.cos(a), math.cos(b)])
    m = hpr_matrix(azimuth_deg, polar_deg - 90.0, 0.0)
    r_cw = np.stack([m[:, 0], -m[:, 2], m[:, 1]], axis=1)  # camera axes (x, y, z) in world coords, columns
    w2c = np.eye(4)
    w2c[:3, :3] = r_cw.T
    w2c[:3, 3] = -r_cw.T @ eye
    return Camera(intrinsics, w2c)
