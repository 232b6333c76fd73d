"""Pinhole intrinsics shared by the readers, the geometry stage and the renderer.

Camera frame convention everywhere: OpenCV / Open3D (x right, y down, z forward, metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; ``(cx, cy)`` are (column, row) of the principal point."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ConfigError(f"Intrinsics: fx and fy must be > 0, got fx={self.fx}, fy={self.fy}")
        if not (self.width > 0 and self.height > 0):
            raise ConfigError(f"Intrinsics: width/height must be > 0, got {self.width}x{self.height}")

    @classmethod
    def uwis(cls) -> "Intrinsics":
        """UW-IS Occluded colour camera (thor-reference-spec.md §6.1), 1280 x 720."""
        return cls(920.458618164062, 921.807800292969, 626.486083984375, 358.848205566406, 1280, 720)

    @classmethod
    def ocid_default(cls) -> "Intrinsics":
        """Third-party OCID intrinsics (datasets.md, [I]); prefer the organised pcd's XYZ when available."""
        return cls(570.3422, 570.3422, 319.5, 239.5, 640, 480)

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> "Intrinsics":
        """Square pixels, principal point at the image centre (THOR's render camera: 800x600, 40° -> f ~ 1099)."""
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(f, f, width / 2.0, height / 2.0, width, height)

    def scaled(self, s: float) -> "Intrinsics":
        """The same camera with the image resized by ``s``: width / height rounded (at least 1 pixel), focal
        lengths scaled by the actual size ratios, the principal point mapped with the pixel-centre convention
        (pixel centres at integer coordinates: c' = (c + 0.5) s' - 0.5). ``s == 1`` returns ``self``."""
        if s == 1.0:
            return self
        w, h = max(int(round(self.width * s)), 1), max(int(round(self.height * s)), 1)
        sx, sy = w / self.width, h / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, w, h)

    @property
    def matrix(self) -> np.ndarray:
        """3 x 3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def backproject(self, rows: np.ndarray, cols: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Pixels (row, col) with metric depth ``z`` (N,) -> camera-frame points (N, 3) in metres.

        X = (c - cx) Z / fx, Y = (r - cy) Z / fy (spec §6.2 step 5).
        """
        z = np.asarray(z, dtype=np.float64)
        x = (np.asarray(cols, dtype=np.float64) - self.cx) * z / self.fx
        y = (np.asarray(rows, dtype=np.float64) - self.cy) * z / self.fy
        return np.stack([x, y, z], axis=1)

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        try:
            return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))
        except KeyError as e:
            raise ConfigError(f"Intrinsics: missing key {e.args[0]!r}; need fx, fy, cx, cy, width, height") from None
