"""Contact sheets: one PNG that shows a person what a render run made (views and cluttered scenes).

Each row is one sample: for synthetic views RGB + colour-mapped depth (cropped around the object), for scenes
RGB + colour-mapped depth + instance labels blended over the image, with a caption (object / view, or video id and
its conditions). Depth is
mapped with matplotlib's ``turbo`` colour map over the 2nd-98th percentile of the valid depths of that image;
invalid depth (0) is black. Everything is read back from disk, so the sheet shows exactly what was written.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import yaml

from ..errors import ConfigError
from ..runinfo import atomic_write_bytes
from ..formats import uwis as uwis_layout
from ..formats import views as views_layout

__all__ = [
    "ContactSheetParams",
    "colorize_depth",
    "colorize_labels",
    "tile_rows",
    "view_rows",
    "scene_rows",
    "write_contact_sheet",
]


@dataclass(frozen=True)
class ContactSheetParams:
    """tile_width : pixels per tile (height follows each image's aspect). n_views / n_scenes : rows of each kind
    (spread evenly over the objects / videos present)."""

    tile_width: int = 320
    n_views: int = 4
    n_scenes: int = 4

    def __post_init__(self) -> None:
        if not 32 <= self.tile_width <= 2048 or self.n_views < 0 or self.n_scenes < 0:
            raise ConfigError("contact: need 32 <= tile_width <= 2048 and n_views, n_scenes >= 0")


def colorize_depth(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metres (0 = invalid) -> (H, W, 3) uint8 RGB, turbo over the 2-98 % range of the valid depths."""
    from matplotlib import colormaps

    z = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(z) & (z > 0)
    out = np.zeros(z.shape + (3,), np.uint8)
    if not valid.any():
        return out
    lo, hi = np.percentile(z[valid], [2, 98])
    if hi <= lo:
        hi = lo + 1e-3
    t = np.clip((z - lo) / (hi - lo), 0, 1)
    rgb = colormaps["turbo"](t)[..., :3]
    out[valid] = np.rint(rgb[valid] * 255).astype(np.uint8)
    return out


def colorize_labels(labels: np.ndarray, rgb: np.ndarray | None = None, alpha: float = 0.6) -> np.ndarray:
    """(H, W) instance ids -> (H, W, 3) uint8: a fixed colour per id (0 = black), blended over ``rgb`` if given."""
    lab = np.asarray(labels).astype(np.int64)
    ids = np.arange(int(lab.max()) + 1 if lab.size else 1)
    # golden-ratio hues: neighbouring ids get clearly different colours; deterministic
    hues = (ids * 0.61803398875) % 1.0
    hsv = np.stack([hues * 179, np.full_like(hues, 200), np.full_like(hues, 255)], axis=1).astype(np.uint8)
    pal = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]
    pal[0] = 0
    col = pal[lab]
    if rgb is None:
        return col
    base = np.asarray(rgb, np.float64)
    mix = np.where((lab > 0)[..., None], (1 - alpha) * base + alpha * col, 0.35 * base)
    return np.clip(np.rint(mix), 0, 255).astype(np.uint8)


def _fit(img: np.ndarray, width: int) -> np.ndarray:
    h, w = img.shape[:2]
    height = max(1, int(round(h * width / w)))
    interp = cv2.INTER_AREA if width < w else cv2.INTER_NEAREST
    return cv2.resize(img, (width, height), interpolation=interp)


def tile_rows(rows: Sequence[tuple[str, Sequence[np.ndarray]]], tile_width: int = 320, title: str = "") -> np.ndarray:
    """Assemble rows of (caption, [RGB tiles]) into one (H, W, 3) uint8 image (white background)."""
    pad, cap_h = 6, 22
    n_cols = max((len(t) for _, t in rows), default=1)
    width = pad + n_cols * (tile_width + pad)
    blocks = []
    if title:
        head = np.full((cap_h + 8, width, 3), 255, np.uint8)
        cv2.putText(head, title, (pad, cap_h), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        blocks.append(head)
    for caption, tiles in rows:
        fitted = [_fit(np.asarray(t, np.uint8), tile_width) for t in tiles]
        th = max(f.shape[0] for f in fitted) if fitted else 1
        block = np.full((cap_h + th + pad, width, 3), 255, np.uint8)
        cv2.putText(block, caption[:160], (pad, cap_h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        for k, f in enumerate(fitted):
            x = pad + k * (tile_width + pad)
            block[cap_h:cap_h + f.shape[0], x:x + f.shape[1]] = f
        blocks.append(block)
    if not blocks:
        blocks.append(np.full((cap_h, width, 3), 255, np.uint8))
    return np.concatenate(blocks, axis=0)


def _read(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray | None:
    img = cv2.imread(str(path), flags)
    return img


def _spread(items: Sequence, n: int) -> list:
    if n <= 0 or not items:
        return []
    if len(items) <= n:
        return list(items)
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, n)).astype(int))
    return [items[i] for i in idx]


def _crop_box(mask: np.ndarray, grow: float = 1.6) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1) of a window with the image's aspect around the True pixels (the whole image if none)."""
    h, w = mask.shape
    if not mask.any():
        return 0, h, 0, w
    rows, cols = np.nonzero(mask)
    cr, cc = 0.5 * (rows.min() + rows.max()), 0.5 * (cols.min() + cols.max())
    half_w = max((cols.max() - cols.min() + 1) * grow / 2, (rows.max() - rows.min() + 1) * grow / 2 * w / h, 16)
    half_h = half_w * h / w
    if half_w >= w / 2 or half_h >= h / 2:
        return 0, h, 0, w
    c0 = int(np.clip(round(cc - half_w), 0, w - 2 * half_w))
    r0 = int(np.clip(round(cr - half_h), 0, h - 2 * half_h))
    return r0, r0 + int(round(2 * half_h)), c0, c0 + int(round(2 * half_w))


