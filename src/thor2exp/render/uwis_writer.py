"""Write frames in the UW-IS Occluded layout (names from :mod:`thor2exp.formats.uwis`), atomically.

A frame is four files ``<fid>_{rgb.png,depth.png,labels.png,poses.yaml}``, written as hidden temporary files and
renamed into place with ``poses.yaml`` last, so a frame counts as done only when all four exist.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from ..errors import ConfigError
from ..formats.uwis import frame_files, frame_id
from ..runinfo import write_temp_beside

__all__ = ["frame_id", "frame_complete", "write_uwis_frame"]


def frame_complete(images_dir: Path, fid: str) -> bool:
    """True when all four files of frame ``fid`` exist (``poses.yaml`` is renamed into place last)."""
    return all(p.is_file() for p in frame_files(images_dir, fid))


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
    payload = [  # in FRAME_SUFFIXES order: poses.yaml last
        _encode_png(np.ascontiguousarray(rgb[:, :, ::-1]), "rgb"),
        _encode_png(depth_mm, "depth"),
        _encode_png(labels, "labels"),
        yaml.safe_dump(poses, sort_keys=False, default_flow_style=None, width=200).encode(),
    ]
    tmps: list[tuple[str, str]] = []
    try:
        for final, data in zip(frame_files(images_dir, fid), payload):
            tmps.append((str(write_temp_beside(final, data)), str(final)))
        for tmp, final in tmps:
            os.replace(tmp, final)
    finally:
        for tmp, _ in tmps:
            Path(tmp).unlink(missing_ok=True)
