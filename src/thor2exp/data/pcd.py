"""A small reader / writer for PCL ``.pcd`` files that keeps organised clouds organised (NaNs included).

OCID ships one organised cloud per frame (``x y z rgb label``, WIDTH 640 x HEIGHT 480, NaN for pixels without
depth). Open3D's reader flattens it to (N, 3) and by default may drop the NaN rows, which destroys the pixel
correspondence, so the header and the ``ascii`` and ``binary`` bodies are parsed here with numpy.
``binary_compressed`` bodies (LZF) are read through Open3D with ``remove_nan_points=False`` and reshaped to the
header's WIDTH x HEIGHT (Open3D keeps x y z and colours only).

PCD format (PCL 0.7): a text header of ``VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS DATA`` lines,
then the body. ``TYPE`` is F (float), U (unsigned) or I (signed) with ``SIZE`` 1/2/4/8 bytes. ``rgb`` is a float32
whose bits hold 0x00RRGGBB (``rgba`` a uint32 with 0xAARRGGBB).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from ..errors import DatasetError
from ..runinfo import atomic_write_bytes
from .frames import FrameDecodeError

__all__ = ["PCDHeader", "read_pcd_header", "read_pcd", "read_organized_points", "write_pcd", "pack_rgb",
           "unpack_rgb"]

_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_NP_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
             ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}


@dataclass(frozen=True)
class PCDHeader:
    """Parsed PCD header. ``fields`` / ``sizes`` / ``types`` / ``counts`` are per field; ``data`` is ``ascii``,
    ``binary`` or ``binary_compressed``; ``offset`` is the byte offset of the body."""

    version: str
    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    viewpoint: tuple[float, ...]
    points: int
    data: str
    offset: int

    @property
    def organized(self) -> bool:
        return self.height > 1

    def dtype(self) -> np.dtype:
        """numpy structured dtype of one binary record (little-endian, packed)."""
        parts = []
        for name, size, typ, count in zip(self.fields, self.sizes, self.types, self.counts):
            base = _NP_TYPES[(typ, size)]
            parts.append((name, base) if count == 1 else (name, base, (count,)))
        return np.dtype(parts)


def read_pcd_header(path: Path, error: type[DatasetError] = FrameDecodeError) -> PCDHeader:
    """Parse the header of a ``.pcd`` file; a malformed header raises ``error`` naming the line."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    values: dict[str, list[str]] = {}
    offset = 0
    with open(path, "rb") as f:
        for _ in range(64):  # a header is ~11 lines; comments allowed
            raw = f.readline()
            if not raw:
                break
            offset += len(raw)
            try:
                line = raw.decode("ascii").strip()
            except UnicodeDecodeError:
                raise error(path, "PCD header is not ASCII text; expected a PCL .pcd file") from None
            if not line or line.startswith("#"):
                continue
            key, *rest = line.split()
            key = key.upper()
            if key not in _HEADER_KEYS:
                raise error(path, f"unknown PCD header line {line[:40]!r}; expected one of {list(_HEADER_KEYS)}")
            values[key] = rest
            if key == "DATA":
                break
    missing = [k for k in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "DATA") if k not in values]
    if missing:
        raise error(path, f"PCD header lacks {missing}; expected a PCL .pcd file")
    fields = tuple(values["FIELDS"])
    n = len(fields)
    try:
        sizes = tuple(int(s) for s in values["SIZE"])
        types = tuple(t.upper() for t in values["TYPE"])
        counts = tuple(int(c) for c in values.get("COUNT", ["1"] * n))
        width, height = int(values["WIDTH"][0]), int(values["HEIGHT"][0])
        points = int(values["POINTS"][0]) if "POINTS" in values else width * height
        viewpoint = tuple(float(v) for v in values.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"]))
    except (ValueError, IndexError):
        raise error(path, "PCD header has a non-numeric SIZE / COUNT / WIDTH / HEIGHT / POINTS value") from None
    if not (len(sizes) == len(types) == len(counts) == n):
        raise error(path, f"PCD header: FIELDS ({n}), SIZE ({len(sizes)}), TYPE ({len(types)}) and COUNT "
                          f"({len(counts)}) must have the same length")
    bad = [(t, s) for t, s in zip(types, sizes) if (t, s) not in _NP_TYPES]
    if bad:
        raise error(path, f"PCD header: unsupported TYPE/SIZE pairs {bad}; expected F 4/8, U or I 1/2/4/8")
    if width <= 0 or height <= 0 or points != width * height:
        raise error(path, f"PCD header: POINTS {points} != WIDTH {width} x HEIGHT {height}")
    data = values["DATA"][0].lower() if values["DATA"] else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise error(path, f"PCD header: DATA {data!r}; expected ascii, binary or binary_compressed")
    return PCDHeader(values.get("VERSION", ["0.7"])[0], fields, sizes, types, counts, width, height, viewpoint,
                     points, data, offset)


def read_pcd(path: Path, error: type[DatasetError] = FrameDecodeError) -> tuple[PCDHeader, dict[str, np.ndarray]]:
    """Read a ``.pcd`` file -> (header, {field: (POINTS,) or (POINTS, COUNT) array}) in file (row-major) order.

    ASCII and binary bodies keep every field and every point, NaNs included. ``binary_compressed`` goes through
    Open3D and yields ``x, y, z`` (and ``rgb`` as float32-packed colours when present).
    """
    path = Path(path)
    h = read_pcd_header(path, error)
    if h.data == "binary":
        dt = h.dtype()
        with open(path, "rb") as f:
            f.seek(h.offset)
            body = f.read()
        need = dt.itemsize * h.points
        if len(body) < need:
            raise error(path, f"binary PCD body is truncated: {len(body)} bytes, expected {need} "
                              f"({h.points} points x {dt.itemsize} bytes)")
        rec = np.frombuffer(body, dtype=dt, count=h.points)
        return h, {name: np.array(rec[name]) for name in h.fields}
    if h.data == "ascii":
        with open(path, "rb") as f:
            f.seek(h.offset)
            text = f.read()
        ncol = int(sum(h.counts))
        try:
            tokens = text.split()
            if len(tokens) != ncol * h.points:
                raise error(path, f"ASCII PCD body has {len(tokens)} values; expected {h.points} points x {ncol} "
                                  f"values (truncated or malformed file)")
            table = np.array(tokens, dtype=np.float64).reshape(h.points, ncol)
        except ValueError:
            raise error(path, "ASCII PCD body holds a non-numeric value") from None
        out: dict[str, np.ndarray] = {}
        col = 0
        for name, size, typ, count in zip(h.fields, h.sizes, h.types, h.counts):
            block = table[:, col:col + count]
            col += count
            if typ == "F" and name in ("rgb", "rgba") and size == 4:
                # PCL writes packed colours as integers in ASCII; store the same bits as the binary float32.
                arr = block.astype(np.uint32).view(np.float32)
            else:
                arr = block.astype(_NP_TYPES[(typ, size)])
            out[name] = arr[:, 0] if count == 1 else arr
        return h, out
    return h, _read_compressed_with_open3d(path, h, error)


def _read_compressed_with_open3d(path: Path, h: PCDHeader, error: type[DatasetError]) -> dict[str, np.ndarray]:
    import open3d as o3d  # local import: only this rarely used path needs it

    pc = o3d.io.read_point_cloud(str(path), format="pcd", remove_nan_points=False, remove_infinite_points=False)
    xyz = np.asarray(pc.points)
    if xyz.shape[0] != h.points:
        raise error(path, f"binary_compressed PCD decoded to {xyz.shape[0]} points; expected {h.points} (corrupt "
                          f"file?). Convert it with `pcl_convert_pcd_ascii_binary <in> <out> 1`")
    out = {"x": xyz[:, 0].astype(np.float32), "y": xyz[:, 1].astype(np.float32), "z": xyz[:, 2].astype(np.float32)}
    if pc.has_colors():
        out["rgb"] = pack_rgb(np.rint(np.asarray(pc.colors) * 255.0).astype(np.uint8))
    return out


def read_organized_points(path: Path, shape: tuple[int, int],
                          error: type[DatasetError] = FrameDecodeError) -> np.ndarray:
    """Organised cloud -> (H, W, 3) float32 metres (x, y, z per pixel, NaN = invalid); checks WIDTH x HEIGHT.

    A cloud stored flat (HEIGHT 1) is accepted when POINTS = H * W (row-major pixel order).
    """
    h, f = read_pcd(path, error)
    for k in ("x", "y", "z"):
        if k not in f:
            raise error(path, f"PCD has fields {list(h.fields)}; expected x y z (and optionally rgb, label)")
    H, W = shape
    if (h.height, h.width) != (H, W) and not (h.height == 1 and h.points == H * W):
        raise error(path, f"PCD is {h.width} x {h.height}; expected an organised {W} x {H} cloud matching the images")
    pts = np.stack([f["x"], f["y"], f["z"]], axis=1).astype(np.float32).reshape(H, W, 3)
    pts[~np.isfinite(pts).all(axis=2)] = np.nan
    return pts


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 -> (N,) float32 whose bits are 0x00RRGGBB (PCL's ``rgb`` field)."""
    rgb = np.asarray(rgb, dtype=np.uint32)
    packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    return packed.astype(np.uint32).view(np.float32)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """PCL ``rgb`` (float32 bits or uint32 0x00RRGGBB) -> (N, 3) uint8."""
    p = np.asarray(packed)
    u = p.view(np.uint32) if p.dtype == np.float32 else p.astype(np.uint32)
    return np.stack([(u >> 16) & 255, (u >> 8) & 255, u & 255], axis=1).astype(np.uint8)


def write_pcd(path: Path, fields: Mapping[str, np.ndarray], width: int, height: int, data: str = "binary") -> None:
    """Write a PCD file (``ascii`` or ``binary``) with the given per-point fields in order.

    ``fields`` maps name -> (width * height,) array; its dtype picks TYPE / SIZE (float32 -> F 4, uint32 -> U 4,
    ...). ``rgb`` should be the float32 of :func:`pack_rgb`.
    """
    n = int(width) * int(height)
    names, sizes, types, arrays = [], [], [], []
    for name, arr in fields.items():
        a = np.asarray(arr).reshape(-1)
        if a.shape[0] != n:
            raise ValueError(f"field {name!r} has {a.shape[0]} values; expected {n}")
        kind = {"f": "F", "u": "U", "i": "I"}[a.dtype.kind]
        names.append(name)
        sizes.append(a.dtype.itemsize)
        types.append(kind)
        arrays.append(a.astype(a.dtype.newbyteorder("<")))
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(names)}\nSIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
        f"COUNT {' '.join('1' for _ in names)}\nWIDTH {int(width)}\nHEIGHT {int(height)}\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if data == "binary":
        rec = np.empty(n, dtype=np.dtype([(nm, a.dtype) for nm, a in zip(names, arrays)]))
        for nm, a in zip(names, arrays):
            rec[nm] = a
        atomic_write_bytes(path, header.encode("ascii") + rec.tobytes())
    elif data == "ascii":
        cols = []
        for nm, a in zip(names, arrays):
            if nm in ("rgb", "rgba") and a.dtype == np.float32:
                cols.append([str(int(v)) for v in a.view(np.uint32)])
            elif a.dtype.kind == "f":
                cols.append([("nan" if not np.isfinite(v) else repr(float(v))) for v in a])
            else:
                cols.append([str(int(v)) for v in a])
        body = "\n".join(" ".join(row) for row in zip(*cols)) + "\n"
        atomic_write_bytes(path, header.encode("ascii") + body.encode("ascii"))
    else:
        raise ValueError(f"data must be 'ascii' or 'binary', got {data!r}")
