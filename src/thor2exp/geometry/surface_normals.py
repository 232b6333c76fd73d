"""Depth -> three-channel surface-normal image (the ViT baseline's depth rendering, after Caglayan et al. 2022).

Steps (all vectorised numpy):

1. **hole filling**: a pixel without valid depth (0 or NaN) that has valid 8-neighbours takes the median of those
   neighbours; repeated ``fill_iterations`` times (each pass grows the valid region by one pixel). Pixels still
   invalid afterwards stay invalid.
2. **back-projection** with the frame's own pinhole intrinsics (``thor2exp.camera.Intrinsics``):
   X = (c − cx) Z / fx, Y = (r − cy) Z / fy (OpenCV frame, metres). A window of a frame passes its
   ``origin`` (row, column of its top-left pixel in the frame) so that the frame's (cx, cy) stay valid.
3. **normals** n = ∂P/∂c × ∂P/∂r from central differences (one-sided at the window border, ``np.gradient``),
   normalised, and **oriented towards the camera** (n · P < 0; the camera sits at the origin).
4. **8-bit image**: channel k = round((n_k + 1) / 2 · 255) for k = x, y, z -> R, G, B. Pixels without a normal
   (no depth after filling, or a zero cross product) are 0 in all three channels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError

__all__ = ["NormalsParams", "fill_holes", "backproject_image", "normals_from_points", "normals_to_uint8",
           "surface_normals", "surface_normal_image"]

# the 8-neighbourhood offsets (dr, dc)
_NEIGHBOURS = tuple((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0))


@dataclass(frozen=True)
class NormalsParams:
    """Parameters of :func:`surface_normal_image`.

    fill_iterations: passes of the iterated median hole filling (0 = no filling).
    min_depth_m, max_depth_m: depth outside [min, max] counts as a hole (``max_depth_m`` None = no upper bound).
    """

    fill_iterations: int = 10
    min_depth_m: float = 1e-6
    max_depth_m: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.fill_iterations, bool) or not isinstance(self.fill_iterations, int) \
                or self.fill_iterations < 0:
            raise ConfigError(f"normals.fill_iterations={self.fill_iterations!r}: an integer >= 0 (default 10)")
        if not self.min_depth_m >= 0:
            raise ConfigError(f"normals.min_depth_m={self.min_depth_m!r}: must be >= 0")
        if self.max_depth_m is not None and not self.max_depth_m > self.min_depth_m:
            raise ConfigError(f"normals.max_depth_m={self.max_depth_m!r}: must exceed min_depth_m or be null")


def _valid(depth: np.ndarray, params: NormalsParams) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(depth) & (depth > params.min_depth_m)
        if params.max_depth_m is not None:
            ok &= depth <= params.max_depth_m
    return ok


def fill_holes(depth_m: np.ndarray, iterations: int = 10, valid: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Iterated median of valid 8-neighbours.

    depth_m (H, W) float; valid (H, W) bool (default: finite and > 0). Returns (filled depth (H, W) float64 with
    NaN where still invalid, valid mask after filling). Each pass fills every invalid pixel that has at least one
    valid neighbour with the median of those neighbours (the mean of the two middle values for an even count);
    values filled in one pass are used by the next one only.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2:
        raise ConfigError(f"depth_m: expected an (H, W) array, got shape {d.shape}")
    ok = (np.isfinite(d) & (d > 0)) if valid is None else np.asarray(valid, dtype=bool).copy()
    out = np.where(ok, d, np.nan)
    H, W = out.shape
    for _ in range(int(iterations)):
        if ok.all() or not ok.any():
            break
        padded = np.pad(out, 1, constant_values=np.nan)
        pok = np.pad(ok, 1, constant_values=False)
        # holes with at least one valid neighbour
        n_ok = sum(pok[1 + dr:1 + dr + H, 1 + dc:1 + dc + W].astype(np.int8) for dr, dc in _NEIGHBOURS)
        r, c = np.nonzero(~ok & (n_ok > 0))
        if r.size == 0:
            break
        vals = np.stack([padded[r + 1 + dr, c + 1 + dc] for dr, dc in _NEIGHBOURS], axis=1)  # (n, 8), NaN = none
        vals.sort(axis=1)  # NaN last
        k = n_ok[r, c].astype(np.int64)
        rows = np.arange(r.size)
        med = 0.5 * (vals[rows, (k - 1) // 2] + vals[rows, k // 2])
        out[r, c] = med
        ok[r, c] = True
    return out, ok


def backproject_image(depth_m: np.ndarray, intrinsics: Intrinsics, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """(H, W) depth in metres -> (H, W, 3) float64 camera-frame points (NaN depth gives NaN points).

    ``origin`` = (row, column) of the array's top-left pixel in the frame the intrinsics describe.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    H, W = d.shape
    r0, c0 = int(origin[0]), int(origin[1])
    cols = (np.arange(c0, c0 + W, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
    rows = (np.arange(r0, r0 + H, dtype=np.float64) - intrinsics.cy) / intrinsics.fy
    return np.stack([d * cols[None, :], d * rows[:, None], d], axis=-1)


def normals_from_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) points -> ((H, W, 3) unit normals oriented towards the camera, (H, W) bool valid).

    Tangents by central differences along columns and rows (``np.gradient``, one-sided at the border); the
    normal is their cross product. Invalid where a difference touches a NaN point or the cross product is ~0.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 3:
        raise ConfigError(f"points: expected (H, W, 3), got {P.shape}")
    if P.shape[0] < 2 or P.shape[1] < 2:
        return np.zeros(P.shape), np.zeros(P.shape[:2], dtype=bool)
    du = np.gradient(P, axis=1)
    dv = np.gradient(P, axis=0)
    n = np.cross(du, dv)
    with np.errstate(invalid="ignore"):
        norm = np.linalg.norm(n, axis=-1)
        ok = np.isfinite(norm) & (norm > 1e-12)
        n = np.where(ok[..., None], n / np.where(ok, norm, 1.0)[..., None], 0.0)
        facing = np.sum(n * np.nan_to_num(P), axis=-1)
    n[facing > 0] *= -1.0
    return n, ok


def normals_to_uint8(normals: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) -> (H, W, 3) uint8 ((n + 1) / 2 · 255, rounded; 0 where not ``valid``)."""
    img = np.rint((np.clip(normals, -1.0, 1.0) + 1.0) * 127.5).astype(np.uint8)
    img[~valid] = 0
    return img


def surface_normals(depth_m: np.ndarray, intrinsics: Intrinsics, params: NormalsParams | None = None,
                    origin: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) metres -> (unit normals (H, W, 3) float64, valid (H, W) bool): steps 1-3 of the module."""
    params = params or NormalsParams()
    d = np.asarray(depth_m, dtype=np.float64)
    filled, _ = fill_holes(d, params.fill_iterations, _valid(d, params))
    return normals_from_points(backproject_image(filled, intrinsics, origin))


def surface_normal_image(depth_m: np.ndarray, intrinsics: Intrinsics, params: NormalsParams | None = None,
                         origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Depth (H, W) metres -> (H, W, 3) uint8 surface-normal image (all four steps of the module)."""
    n, ok = surface_normals(depth_m, intrinsics, params, origin)
    return normals_to_uint8(n, ok)
