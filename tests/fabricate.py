"""Tiny dataset trees in the exact on-disk layouts, written by the tests (no committed binaries).

Every ``make_*`` function writes into ``root`` and returns a small dict describing what it wrote (frame ids,
instances, arrays), so tests can compare the readers' output with the truth. Content is deterministic.

* :func:`make_uwis_tree` - UW-IS Occluded / generated scenes (``<video>/images/<fid>_{rgb,depth,labels}.png``,
  ``<fid>_poses.yaml``, optional ``dataset.yaml``).
* :func:`make_ocid_tree` - OCID (``<subset>/<location>/<camera>/[<group>/]seqNN/{rgb,depth,label,pcd}``).
* :func:`make_synthetic_library` - the renderer's view library (docs/FORMATS.md) of axis-aligned boxes, ray cast
  with numpy from THOR's view-sphere cameras (spec §1.2).
* :func:`make_ycb_tree` - per-object RGB-D images with ``manifest.yaml``.
* :func:`corrupt` - overwrite a file with bytes that no decoder accepts.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import yaml

from thor2exp.camera import Intrinsics
from thor2exp.data.pcd import pack_rgb, write_pcd
from thor2exp.testing.geometry import box_view, camera_pose  # re-exported: part of this module's API

__all__ = ["write_rgb_png", "write_u16_png", "write_u8_png", "corrupt", "scene_arrays", "make_uwis_tree",
           "make_ocid_tree", "box_view", "camera_pose", "make_synthetic_library", "make_ycb_tree", "small_intrinsics"]

PALETTE = [(200, 30, 30), (30, 160, 40), (40, 60, 210), (230, 200, 20), (160, 40, 170), (20, 190, 190)]


# -- file writers ---------------------------------------------------------------------------------------------------
def write_rgb_png(path: Path, rgb: np.ndarray) -> None:
    """(H, W, 3) uint8 R, G, B -> a standard RGB PNG (cv2 wants B, G, R)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1]))


def write_u16_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(img.astype(np.uint16)))


def write_u8_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(img.astype(np.uint8)))


def corrupt(path: Path, data: bytes = b"\x89PNG\r\n\x1a\n this is not an image") -> None:
    """Overwrite ``path`` with undecodable bytes (a PNG signature followed by garbage by default)."""
    Path(path).write_bytes(data)


def small_intrinsics(width: int = 64, height: int = 48) -> Intrinsics:
    return Intrinsics(60.0, 62.0, width / 2 - 0.5, height / 2 - 0.5, width, height)


# -- scenes -----------------------------------------------------------------------------------------------------------
def scene_arrays(height: int, width: int, labels_ids: Sequence[int], seed: int = 0,
                 base_depth_mm: int = 1200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A frame with one rectangle per instance id (left to right), on a background with valid depth.

    Returns rgb (H, W, 3) uint8, depth (H, W) uint16 mm, labels (H, W) int32.
    """
    rng = np.random.default_rng(seed)
    rgb = np.full((height, width, 3), 90, np.uint8)
    rgb += rng.integers(0, 10, size=rgb.shape, dtype=np.uint8)
    depth = np.full((height, width), base_depth_mm + 600, np.uint16)
    labels = np.zeros((height, width), np.int32)
    n = max(1, len(labels_ids))
    wcell = width // n
    for i, k in enumerate(labels_ids):
        r0, r1 = height // 4, 3 * height // 4
        c0, c1 = i * wcell + 1, (i + 1) * wcell - 1
        labels[r0:r1, c0:c1] = k
        rgb[r0:r1, c0:c1] = PALETTE[i % len(PALETTE)]
        depth[r0:r1, c0:c1] = base_depth_mm + 40 * i
    depth[0, 0] = 0  # one invalid pixel
    return rgb, depth, labels


def make_uwis_tree(root: Path, videos: Sequence[int] = (41, 176), frames: int = 2,
                   objects: Sequence[tuple[str, int]] = (("mug", 1), ("bowl", 2), ("ice_cream", 3)),
                   size: tuple[int, int] | None = None, dataset_yaml: Mapping[str, Any] | None = None,
                   fids: Sequence[str] | None = None) -> dict[str, Any]:
    """UW-IS layout. ``size`` = (W, H); default the real 1280 x 720 (use a small size with a ``dataset_yaml``
    that states matching intrinsics). ``objects`` = (class name, label) drawn in every frame.

    Returns {"frame_ids", "arrays": {frame_id: (rgb, depth_u16, labels)}, "objects"}.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    W, H = size if size is not None else (1280, 720)
    if dataset_yaml is not None:
        (root / "dataset.yaml").write_text(yaml.safe_dump(dict(dataset_yaml), sort_keys=False))
    fids = list(fids) if fids is not None else [f"{i:06d}" for i in range(frames)]
    out: dict[str, Any] = {"frame_ids": [], "arrays": {}, "objects": list(objects)}
    for vid in videos:
        images = root / str(vid) / "images"
        images.mkdir(parents=True, exist_ok=True)
        for j, fid in enumerate(fids):
            rgb, depth, labels = scene_arrays(H, W, [k for _, k in objects], seed=1000 * vid + j)
            write_rgb_png(images / f"{fid}_rgb.png", rgb)
            write_u16_png(images / f"{fid}_depth.png", depth)
            write_u8_png(images / f"{fid}_labels.png", labels)
            poses = {name: {"label": int(k), "pose": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1.2], [0, 0, 0, 1]]}
                     for name, k in objects}
            (images / f"{fid}_poses.yaml").write_text(yaml.safe_dump(poses, sort_keys=False))
            frame_id = f"{vid}/{fid}"
            out["frame_ids"].append(frame_id)
            out["arrays"][frame_id] = (rgb, depth, labels)
    return out


