"""Decoding of the image, YAML and JSON files of the datasets, with typed errors naming the file.

Images are decoded as ``cv2.imread(path, cv2.IMREAD_UNCHANGED)`` decodes them, which keeps the bit depth (uint16
depth and OCID labels) and returns colour images in B, G, R order; :func:`read_rgb` converts to R, G, B. The common
PNGs (8-bit RGB, 8/16-bit grey) take a faster decoder with the same pixels (:mod:`.pngdecode`), every other file
OpenCV. A PNG that is a standard RGB PNG on disk (UW-IS, our renders and scenes, OCID: written by OpenCV from BGR
arrays, hence standard RGB PNGs) is therefore returned with its true colours. ``swap_rb=True`` is for files whose
red and blue channels were swapped when they were written.

Every function raises ``error(path, problem)``; readers pass :class:`~thor2exp.data.frames.FrameDecodeError`
for per-frame files (counted when lenient) and :class:`~thor2exp.errors.DatasetError` for root files.

A file named ``.png`` must hold PNG data: JPEG bytes under a ``.png`` name (a converted or mislabelled file) are
refused naming the file, for every kind of image. JPEG is lossy (label ids and depth values would be altered, colours
shifted) and its decoders differ between libjpeg builds, so descriptors made from it would be neither faithful nor
reproducible across machines; convert the file to PNG. (Files are recognised by their first bytes, not their names.)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from ..errors import DatasetError
from .frames import FrameDecodeError
from .pngdecode import decode_png

__all__ = ["check_not_jpeg", "read_image", "read_rgb", "read_depth_m", "depth_to_m", "read_label_image", "read_mask", "read_yaml",
           "read_json", "label_ids"]


def label_ids(labels: np.ndarray) -> list[int]:
    """Sorted distinct values > 0 of a non-negative (H, W) integer label image (a bincount: ~5x faster than
    ``np.unique`` on 1280 x 720; for a uint8 image OpenCV's histogram, which skips the cast to 64-bit indices)."""
    labels = np.asarray(labels)
    if labels.dtype == np.uint8 and labels.ndim == 2 and 0 < labels.size < 2 ** 24:  # float32 counts stay exact
        counts = cv2.calcHist([np.ascontiguousarray(labels)], [0], None, [256], [0, 256]).ravel()
    else:
        counts = np.bincount(labels.ravel())
    return [int(k) for k in np.flatnonzero(counts) if k > 0]


#: The first bytes of a JPEG file (SOI marker + the first marker's 0xFF).
JPEG_MAGIC = b"\xff\xd8\xff"


def check_not_jpeg(path: Path, head: bytes, error: type[DatasetError]) -> None:
    """Refuse JPEG data in a file named ``.png`` (module docstring): ``head`` = the file's first bytes."""
    if path.suffix.lower() == ".png" and head[:3] == JPEG_MAGIC:
        raise error(path, "holds JPEG data under a .png name; JPEG is lossy (colours, depth and label values are "
                          "altered) and decodes differently between libjpeg builds: convert it to a real PNG, e.g. "
                          "python -c \"import cv2, sys; cv2.imwrite(sys.argv[1], cv2.imread(sys.argv[1], -1))\" FILE")


def _head(path: Path, n: int = 8) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except OSError:
        return b""


def read_image(path: Path, error: type[DatasetError] = FrameDecodeError) -> np.ndarray:
    """Raw ``cv2.imread(IMREAD_UNCHANGED)`` array; raises ``error`` when the file is missing or undecodable, or
    when a ``.png`` file holds JPEG data."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    check_not_jpeg(path, _head(path), error)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise error(path, "cannot be decoded as an image (corrupt or truncated file); re-extract or re-render it")
    return img


def _fast_png(path: Path, error: type[DatasetError] = FrameDecodeError) -> np.ndarray | None:
    """:func:`~thor2exp.data.pngdecode.decode_png` of a ``.png`` file (8-bit RGB in R, G, B order, 8/16-bit grey;
    libdeflate + libspng outside the GIL), or None: another kind of file, unreadable, or a PNG it leaves to OpenCV.
    JPEG data in a ``.png`` file raises ``error``."""
    if path.suffix.lower() != ".png":
        return None
    try:
        data = path.read_bytes()
    except OSError:
        return None
    check_not_jpeg(path, data[:8], error)
    return decode_png(data)


def _decode(path: Path, error: type[DatasetError]) -> tuple[np.ndarray, bool]:
    """(pixels, colour in R, G, B order) of an image file: the fast PNG path where it applies, else OpenCV's
    ``imread(IMREAD_UNCHANGED)`` (B, G, R), which also reports missing and corrupt files."""
    path = Path(path)
    fast = _fast_png(path, error)
    if fast is not None:
        return fast, True
    return read_image(path, error), False


def read_rgb(path: Path, *, swap_rb: bool = False, shape: tuple[int, int] | None = None,
             error: type[DatasetError] = FrameDecodeError) -> np.ndarray:
    """8-bit colour image -> (H, W, 3) uint8 in R, G, B order.

    A 4-channel (BGRA) file loses its alpha channel. ``shape`` = expected (H, W), checked when given.
    Plain 8-bit RGB PNGs (the colour images of UW-IS, OCID and our scenes) are decoded by libdeflate + libspng
    (:mod:`thor2exp.data.pngdecode`: the same pixels as OpenCV, about half its CPU, outside the GIL); every other file,
    and any file that path refuses, by OpenCV.
    """
    path = Path(path)
    img, rgb_order = _decode(path, error)
    if img.dtype != np.uint8:
        raise error(path, f"colour image has dtype {img.dtype}; expected 8-bit (uint8) RGB")
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise error(path, f"colour image has shape {img.shape}; expected (H, W, 3) 8-bit RGB")
    if rgb_order:  # the fast path gives R, G, B (3 channels only)
        rgb = np.ascontiguousarray(img[:, :, ::-1]) if swap_rb else img
    else:
        if img.shape[2] == 4:
            code = cv2.COLOR_BGRA2BGR if swap_rb else cv2.COLOR_BGRA2RGB
        else:
            code = None if swap_rb else cv2.COLOR_BGR2RGB  # cv2 gives B, G, R
        rgb = np.ascontiguousarray(img) if code is None else cv2.cvtColor(img, code)
    _check_shape(path, rgb.shape[:2], shape, error)
    return rgb


def read_depth_m(path: Path, *, units_per_m: float, shape: tuple[int, int] | None = None,
                 error: type[DatasetError] = FrameDecodeError) -> np.ndarray:
    """uint16 depth PNG (``units_per_m`` units per metre, 0 = invalid) -> (H, W) float32 metres (0 stays 0)."""
    img, _ = _decode(path, error)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise error(path, f"depth image has dtype {img.dtype} and shape {img.shape}; expected a single-channel "
                          f"uint16 PNG ({units_per_m:g} units per metre, 0 = invalid)")
    _check_shape(path, img.shape, shape, error)
    return depth_to_m(img, units_per_m)


def depth_to_m(img: np.ndarray, units_per_m: float) -> np.ndarray:
    """uint16 depth units -> float32 metres, ``float32(float64(d) / units_per_m)`` exactly (0 stays 0).

    When ``units_per_m`` is a float32 number (1000, 10000, 4000, ...) this is the float32 division
    ``float32(d) / float32(units_per_m)``, 4x cheaper and equal bit for bit: d (< 2^24) and the scale are exact in
    float32, IEEE division is correctly rounded, and rounding the float64 quotient to float32 rounds it only once
    more (53 >= 2 * 24 + 2 bits, so the double rounding is innocuous). ``tests/test_data_readers_common.py`` checks
    every uint16 value.
    """
    scale = float(units_per_m)
    if float(np.float32(scale)) == scale:
        out = img.astype(np.float32)
        out /= np.float32(scale)
        return out
    return (img.astype(np.float64) / scale).astype(np.float32)


def read_label_image(path: Path, *, dtypes: tuple[type, ...] = (np.uint8,), shape: tuple[int, int] | None = None,
                     error: type[DatasetError] = FrameDecodeError, as_int32: bool = True) -> np.ndarray:
    """Single-channel label PNG of one of ``dtypes`` -> (H, W) int32 (values unchanged; ``as_int32=False``: the
    file's own dtype, for callers that convert later)."""
    img, _ = _decode(path, error)
    if img.ndim != 2 or img.dtype not in tuple(np.dtype(d) for d in dtypes):
        want = " or ".join(np.dtype(d).name for d in dtypes)
        raise error(path, f"label image has dtype {img.dtype} and shape {img.shape}; expected a single-channel "
                          f"{want} PNG (0 = background, k > 0 = instance id)")
    _check_shape(path, img.shape, shape, error)
    return img.astype(np.int32) if as_int32 else img


def read_mask(path: Path, *, shape: tuple[int, int] | None = None,
              error: type[DatasetError] = FrameDecodeError) -> np.ndarray:
    """Single-channel 8-bit or 16-bit mask PNG -> (H, W) bool (non-zero = object)."""
    img, _ = _decode(path, error)
    if img.ndim == 3 and img.shape[2] in (3, 4) and np.array_equal(img[:, :, 0], img[:, :, 1]) \
            and np.array_equal(img[:, :, 0], img[:, :, 2]):
        img = img[:, :, 0]  # grey saved as 3 equal channels
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise error(path, f"mask has dtype {img.dtype} and shape {img.shape}; expected a single-channel 8/16-bit "
                          f"PNG (non-zero = object)")
    _check_shape(path, img.shape, shape, error)
    return img > 0


#: libyaml's safe loader when PyYAML was built with it (~9x faster on a poses.yaml), else the pure-Python one.
#: Both construct only plain types (the safe schema).
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def read_yaml(path: Path, error: type[DatasetError] = FrameDecodeError) -> Any:
    """``yaml.safe_load`` of a file (by libyaml's ``CSafeLoader`` where available: same result, ~9x faster);
    malformed YAML raises ``error`` naming the file and the YAML problem."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8")
        return yaml.load(text, Loader=_SAFE_LOADER)
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise error(path, f"malformed YAML ({str(e).splitlines()[0]}); fix or regenerate the file") from None


def read_json(path: Path, error: type[DatasetError] = FrameDecodeError) -> Any:
    """``json.load`` of a file; malformed JSON raises ``error`` naming the file, line and column."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise error(path, f"malformed JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except UnicodeDecodeError as e:
        raise error(path, f"not UTF-8 text ({e.reason})") from None


def _check_shape(path: Path, got: tuple[int, ...], want: tuple[int, int] | None, error: type[DatasetError]) -> None:
    if want is not None and tuple(got[:2]) != tuple(want):
        raise error(path, f"image is {got[1]}x{got[0]} (W x H); expected {want[1]}x{want[0]} like the other files "
                          f"of this frame / the dataset's intrinsics")