def view_rows(views_root: Path, n: int) -> list[tuple[str, list[np.ndarray]]]:
    """Up to ``n`` rows (RGB, depth) of the synthetic view library at ``views_root`` (one view per object)."""
    views_root = Path(views_root)
    lib = views_root / views_layout.LIBRARY_JSON
    if not lib.is_file():
        return []
    meta = json.loads(lib.read_text())
    scale = float(meta.get("depth_scale", 10000))
    names = [o["name"] for o in meta.get("objects", [])]
    rows = []
    for name in _spread(names, n):
        d = views_layout.object_dir(views_root, name)
        polars = sorted(p for p in d.glob("p[0-9][0-9][0-9]") if p.is_dir()) if d.is_dir() else []
        if not polars:
            continue
        pdir = min(polars, key=lambda p: abs(int(p.name[1:]) - 60))  # seen from ~30° above the horizon
        rgbs = sorted(pdir.glob("a[0-9][0-9][0-9]_rgb.png"))
        if not rgbs:
            continue
        rgb_p = min(rgbs, key=lambda p: abs(int(p.name[1:4]) - 30))
        depth_p = rgb_p.with_name(rgb_p.name.replace("_rgb.png", "_depth.png"))
        rgb = _read(rgb_p, cv2.IMREAD_COLOR)
        depth = _read(depth_p)
        if rgb is None or depth is None:
            continue
        r0, r1, c0, c1 = _crop_box(depth > 0)
        rows.append((f"view {name}  {pdir.name}/{rgb_p.name[:4]} (cropped)",
                     [rgb[r0:r1, c0:c1, ::-1], colorize_depth(depth[r0:r1, c0:c1].astype(np.float64) / scale)]))
    return rows


def scene_rows(scenes_root: Path, n: int) -> list[tuple[str, list[np.ndarray]]]:
    """Up to ``n`` rows (RGB, depth, labels over RGB) of a UW-IS-layout scene folder (first frame per video)."""
    scenes_root = Path(scenes_root)
    meta = {}
    ds = scenes_root / uwis_layout.DATASET_YAML
    if ds.is_file():
        meta = yaml.safe_load(ds.read_text()) or {}
    units = float(meta.get("depth_units_per_m", uwis_layout.DEPTH_UNITS_PER_M))
    videos = sorted((d for d in scenes_root.iterdir() if d.is_dir() and d.name.isdigit()), key=lambda d: int(d.name)) \
        if scenes_root.is_dir() else []
    frames = []
    for v in videos:
        poses = sorted((v / "images").glob("*_poses.yaml"))
        if poses:
            frames.append((v, poses[0]))
    rows = []
    for v, poses_p in _spread(frames, n):
        fid = poses_p.name.split("_", 1)[0]
        images = poses_p.parent
        rgb_p, depth_p, labels_p, _ = uwis_layout.frame_files(images, fid)
        rgb = _read(rgb_p, cv2.IMREAD_COLOR)
        depth = _read(depth_p)
        labels = _read(labels_p)
        if rgb is None or depth is None or labels is None:
            continue
        rgb = rgb[:, :, ::-1]
        info = (meta.get("videos") or {}).get(int(v.name), {})
        poses = yaml.safe_load(poses_p.read_text()) or {}
        vis = [e.get("visible_fraction") for e in poses.values() if isinstance(e, dict)]
        vis = [x for x in vis if isinstance(x, (int, float))]
        cond = " ".join(str(info[k]) for k in ("environment", "category") if k in info)
        if "light" in info:
            cond += f" light{info['light']}"
        if "occlusion" in info:
            cond += f" occl={info['occlusion']}"
        caption = f"video {v.name}/{fid}  {cond}  {len(poses)} objects"
        if vis:
            caption += f", min visible {min(vis):.2f}"
        rows.append((caption, [rgb, colorize_depth(depth.astype(np.float64) / units), colorize_labels(labels, rgb)]))
    return rows


def write_contact_sheet(path: Path, views_root: Path | None = None, scenes_root: Path | None = None,
                        params: ContactSheetParams = ContactSheetParams()) -> Path | None:
    """Write the contact sheet PNG of the views and / or scenes found at the roots; None if nothing was found."""
    rows = []
    if views_root is not None:
        rows += view_rows(Path(views_root), params.n_views)
    if scenes_root is not None:
        rows += scene_rows(Path(scenes_root), params.n_scenes)
    if not rows:
        return None
    sheet = tile_rows(rows, params.tile_width, title="thor2-render contact sheet (rgb | depth | labels)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(sheet[:, :, ::-1]))
    if not ok:  # pragma: no cover
        raise OSError(f"cannot encode {path}")
    atomic_write_bytes(path, buf.tobytes())
    return path