def make_ocid_tree(root: Path, sequences: Sequence[tuple[str, str, str, str | None, int]] = (
        ("YCB10", "table", "top", "cuboid", 1), ("YCB10", "floor", "bottom", "curved", 2)),
        frames: int = 2, size: tuple[int, int] = (64, 48), pcd: str | None = "binary",
        intrinsics: Intrinsics | None = None) -> dict[str, Any]:
    """OCID layout. ``sequences`` = (subset, location, camera, group or None, seq number). Frame i of a sequence
    shows objects 1..i+1 (labels above the background ids: floor objects start at 2, table objects at 3).
    Depth is uint16 mm; the pcd (``binary`` / ``ascii`` / None) is the exact back-projection with ``intrinsics``
    (NaN where depth is 0). The background is a plane at 1.5 m.

    Returns {"frame_ids", "sequences", "arrays": {frame_id: (rgb, depth_u16, raw_labels, points)},
    "instances": {sequence: [label ids]}, "intrinsics"}.
    """
    root = Path(root)
    W, H = size
    K = intrinsics or small_intrinsics(W, H)
    out: dict[str, Any] = {"frame_ids": [], "sequences": [], "arrays": {}, "instances": {}, "intrinsics": K}
    rows, cols = np.mgrid[0:H, 0:W]
    for sub, loc, cam, group, num in sequences:
        parts = [sub, loc, cam] + ([group] if group else []) + [f"seq{num:02d}"]
        sdir = root.joinpath(*parts)
        seq = "/".join(parts)
        out["sequences"].append(seq)
        first = 3 if loc == "table" else 2
        out["instances"][seq] = [first + i for i in range(frames)]
        for i in range(frames):
            stem = f"result_2018-08-2{num % 10}-10-00-{i:02d}"
            ids = [first + j for j in range(i + 1)]
            rgb, depth, labels = scene_arrays(H, W, ids, seed=17 * num + i, base_depth_mm=900)
            raw = labels.copy()
            raw[raw == 0] = 1  # floor / background
            if loc == "table":
                raw[H - 6:, :] = 2  # a table strip at the bottom
            raw[depth == 0] = 0  # no depth
            write_rgb_png(sdir / "rgb" / f"{stem}.png", rgb)
            write_u16_png(sdir / "depth" / f"{stem}.png", depth)
            write_u16_png(sdir / "label" / f"{stem}.png", raw)
            z = depth.astype(np.float64) / 1000.0
            pts = np.stack([(cols - K.cx) * z / K.fx, (rows - K.cy) * z / K.fy, z], axis=2).astype(np.float32)
            pts[depth == 0] = np.nan
            if pcd is not None:
                flat = pts.reshape(-1, 3)
                write_pcd(sdir / "pcd" / f"{stem}.pcd",
                          {"x": flat[:, 0], "y": flat[:, 1], "z": flat[:, 2],
                           "rgb": pack_rgb(rgb.reshape(-1, 3)), "label": raw.reshape(-1).astype(np.uint32)},
                          W, H, data=pcd)
            fid = f"{seq}/{stem}"
            out["frame_ids"].append(fid)
            out["arrays"][fid] = (rgb, depth, raw, pts)
    return out


