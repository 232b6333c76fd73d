"""Object crops for the RGB-D ViT baseline: a square box around an instance mask, padded, resized to the model's
input size, for the RGB image and the surface-normal image of the depth (:mod:`.surface_normals`).

Geometry (pixel (row, col) = the pixel's top-left corner; a box covers rows ``top .. top + side - 1``):

* the mask's bounding box (rows r0..r1, cols c0..c1, inclusive) has height h and width w;
* ``side = max(ceil(max(h, w) · (1 + 2 · pad)), min_side)``, centred on the bounding box's centre
  ((r0 + r1 + 1) / 2, (c0 + c1 + 1) / 2), ``top = floor(centre_r − side / 2 + 0.5)`` (the same for ``left``);
* the box may leave the image: pixels outside it are 0 in both the RGB and the normal crop (no shifting, so the
  object stays centred and at the same scale);
* the crop is resized to ``size × size`` (``cv2.INTER_AREA`` when shrinking, ``cv2.INTER_LINEAR`` when
  enlarging; the same for RGB and normals).

The surface normals are computed on the part of the box inside the image plus a 1-pixel margin (so the central
differences at the box border see real neighbours), with the frame's intrinsics and the window's origin.

numpy and OpenCV only: the crop stages (:mod:`thor2exp.data.crops`, which also holds ``to_tensor``, the ImageNet
normalisation of the model input) and the ViT (:mod:`thor2exp.models.vit_module`) both use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, EmptyMask
from .surface_normals import NormalsParams, surface_normal_image

__all__ = ["CropParams", "CropBox", "Crop", "square_box", "extract_box", "resize_square", "make_crop"]


@dataclass(frozen=True)
class CropParams:
    """size: output side in pixels (224 for ``vit_*_patch16_224``); pad: margin on every side as a fraction of the
    mask box's longer side; min_side: the smallest box side in source pixels; mask_background: set pixels outside
    the instance mask to 0 (default False: the box shows the surroundings, as a detector crop does);
    normals: :class:`~thor2exp.geometry.surface_normals.NormalsParams`."""

    size: int = 224
    pad: float = 0.1
    min_side: int = 16
    mask_background: bool = False
    normals: NormalsParams = field(default_factory=NormalsParams)

    def __post_init__(self) -> None:
        if isinstance(self.size, bool) or not isinstance(self.size, int) or self.size < 8:
            raise ConfigError(f"crops.size={self.size!r}: an integer >= 8 (224 for ViT-B/16)")
        if not (isinstance(self.pad, (int, float)) and 0.0 <= float(self.pad) <= 2.0):
            raise ConfigError(f"crops.pad={self.pad!r}: a fraction in [0, 2] (default 0.1)")
        if isinstance(self.min_side, bool) or not isinstance(self.min_side, int) or self.min_side < 1:
            raise ConfigError(f"crops.min_side={self.min_side!r}: a positive integer")

    def to_dict(self) -> dict:
        return {"size": self.size, "pad": float(self.pad), "min_side": self.min_side,
                "mask_background": bool(self.mask_background),
                "normals": {"fill_iterations": self.normals.fill_iterations, "min_depth_m": self.normals.min_depth_m,
                            "max_depth_m": self.normals.max_depth_m}}


@dataclass(frozen=True)
class CropBox:
    """A square box in frame pixels; it may extend beyond the image (negative ``top`` / ``left``)."""

    top: int
    left: int
    side: int

    @property
    def bottom(self) -> int:
        """One past the last row."""
        return self.top + self.side

    @property
    def right(self) -> int:
        return self.left + self.side


@dataclass(frozen=True, eq=False)
class Crop:
    """rgb, normals: (size, size, 3) uint8; box: the source box; mask: (size, size) bool (the resized mask)."""

    rgb: np.ndarray
    normals: np.ndarray
    box: CropBox
    mask: np.ndarray


def square_box(mask: np.ndarray, pad: float = 0.1, min_side: int = 16) -> CropBox:
    """The padded square box around the ``True`` pixels of ``mask`` (H, W) (module docstring).

    Raises :class:`~thor2exp.errors.EmptyMask` for an empty mask."""
    m = np.asarray(mask, dtype=bool)
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        raise EmptyMask("instance mask selects no pixel; no crop")
    cols = np.flatnonzero(m.any(axis=0))
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])
    longest = max(r1 - r0 + 1, c1 - c0 + 1)
    side = max(int(math.ceil(longest * (1.0 + 2.0 * float(pad)) - 1e-9)), int(min_side))
    top = int(math.floor((r0 + r1 + 1) / 2.0 - side / 2.0 + 0.5))
    left = int(math.floor((c0 + c1 + 1) / 2.0 - side / 2.0 + 0.5))
    return CropBox(top, left, side)


def _overlap(box: CropBox, H: int, W: int) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1) of the box inside the image (half-open; may be empty)."""
    return max(box.top, 0), min(box.bottom, H), max(box.left, 0), min(box.right, W)


