"""Reader of real YCB RGB-D images (the ViT baseline's "S + x % YCB" rows, THOR2 Tables I–II) and the YCB name
aliases shared with the OCID reader.

The layout of real YCB captures is not fixed by any source ([I] in datasets.md), so thor2exp defines a manifest::

    <root>/manifest.yaml
    format: thor2exp.ycb-real
    version: 1
    depth_units_per_m: 1000                 # optional (default 1000: uint16 millimetres)
    intrinsics: {fx: .., fy: .., cx: .., cy: .., width: .., height: ..}   # optional default for every image
    objects:
      - name: 025_mug                       # unique object id
        class: mug                          # dataset class name (aliased to the model classes); default: name
        intrinsics: {...}                   # optional per-object override
        images:
          - rgb: 025_mug/NP1_0.png          # required, relative to root
            depth: 025_mug/NP1_0_depth.png  # optional uint16 depth
            mask: 025_mug/NP1_0_mask.png    # optional object mask (non-zero = object); default: the whole image
            id: NP1_0                       # optional (default: rgb file stem); unique within the object
            intrinsics: {...}               # optional per-image override (crops shift cx, cy)

Each image becomes a :class:`~thor2exp.data.frames.Frame` with one instance (id 1). Without intrinsics anywhere,
a nominal 60° horizontal-FOV camera is used and the frame is tagged ``intrinsics_nominal: true``.
:func:`select_fraction` picks the seeded x % subset per object (nested: the 20 % subset is inside the 50 % one
for the same seed).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, DatasetError, EmptyMask, ObjectSkip, UnknownClass
from ..hashing import stable_hash
from .frames import ClassMap, Frame, FrameDecodeError, FrameReader
from .imageio import read_depth_m, read_mask, read_rgb, read_yaml
from .uwis import UWIS_CLASSES

__all__ = ["YCB_MANIFEST_FORMAT", "YCB_TO_UWIS_ALIASES", "default_aliases", "select_fraction", "YCBImage",
           "YCBRealReader"]

YCB_MANIFEST_FORMAT = "thor2exp.ycb-real"

#: YCB object / mesh names (without the ``NNN_`` prefix, which :class:`ClassMap` strips) -> UW-IS class names,
#: for the names that differ (spec Appendix A). Identical names need no alias.
YCB_TO_UWIS_ALIASES: dict[str, str] = {
    "phillips_screwdriver": "screw_driver",
    "flat_screwdriver": "screw_driver",
    "tomato_soup_can": "tomato_soup",
    "foam_brick_new": "foam_brick",
    "gelatin_box_new": "gelatin_box",
    "extra_large_clamp": "clamp",
    "large_clamp": "clamp",
    "pitcher": "pitcher_base",
}


def default_aliases(classes: Sequence[str]) -> dict[str, str]:
    """:data:`YCB_TO_UWIS_ALIASES` limited to the aliases whose target is one of ``classes``."""
    cs = set(classes)
    return {k: v for k, v in YCB_TO_UWIS_ALIASES.items() if v in cs}


def select_fraction(ids_by_group: Mapping[str, Sequence[str]], fraction: float, seed: int) -> dict[str, list[str]]:
    """Seeded x % subset of every group (object): ``round_half_up(fraction * n)`` ids, at least 1 when
    ``fraction > 0``, chosen by a per-group permutation seeded with (seed, stable hash of the group name).

    The result lists keep the input order. For one seed the subsets are nested in ``fraction``.
    """
    if not 0.0 <= float(fraction) <= 1.0:
        raise ConfigError(f"fraction: {fraction!r} must lie in [0, 1] (e.g. 0.2 for the 'S + 20 % YCB' rows)")
    out: dict[str, list[str]] = {}
    for group, ids in ids_by_group.items():
        ids = list(ids)
        n = len(ids)
        k = int(math.floor(float(fraction) * n + 0.5))
        if fraction > 0 and n > 0:
            k = max(1, k)
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(stable_hash("ycb-subset", group)[:8], 16)])
        keep = set(rng.permutation(n)[:k].tolist())
        out[group] = [i for j, i in enumerate(ids) if j in keep]
    return out


class YCBImage:
    """One manifest entry (resolved paths)."""

    __slots__ = ("object", "class_name", "image_id", "rgb", "depth", "mask", "intrinsics")

    def __init__(self, obj: str, class_name: str, image_id: str, rgb: Path, depth: Path | None, mask: Path | None,
                 intrinsics: Intrinsics | None):
        self.object, self.class_name, self.image_id = obj, class_name, image_id
        self.rgb, self.depth, self.mask, self.intrinsics = rgb, depth, mask, intrinsics


_TOP_KEYS = ("format", "version", "depth_units_per_m", "intrinsics", "objects")
_OBJ_KEYS = ("name", "class", "intrinsics", "images")
_IMG_KEYS = ("rgb", "depth", "mask", "id", "intrinsics")


class YCBRealReader(FrameReader):
    """Real YCB RGB-D images listed by ``manifest.yaml``.

    Parameters
    ----------
    root: folder holding the manifest; image paths are relative to it.
    manifest: manifest file name (or path relative to ``root``).
    classes, aliases, ignored: the model's classes (default the 17 UW-IS classes), dataset-name aliases (default
        :func:`default_aliases`), names to ignore.
    fraction, seed: the seeded x % subset per object (:func:`select_fraction`); 1.0 = every image.
    objects: limit to these object names (manifest ``name``).
    strict: raise on corrupt images, empty masks, unknown classes instead of counting them.
    """

    dataset = "ycb_real"

    def __init__(self, root: str | Path, manifest: str = "manifest.yaml", classes: Sequence[str] | None = None,
                 aliases: Mapping[str, str] | None = None, ignored: Sequence[str] = (), fraction: float = 1.0,
                 seed: int = 0, objects: Sequence[str] | None = None, strict: bool = False):
        classes = tuple(classes) if classes is not None else UWIS_CLASSES
        self.class_map = ClassMap(classes, default_aliases(classes) if aliases is None else dict(aliases),
                                  tuple(ignored))
        self.manifest_name = str(manifest)
        self.fraction = float(fraction)
        self.seed = int(seed)
        if not 0.0 <= self.fraction <= 1.0:
            raise ConfigError(f"fraction: {fraction!r} must lie in [0, 1]")
        self._objects_filter = None if objects is None else ([objects] if isinstance(objects, str) else list(objects))
        self._images: dict[str, YCBImage] = {}
        super().__init__(root, strict=strict)

    @property
    def classes(self) -> tuple[str, ...]:
        return self.class_map.classes

    def _intr(self, value: Any, path: Path, where: str) -> Intrinsics | None:
        if value is None:
            return None
        if not isinstance(value, dict):
            raise DatasetError(path, f"{where}.intrinsics must be a mapping fx, fy, cx, cy, width, height")
        try:
            return Intrinsics.from_dict(value)
        except (ConfigError, TypeError, ValueError) as e:
            raise DatasetError(path, f"{where}.intrinsics is invalid: {e}") from None

    def _scan(self) -> list[str]:
        path = self.root / self.manifest_name
        if not path.is_file():
            raise DatasetError(path, "missing; expected the YCB image manifest (format thor2exp.ycb-real, see "
                                     "docs/datasets.md)")
        meta = read_yaml(path, error=DatasetError)
        if not isinstance(meta, dict):
            raise DatasetError(path, f"expected a mapping with keys {list(_TOP_KEYS)}")
        bad = sorted(set(meta) - set(_TOP_KEYS))
        if bad:
            raise DatasetError(path, f"unknown key(s) {bad}; allowed: {list(_TOP_KEYS)}")
        if meta.get("format", YCB_MANIFEST_FORMAT) != YCB_MANIFEST_FORMAT:
            raise DatasetError(path, f"`format` is {meta.get('format')!r}; expected {YCB_MANIFEST_FORMAT!r}")
        if meta.get("version", 1) != 1:
            raise DatasetError(path, f"`version` is {meta.get('version')!r}; this reader reads version 1")
        scale = meta.get("depth_units_per_m", 1000)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
            raise DatasetError(path, f"`depth_units_per_m` is {scale!r}; expected a positive number")
        self.depth_units_per_m = float(scale)
        top_intr = self._intr(meta.get("intrinsics"), path, "manifest")
        objs = meta.get("objects")
        if not isinstance(objs, list) or not objs:
            raise DatasetError(path, "`objects` must be a non-empty list of {name, class, images}")
        by_obj: dict[str, list[str]] = {}
        images: dict[str, YCBImage] = {}
        for i, o in enumerate(objs):
            where = f"objects[{i}]"
            if not isinstance(o, dict) or "name" not in o or "images" not in o:
                raise DatasetError(path, f"{where} must be a mapping with `name` and `images`")
            bad = sorted(set(o) - set(_OBJ_KEYS))
            if bad:
                raise DatasetError(path, f"{where}: unknown key(s) {bad}; allowed: {list(_OBJ_KEYS)}")
            name = str(o["name"])
            if name in by_obj:
                raise DatasetError(path, f"{where}: object name {name!r} appears twice")
            if "/" in name:
                raise DatasetError(path, f"{where}: object name {name!r} must not contain '/'")
            cls = str(o.get("class", name))
            obj_intr = self._intr(o.get("intrinsics"), path, where) or top_intr
            imgs = o["images"]
            if not isinstance(imgs, list) or not imgs:
                raise DatasetError(path, f"{where} ({name}): `images` must be a non-empty list")
            ids: list[str] = []
            for j, e in enumerate(imgs):
                w = f"{where}.images[{j}]"
                if isinstance(e, str):
                    e = {"rgb": e}
                if not isinstance(e, dict) or "rgb" not in e:
                    raise DatasetError(path, f"{w} must be a mapping with at least `rgb`")
                bad = sorted(set(e) - set(_IMG_KEYS))
                if bad:
                    raise DatasetError(path, f"{w}: unknown key(s) {bad}; allowed: {list(_IMG_KEYS)}")
                files = {}
                for key in ("rgb", "depth", "mask"):
                    if e.get(key) is None:
                        files[key] = None
                        continue
                    rel = Path(str(e[key]))
                    if rel.is_absolute() or ".." in rel.parts:
                        raise DatasetError(path, f"{w}.{key} = {str(rel)!r}: paths must be relative to the "
                                                 f"manifest's folder and stay inside it")
                    p = self.root / rel
                    if not p.is_file():
                        raise DatasetError(p, f"missing {key} file listed in {path.name} ({w}, object {name!r})")
                    files[key] = p
                image_id = str(e.get("id", Path(str(e["rgb"])).stem))
                if "/" in image_id or image_id in ids:
                    raise DatasetError(path, f"{w}: image id {image_id!r} is repeated or contains '/'")
                ids.append(image_id)
                fid = f"{name}/{image_id}"
                images[fid] = YCBImage(name, cls, image_id, files["rgb"], files["depth"], files["mask"],
                                       self._intr(e.get("intrinsics"), path, w) or obj_intr)
            by_obj[name] = ids
        if self._objects_filter is not None:
            unknown = [n for n in self._objects_filter if n not in by_obj]
            if unknown:
                raise ConfigError(f"objects: {unknown} are not in {path}; choose from {list(by_obj)}")
            by_obj = {n: by_obj[n] for n in self._objects_filter}
        chosen = select_fraction(by_obj, self.fraction, self.seed)
        self._images = {}
        out: list[str] = []
        for name in sorted(chosen):
            for image_id in sorted(chosen[name]):
                fid = f"{name}/{image_id}"
                self._images[fid] = images[fid]
                out.append(fid)
        return out

    def _frame_files(self, frame_id: str) -> list[Path]:
        im = self._images[frame_id]
        return [p for p in (im.rgb, im.depth, im.mask) if p is not None]

    def _extra_files(self) -> list[Path]:
        return [self.root / self.manifest_name]

    def _load(self, frame_id: str) -> Frame:
        im = self._images[frame_id]
        rgb = read_rgb(im.rgb)
        H, W = rgb.shape[:2]
        nominal = im.intrinsics is None
        intr = Intrinsics.from_hfov(W, H, 60.0) if nominal else im.intrinsics
        if (intr.height, intr.width) != (H, W):
            raise FrameDecodeError(im.rgb, f"image is {W}x{H}; its intrinsics say {intr.width}x{intr.height} "
                                           f"(give per-image intrinsics for crops)")
        if im.depth is not None:
            depth = read_depth_m(im.depth, units_per_m=self.depth_units_per_m, shape=(H, W))
        else:
            depth = np.zeros((H, W), dtype=np.float32)
        mask = read_mask(im.mask, shape=(H, W)) if im.mask is not None else np.ones((H, W), dtype=bool)
        labels = mask.astype(np.int32)
        skipped: list[ObjectSkip] = []
        instances: dict[int, str] = {}
        ignored: dict[int, str] = {}
        ctx = dict(frame=frame_id, object=im.object)
        try:
            cls = self.class_map.resolve(im.class_name)
        except UnknownClass:
            self._object_skip(UnknownClass(f"class {im.class_name!r} of object {im.object!r} is not a model class or "
                                           f"an alias; add it to `aliases`", name=im.class_name, **ctx),
                              self.root / self.manifest_name, skipped)
            cls = False
        if cls is None:
            ignored[1] = im.class_name
        elif cls:
            if not mask.any():
                self._object_skip(EmptyMask(f"mask of {frame_id} selects no pixel", **ctx), im.mask or im.rgb, skipped)
            else:
                instances[1] = cls
        tags = {"dataset": self.dataset, "object": im.object, "image": im.image_id, "intrinsics_nominal": nominal,
                "has_depth": im.depth is not None}
        return Frame(rgb=rgb, depth_m=depth, labels=labels, intrinsics=intr, instances=instances, frame_id=frame_id,
                     tags=tags, ignored=ignored, source_names={1: im.class_name}, skipped=tuple(skipped))