# -- synthetic view library -----------------------------------------------------------------------------------------
def make_synthetic_library(root: Path, objects: Sequence[tuple[str, Sequence[float], tuple[int, int, int]]] = (
        ("red_box", (0.10, 0.06, 0.04), (200, 30, 30)), ("blue_slab", (0.12, 0.12, 0.02), (40, 60, 210))),
        azimuths: Sequence[int] = (0, 90, 180, 270), polars: Sequence[int] = (40, 90, 140),
        size: tuple[int, int] = (80, 60), hfov_deg: float = 40.0, depth_scale: int = 10000,
        complete: bool = True) -> dict[str, Any]:
    """A view library of boxes in the docs/FORMATS.md layout. ``objects`` = (name, half extents in metres, rgb).

    Returns {"library": the library.json dict, "depth_m": {(name, a, b): float64 depth}}.
    """
    root = Path(root)
    W, H = size
    K = Intrinsics.from_hfov(W, H, hfov_deg)
    lib = {
        "format": "thor2exp.synthetic-views", "version": 1,
        "camera": {"width": W, "height": H, "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "hfov_deg": hfov_deg,
                   "radius_m": 1.5},
        "depth_scale": depth_scale, "azimuths_deg": list(azimuths), "polars_deg": list(polars),
        "lighting": {"mode": "unlit"},
        "objects": [{"name": n, "class_id": i, "mesh": f"meshes/{n}/textured.obj", "hpr_deg": [0, 0, 0], "scale": 1.0}
                    for i, (n, _, _) in enumerate(objects)],
    }
    root.mkdir(parents=True, exist_ok=True)
    (root / "library.json").write_text(json.dumps(lib, indent=2))
    depths = {}
    for name, he, color in objects:
        for b in polars:
            for a in azimuths:
                z = box_view(he, a, b, K)
                depths[(name, a, b)] = z
                d = root / "views" / name / f"p{b:03d}"
                rgb = np.zeros((H, W, 3), np.uint8)
                rgb[z > 0] = color
                write_rgb_png(d / f"a{a:03d}_rgb.png", rgb)
                write_u16_png(d / f"a{a:03d}_depth.png", np.rint(z * depth_scale))
        if complete:
            (root / "views" / name / "COMPLETE").write_text(json.dumps({"object": name,
                                                                         "n_views": len(azimuths) * len(polars)}))
    return {"library": lib, "depth_m": depths, "intrinsics": K}


# -- YCB real images ------------------------------------------------------------------------------------------------
def make_ycb_tree(root: Path, objects: Sequence[tuple[str, str, int]] = (("025_mug", "mug", 5),
                                                                        ("024_bowl", "bowl", 3)),
                  size: tuple[int, int] = (32, 24), depth: bool = True, mask: bool = True,
                  intrinsics: Intrinsics | None = None) -> dict[str, Any]:
    """Per-object RGB-D crops + ``manifest.yaml``. ``objects`` = (object name, class name, number of images).

    Returns {"manifest": dict, "frame_ids": sorted ids, "arrays": {frame_id: (rgb, depth_u16, mask)}}.
    """
    root = Path(root)
    W, H = size
    K = intrinsics or small_intrinsics(W, H)
    manifest: dict[str, Any] = {"format": "thor2exp.ycb-real", "version": 1, "depth_units_per_m": 1000,
                                "intrinsics": K.to_dict(), "objects": []}
    out: dict[str, Any] = {"manifest": manifest, "frame_ids": [], "arrays": {}}
    for oi, (name, cls, n) in enumerate(objects):
        entry = {"name": name, "class": cls, "images": []}
        for i in range(n):
            rgb, d, labels = scene_arrays(H, W, [1], seed=100 * oi + i)
            m = (labels > 0).astype(np.uint8) * 255
            stem = f"NP{1 + i % 5}_{i * 3}"
            img = {"rgb": f"{name}/{stem}.png"}
            write_rgb_png(root / name / f"{stem}.png", rgb)
            if depth:
                write_u16_png(root / name / f"{stem}_depth.png", d)
                img["depth"] = f"{name}/{stem}_depth.png"
            if mask:
                write_u8_png(root / name / "masks" / f"{stem}_mask.png", m)
                img["mask"] = f"{name}/masks/{stem}_mask.png"
            entry["images"].append(img)
            out["arrays"][f"{name}/{stem}"] = (rgb, d, m > 0)
        manifest["objects"].append(entry)
    (root / "manifest.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    out["frame_ids"] = sorted(out["arrays"])
    return out


def markdown_cells(text: str) -> set[str]:
    """Every cell of every markdown table in ``text``, stripped (the printed tables pad their columns)."""
    return {c.strip() for line in text.splitlines() if line.startswith("|") for c in line.strip().strip("|").split("|")}
