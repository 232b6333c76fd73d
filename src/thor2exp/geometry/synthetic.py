"""Training path: one synthetic RGB-D view -> aligned clouds for the 4 flip augmentations (spec §2, §3.1, §4.1).

Default ("metric", spec §2.3 PROPOSAL): every pixel with a finite depth > 0 is back-projected metrically with
the view's intrinsics (OpenCV frame), ×σ_s, voxel down-sampled at 0.01 scaled units (colours averaged), the
two markers appended unscaled, then VN (§3.2), T, orientCamBottom, T, markers dropped, flip augmentations
0..3 (reflections: identity, flipX, flipY, flipX∘flipY), Ry(tilt) about the object centroid and T. No
outlier removal, no persistence filter (the descriptors' ``test_time=False``).

``backprojection="authors"`` reproduces §2.1 bit for bit for THOR's own Panda3D renders: x = −(row − 300)/1099,
y = (col − 400)/1099 (ray slopes, NOT multiplied by depth), z = the raw depth-buffer value, background
z ≥ 1 dropped; those clouds are in a rotated frame, so Rz(−π/2) is applied before VN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, NoValidDepth, TooFewPoints
from .checks import check_depth, check_rgb, FrameInputError
from .cloud import round_colors
from .filters import voxel_down_sample
from .normalize import AlignedObject, ViewParams, normalize_view
from .transforms import (
    append_markers,
    orient_cam_bottom,
    rot_y,
    rot_z,
    rotate_about_centroid,
    translate_to_origin,
)

__all__ = ["SyntheticParams", "synthetic_points", "align_synthetic"]

BACKPROJECTIONS = ("metric", "authors")


@dataclass(frozen=True)
class SyntheticParams:
    """Training-view construction (spec §2-§4.1).

    * ``backprojection``: ``"metric"`` (default, §2.3 proposal) or ``"authors"`` (§2.1 compat; ``depth`` is then
      the raw OpenGL depth buffer in [0, 1], not metres).
    * ``voxel_size``: voxel down-sampling after ×σ_s, scaled units (THOR 0.01).
    * ``rz_minus_half_pi``: apply Rz(−π/2) before VN; ``None`` = only for ``"authors"`` clouds.
    * ``translate_compat``: reproduce THOR's last-T bug (minima over all rows but the last two, §4.1 step 5);
      the two ignored rows are the last two voxels in this implementation's sorted voxel order.
    * ``augmentations``: the flip augmentations to produce (THOR: 0, 1, 2, 3).
    * ``authors_focal``, ``authors_center``: the §2.1 constants (1099; (row 300, column 400)).
    """

    backprojection: str = "metric"
    voxel_size: float = 0.01
    rz_minus_half_pi: bool | None = None
    translate_compat: bool = False
    augmentations: tuple[int, ...] = (0, 1, 2, 3)
    authors_focal: float = 1099.0
    authors_center: tuple[float, float] = (300.0, 400.0)

    def __post_init__(self) -> None:
        if self.backprojection not in BACKPROJECTIONS:
            raise ConfigError(f"synthetic.backprojection={self.backprojection!r} must be one of "
                              f"{list(BACKPROJECTIONS)}.")
        for name in ("voxel_size", "authors_focal"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"synthetic.{name}={v!r} must be a finite number > 0.")
        if self.rz_minus_half_pi is not None and not isinstance(self.rz_minus_half_pi, bool):
            raise ConfigError("synthetic.rz_minus_half_pi must be true, false or null (auto).")
        if not isinstance(self.translate_compat, bool):
            raise ConfigError("synthetic.translate_compat must be true or false.")
        augs = tuple(self.augmentations)
        if not augs or any(isinstance(a, bool) or a not in (0, 1, 2, 3) for a in augs) or len(set(augs)) != len(augs):
            raise ConfigError(f"synthetic.augmentations={self.augmentations!r} must be distinct values from 0..3.")
        if len(self.authors_center) != 2:
            raise ConfigError("synthetic.authors_center must be (row, column).")

    @property
    def apply_rz(self) -> bool:
        return self.backprojection == "authors" if self.rz_minus_half_pi is None else self.rz_minus_half_pi


def synthetic_points(rgb: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics | None, params: SyntheticParams,
                     scale: float = 2.5) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic view -> scaled, voxel down-sampled object points (M, 3) float64 and colours (M, 3) uint8.

    ``rgb``: (H, W, 3) uint8. ``depth``: (H, W) float; metres with 0 / NaN = background (``"metric"``), or the
    raw depth buffer with background ≥ 1 (``"authors"``). ``intrinsics``: of the view (``"metric"`` only).
    Raises ``NoValidDepth`` (no object pixel) and ``TooFewPoints`` (fewer than 4 voxels).
    """
    depth = check_depth(depth, name="depth")
    rgb = check_rgb(rgb, depth.shape)
    if params.backprojection == "metric":
        if not isinstance(intrinsics, Intrinsics):
            raise FrameInputError("the metric back-projection needs the view's Intrinsics")
        if (intrinsics.height, intrinsics.width) != depth.shape:
            raise FrameInputError(f"depth is {depth.shape} but the intrinsics are "
                                  f"{intrinsics.height}x{intrinsics.width}")
        rr, cc = np.nonzero(depth > 0)  # NaN > 0 is False
        if len(rr) == 0:
            raise NoValidDepth("the synthetic view has no pixel with depth > 0")
        pts = intrinsics.backproject(rr, cc, depth[rr, cc])
    else:
        rr, cc = np.nonzero(depth < 1.0)
        if len(rr) == 0:
            raise NoValidDepth("the depth buffer has no pixel in front of the far plane (< 1.0)")
        f = params.authors_focal
        row0, col0 = params.authors_center
        pts = np.stack([-(rr - row0) / f, (cc - col0) / f, depth[rr, cc].astype(np.float64)], axis=1)
    pts = pts * scale
    pts, cols = voxel_down_sample(pts, params.voxel_size, rgb[rr, cc])
    if len(pts) < 4:
        raise TooFewPoints(f"only {len(pts)} voxels in the synthetic view, at least 4 needed")
    return pts, round_colors(cols)


def align_synthetic(points: np.ndarray, colors: np.ndarray, view: ViewParams = ViewParams(),
                    params: SyntheticParams = SyntheticParams()) -> list[AlignedObject]:
    """Scaled synthetic points (M, 3) + colours -> one :class:`AlignedObject` per augmentation (§3.1 3-5, §4.1).

    The markers are appended unscaled (THOR appends them after the ×2.5); colours stay row-aligned (the
    reflections and rotations do not reorder rows).
    """
    rows = append_markers(points)
    if params.apply_rz:
        rows = rotate_about_centroid(rows, rot_z(-math.pi / 2))
    rows = normalize_view(rows, view)
    rows = translate_to_origin(orient_cam_bottom(translate_to_origin(rows)))
    obj = rows[:-2]
    out = []
    flags = np.zeros(len(obj), dtype=bool)
    for aug in params.augmentations:
        p = obj.copy()
        if aug in (1, 3):
            p[:, 0] = -p[:, 0]
            p[:, 0] -= p[:, 0].min()
        if aug in (2, 3):
            p[:, 1] = -p[:, 1]
            p[:, 1] -= p[:, 1].min()
        p = rotate_about_centroid(p, rot_y(view.tilt))
        p = translate_to_origin(p, len(p) - 2 if params.translate_compat else len(p))
        out.append(AlignedObject(points=p, colors=colors, boundary=flags, augmentation=int(aug)))
    return out
