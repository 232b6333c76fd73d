"""The part of a frame one instance's cloud reads: its bounding box plus one pixel (spec §6.2, for process pools).

:func:`~thor2exp.geometry.object_cloud` of instance k reads the label, depth and colour pixels of k's bounding
box and their 4-neighbours, and the frame's size (the image-border cut test). A :class:`FrameWindow` holds
exactly those pixels plus the window's place in the frame, so the cloud can be built elsewhere (another
process) from a few hundred kB instead of the whole frame, with the same result bit for bit
(:func:`window_cloud`; tested on objects at every image border).

One exception: with ``boundary_compat=True`` THOR's r-1 / c-1 neighbours of row / column 0 wrap around to the
opposite border, so an instance touching the top or the left border gets the whole frame as its window.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from .checks import FrameInputError
from .cloud import CloudParams, ObjectCloud, object_cloud

__all__ = ["FrameWindow", "object_window", "window_cloud"]


@dataclass(frozen=True, eq=False)
class FrameWindow:
    """A rectangle of an RGB-D + labels frame and where it lies in that frame.

    Attributes
    ----------
    rgb, depth_m, labels:
        (h, w, 3) uint8, (h, w) float metres (NaN / 0 invalid), (h, w) integer ids: the window's pixels.
    origin:
        (row, col) of the window's top-left pixel in the frame.
    frame_shape:
        (H, W) of the whole frame (its intrinsics' size).
    box:
        The instance's bounding box (row0, row1, col0, col1), half-open, in WINDOW coordinates.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    labels: np.ndarray
    origin: tuple[int, int]
    frame_shape: tuple[int, int]
    box: tuple[int, int, int, int]

    def __post_init__(self) -> None:
        h, w = np.shape(self.labels)[:2]
        if np.shape(self.depth_m) != (h, w) or np.shape(self.rgb) != (h, w, 3):
            raise FrameInputError(f"FrameWindow: rgb {np.shape(self.rgb)}, depth_m {np.shape(self.depth_m)} and "
                                  f"labels {np.shape(self.labels)} must cover the same (h, w) pixels")
        r, c = (int(v) for v in self.origin)
        H, W = (int(v) for v in self.frame_shape)
        if r < 0 or c < 0 or r + h > H or c + w > W:
            raise FrameInputError(f"FrameWindow: a {h}x{w} window at origin {(r, c)} does not fit in the "
                                  f"{H}x{W} frame")
        b = tuple(int(v) for v in self.box)
        if not (0 <= b[0] < b[1] <= h and 0 <= b[2] < b[3] <= w):
            raise FrameInputError(f"FrameWindow: box {b} must lie inside the {h}x{w} window")
        object.__setattr__(self, "origin", (r, c))
        object.__setattr__(self, "frame_shape", (H, W))
        object.__setattr__(self, "box", b)


def object_window(rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray, box: tuple[int, int, int, int],
                  boundary_compat: bool = False) -> FrameWindow:
    """The window of the instance with frame bounding box ``box`` (row0, row1, col0, col1): the box plus one pixel
    on each side, clipped to the frame (the whole frame with ``boundary_compat`` at the top / left border).

    The window's arrays are compact copies (cheap to send to a worker process). The frame arrays are not
    validated here (:func:`~thor2exp.geometry.checks.check_frame` does that).
    """
    H, W = labels.shape
    if boundary_compat and (box[0] == 0 or box[2] == 0):
        return FrameWindow(rgb, depth_m, labels, (0, 0), (H, W), tuple(box))
    r0, r1 = max(box[0] - 1, 0), min(box[1] + 1, H)
    c0, c1 = max(box[2] - 1, 0), min(box[3] + 1, W)
    return FrameWindow(np.ascontiguousarray(rgb[r0:r1, c0:c1]), np.ascontiguousarray(depth_m[r0:r1, c0:c1]),
                       np.ascontiguousarray(labels[r0:r1, c0:c1]), (r0, c0), (H, W),
                       (box[0] - r0, box[1] - r0, box[2] - c0, box[3] - c0))


def window_cloud(window: FrameWindow, instance_id: int, intrinsics: Intrinsics,
                 params: CloudParams = CloudParams()) -> ObjectCloud:
    """:func:`~thor2exp.geometry.object_cloud` of instance ``instance_id`` from its window; equal bit for bit to
    the cloud built from the whole frame. Raises the same typed skips."""
    if (intrinsics.height, intrinsics.width) != window.frame_shape:
        raise FrameInputError(f"the window's frame is {window.frame_shape[0]}x{window.frame_shape[1]} (H x W) but "
                              f"the intrinsics are for {intrinsics.height}x{intrinsics.width}; pass the "
                              "intrinsics of the frame the window was cut from")
    return object_cloud(window.rgb, window.depth_m, window.labels, instance_id, intrinsics, params,
                        box=window.box, validate=False, origin=window.origin, frame_shape=window.frame_shape)
