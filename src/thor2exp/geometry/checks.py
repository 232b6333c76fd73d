"""Boundary validation shared by the geometry stage and ``describe``: frame arrays (shapes, dtypes), point
arrays and the filter parameters of voxel down-sampling / radius outlier removal."""

from __future__ import annotations

import math

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, Thor2Error

__all__ = ["FrameInputError", "check_frame", "check_rgb", "check_depth", "check_labels", "check_points", "check_voxel",
           "check_outlier_params"]


class FrameInputError(Thor2Error, ValueError):
    """An in-memory frame array has the wrong shape or dtype. The message names the argument and the fix."""


def check_rgb(rgb: np.ndarray, shape: tuple[int, int] | None = None, name: str = "rgb") -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise FrameInputError(f"{name} must be an (H, W, 3) sRGB image, got shape {rgb.shape}; "
                              "drop an alpha channel and convert BGR (OpenCV) to RGB first")
    if rgb.dtype != np.uint8:
        raise FrameInputError(f"{name} must be uint8 (0..255 sRGB), got dtype {rgb.dtype}")
    if shape is not None and rgb.shape[:2] != shape:
        raise FrameInputError(f"{name} has size {rgb.shape[:2]} but the frame is {shape} (H, W)")
    return rgb


def check_depth(depth_m: np.ndarray, shape: tuple[int, int] | None = None, name: str = "depth_m") -> np.ndarray:
    depth_m = np.asarray(depth_m)
    if depth_m.ndim == 3 and depth_m.shape[2] == 1:
        depth_m = depth_m[:, :, 0]
    if depth_m.ndim != 2:
        raise FrameInputError(f"{name} must be an (H, W) depth image in metres, got shape {depth_m.shape}")
    if not np.issubdtype(depth_m.dtype, np.floating):
        raise FrameInputError(f"{name} must be float metres (NaN or 0 = invalid), got dtype {depth_m.dtype}; "
                              "convert millimetre PNGs with depth_mm / 1000.0")
    if shape is not None and depth_m.shape != shape:
        raise FrameInputError(f"{name} has size {depth_m.shape} but the frame is {shape} (H, W)")
    return depth_m


def check_labels(labels: np.ndarray, shape: tuple[int, int], name: str = "labels") -> np.ndarray:
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise FrameInputError(f"{name} must be an (H, W) instance-id image, got shape {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer) or labels.dtype == np.int8:
        raise FrameInputError(f"{name} must be an unsigned/int16+ integer image (0 = background), "
                              f"got dtype {labels.dtype}")
    if labels.shape != shape:
        raise FrameInputError(f"{name} has size {labels.shape} but the frame is {shape} (H, W)")
    if np.issubdtype(labels.dtype, np.signedinteger) and labels.size and labels.min() < 0:
        raise FrameInputError(f"{name} contains negative ids; use 0 for background and k > 0 for instances")
    return labels


def check_frame(rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray | None, intrinsics: Intrinsics
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Validate one RGB-D(-labels) frame against its intrinsics; returns the arrays (depth squeezed to 2-D)."""
    if not isinstance(intrinsics, Intrinsics):
        raise FrameInputError(f"intrinsics must be a thor2exp.camera.Intrinsics, got {type(intrinsics).__name__}")
    depth_m = check_depth(depth_m)
    shape = depth_m.shape
    if (intrinsics.height, intrinsics.width) != shape:
        raise FrameInputError(f"depth_m is {shape[0]}x{shape[1]} (H x W) but the intrinsics are for "
                              f"{intrinsics.height}x{intrinsics.width}; pass the intrinsics of this image")
    rgb = check_rgb(rgb, shape)
    if labels is not None:
        labels = check_labels(labels, shape)
    return rgb, depth_m, labels


# -- point arrays and filter parameters (voxel down-sampling, radius outlier removal) --------------------------


def check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """(N, 3) finite float points -> C-contiguous float64 (ValueError / TypeError naming ``name``)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise TypeError(f"{name} must be a float array, got dtype {points.dtype}")
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.size and not np.isfinite(points).all():
        raise ValueError(f"{name} contains NaN or inf; remove invalid points first")
    return points


def check_voxel(voxel: float) -> None:
    """A voxel edge length must be finite and > 0 (ConfigError)."""
    if not (voxel > 0 and math.isfinite(voxel)):
        raise ConfigError(f"voxel size must be a finite number > 0, got {voxel!r}")


def check_outlier_params(nb_points: int, radius: float) -> None:
    """Radius outlier removal: ``nb_points`` an integer >= 1, ``radius`` finite and > 0 (ConfigError)."""
    if isinstance(nb_points, bool) or not isinstance(nb_points, (int, np.integer)) or nb_points < 1:
        raise ConfigError(f"outlier nb_points must be an integer >= 1 (THOR: 220), got {nb_points!r}")
    if not (radius > 0 and math.isfinite(radius)):
        raise ConfigError(f"outlier radius must be a finite number > 0 (THOR: 0.05 m), got {radius!r}")