def extract_box(image: np.ndarray, box: CropBox, fill: float = 0) -> np.ndarray:
    """(side, side, ...) copy of ``image`` (H, W, ...) under ``box``; pixels outside the image are ``fill``."""
    H, W = image.shape[:2]
    out = np.full((box.side, box.side) + image.shape[2:], fill, dtype=image.dtype)
    r0, r1, c0, c1 = _overlap(box, H, W)
    if r1 > r0 and c1 > c0:
        out[r0 - box.top:r1 - box.top, c0 - box.left:c1 - box.left] = image[r0:r1, c0:c1]
    return out


def resize_square(image: np.ndarray, size: int, nearest: bool = False) -> np.ndarray:
    """Resize a square (S, S[, C]) image to (size, size[, C]) (area when shrinking, bilinear when enlarging)."""
    import cv2

    S = image.shape[0]
    if S == size:
        return image.copy()
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if S > size else cv2.INTER_LINEAR)
    out = cv2.resize(image, (int(size), int(size)), interpolation=interp)
    return out.reshape((size, size) + image.shape[2:])


def make_crop(rgb: np.ndarray, depth_m: np.ndarray | None, mask: np.ndarray, intrinsics: Intrinsics,
              params: CropParams | None = None) -> Crop:
    """One object's RGB and surface-normal crops.

    rgb (H, W, 3) uint8; depth_m (H, W) metres (0 / NaN invalid) or None (no depth: the normal crop is all 0);
    mask (H, W) bool; intrinsics: the frame's camera. Raises EmptyMask for an empty mask.
    """
    params = params or CropParams()
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ConfigError(f"rgb: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    H, W = rgb.shape[:2]
    if mask.shape != (H, W) or (depth_m is not None and depth_m.shape != (H, W)):
        raise ConfigError(f"rgb {rgb.shape[:2]}, depth {None if depth_m is None else depth_m.shape} and mask "
                          f"{mask.shape} must share (H, W)")
    box = square_box(mask, params.pad, params.min_side)
    rgb_box = extract_box(rgb, box)
    normals_box = np.zeros_like(rgb_box)
    r0, r1, c0, c1 = _overlap(box, H, W)
    if depth_m is not None and r1 > r0 and c1 > c0:
        # the window inside the image, plus a one-pixel margin for the central differences
        wr0, wr1, wc0, wc1 = max(r0 - 1, 0), min(r1 + 1, H), max(c0 - 1, 0), min(c1 + 1, W)
        win = surface_normal_image(depth_m[wr0:wr1, wc0:wc1], intrinsics, params.normals, origin=(wr0, wc0))
        normals_box[r0 - box.top:r1 - box.top, c0 - box.left:c1 - box.left] = win[r0 - wr0:r1 - wr0,
                                                                                  c0 - wc0:c1 - wc0]
    mask_box = extract_box(np.asarray(mask, dtype=bool), box, fill=False)
    if params.mask_background:
        rgb_box[~mask_box] = 0
        normals_box[~mask_box] = 0
    size = params.size
    return Crop(resize_square(rgb_box, size), resize_square(normals_box, size), box,
                resize_square(mask_box.astype(np.uint8), size, nearest=True).astype(bool))

