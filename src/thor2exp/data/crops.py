"""Object crops (RGB + surface normals, :mod:`thor2exp.geometry.crops`) for the ViT baseline, cached through
:mod:`thor2exp.cache`, their datasets and the model input's normalisation.

Decoding a frame (three PNGs) and computing its normals costs far more than reading a cached crop, and a ViT
reads every crop once per epoch, so crops are computed once per (data, crop parameters) and memory-mapped
(``uint8``, 2 · 224 · 224 · 3 = 301 kB per object).

* :class:`SyntheticCropStage` (``vit_crops_synthetic``): every view of the synthetic view library; the object
  mask is depth > 0. Unit = one object × one polar angle (as the descriptor stage). Arrays ``rgb``, ``normals``
  (n, S, S, 3) uint8, ``class_id`` int16, ``azimuth`` int16, ``polar`` int16, ``box`` (n, 3) int32
  (top, left, side).
* :class:`FrameCropStage` (``vit_crops_frames``): every evaluated instance of a frame dataset read by the existing
  readers (UW-IS Occluded / generated scenes, OCID, the YCB real-image manifest). Unit = one video / sequence /
  YCB object, or batches of ``frames_per_unit`` of its frames. Arrays ``rgb``, ``normals``, ``class_id``,
  ``instance_id`` int32, ``frame_index`` int32, ``box``; ``extra`` holds the frames (ids, tags), objects and
  excluded objects with their reasons (empty masks, unknown classes, corrupt files), as the descriptor stage.
* The Lightning DataModules over these stages are in :mod:`.crop_datamodules` (``CropDataModule``: training crops
  of one view set with the descriptor DataModules' split, plus optionally the real YCB crops;
  ``CropEvalDataModule``: the evaluated objects of a frame dataset with their crops and records).

Batches (:class:`CropDataset`, :class:`CropEvalDataset`): ``(rgb (B, 3, S, S), normals (B, 3, S, S), y (B,))``
float32 ImageNet-normalised (training) and dicts ``index, y, rgb, normals`` (evaluation). Model input:
:func:`to_tensor` turns (B, S, S, 3) uint8 crops into (B, 3, S, S) float32 with the ImageNet mean / std
normalisation (the statistics timm's ``vit_*_patch16_224`` weights were trained with), for RGB and normals; the
ViT's ``predict_crops`` uses it too.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..cache import KeyInputs, UnitResult
from ..config import build_params, to_plain
from ..errors import ConfigError, CorruptInput, ObjectSkip, SkipCounter
from ..hashing import file_manifest
from ..geometry.crops import CropParams, make_crop
from .stages import FrameUnits, iter_unit_frames, plain_values, resolved_dataset_config

__all__ = ["SyntheticCropStage", "FrameCropStage", "crop_params", "CropDataset", "CropEvalDataset", "CropRecord",
           "CROP_STAGE_VERSION", "IMAGENET_MEAN", "IMAGENET_STD", "to_tensor"]

#: Bump when the crop computation changes (normals, box geometry, resizing): it enters the cache keys.
CROP_STAGE_VERSION = 1

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def crop_params(crops: Mapping[str, Any] | CropParams | None) -> CropParams:
    """:class:`CropParams` from the ``crops`` config mapping (strict: a wrong key names itself)."""
    return build_params(CropParams, crops, "crops")


def _arrays(crops: list, size: int, meta: dict[str, tuple[list, Any]]) -> dict[str, np.ndarray]:
    n = len(crops)
    out = {"rgb": np.stack([c.rgb for c in crops]) if n else np.zeros((0, size, size, 3), np.uint8),
           "normals": np.stack([c.normals for c in crops]) if n else np.zeros((0, size, size, 3), np.uint8),
           "box": np.array([[c.box.top, c.box.left, c.box.side] for c in crops], dtype=np.int32).reshape(n, 3)}
    for k, (vals, dt) in meta.items():
        out[k] = np.array(vals, dtype=dt).reshape(n)
    return out


class _Lazy:
    _lazy_fields = ("_lib", "_reader", "_units_cache")

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._lazy_fields}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)


class SyntheticCropStage(_Lazy):
    """Crops of the synthetic view library (module docstring). ``root``: the library; ``crops``: CropParams;
    ``objects``: names (default all); ``view_set``: the views to crop (default ``all``); ``strict``: a corrupt
    view file raises instead of being counted."""

    name = "vit_crops_synthetic"
    version = CROP_STAGE_VERSION
    strict_reasons = ("corrupt_input",)

    def __init__(self, root: str | Path, crops: CropParams, objects: Sequence[str] | None = None,
                 view_set: str = "all", strict: bool = False):
        self.root, self.crops, self.view_set, self.strict = str(root), crops, str(view_set), bool(strict)
        self.objects = None if objects is None else tuple([objects] if isinstance(objects, str) else objects)

    def library(self):
        if getattr(self, "_lib", None) is None:
            from .synthetic import SyntheticLibrary

            self._lib = SyntheticLibrary(self.root)
        return self._lib

    def _objects(self):
        lib = self.library()
        return lib.objects if self.objects is None else tuple(lib.object(n) for n in self.objects)

    def key_inputs(self) -> KeyInputs:
        from .synthetic import view_paths

        lib, root = self.library(), Path(self.root)
        vs = lib.view_set(self.view_set)
        per_unit = {}
        for o in self._objects():
            for b in sorted(vs.polars):
                files = [p for a in sorted(vs.azimuths) for p in view_paths(root, o.name, a, b)]
                per_unit[f"o{o.class_id:03d}_p{b:03d}"] = file_manifest([f for f in files if f.is_file()], root=root)
        config = {"crops": self.crops, "objects": [o.name for o in self._objects()], "view_set": self.view_set}
        return KeyInputs(config=config, shared_inputs=file_manifest([root / "library.json"], root=root),
                         unit_inputs=per_unit)

    def units(self) -> list[str]:
        polars = sorted(self.library().view_set(self.view_set).polars)
        return [f"o{o.class_id:03d}_p{b:03d}" for o in self._objects() for b in polars]

    def compute(self, unit: str) -> UnitResult:
        from .frames import FrameDecodeError

        m = re.fullmatch(r"o(\d+)_p(\d+)", unit)
        if not m:
            raise ConfigError(f"synthetic crop stage: malformed unit name {unit!r}")
        lib = self.library()
        obj, polar = lib.objects[int(m.group(1))], int(m.group(2))
        skips, excluded, crops = SkipCounter(), [], []
        cid, az, po = [], [], []
        for a in sorted(lib.view_set(self.view_set).azimuths):
            try:
                view = lib.load_view(obj.name, a, polar)
                crop = make_crop(view.rgb, view.depth_m, view.mask, view.intrinsics, self.crops)
            except (FrameDecodeError, ObjectSkip) as e:
                if isinstance(e, FrameDecodeError) and self.strict:
                    raise
                skip = e if isinstance(e, ObjectSkip) else CorruptInput(str(e), object=obj.name)
                skips.add(skip, object=obj.name)
                excluded.append({"object": obj.name, "azimuth": a, "polar": polar, "reason": skip.reason,
                                 "message": str(e), "file": getattr(e, "path", None)})
                continue
            crops.append(crop)
            cid.append(obj.class_id), az.append(a), po.append(polar)
        arrays = _arrays(crops, self.crops.size, {"class_id": (cid, np.int16), "azimuth": (az, np.int16),
                                                  "polar": (po, np.int16)})
        return UnitResult(arrays=arrays, skips=skips, extra={"object": obj.name, "polar": polar,
                                                             "excluded": excluded})


class FrameCropStage(FrameUnits, _Lazy):
    """Crops of every evaluated instance of a frame dataset (module docstring).

    dataset: the dataset config (plain mapping as ``conf/dataset/<name>.yaml``); crops: CropParams; strict:
    corrupt frames / empty masks / unknown classes raise instead of being counted; frames_per_unit: as
    :class:`~thor2exp.data.stages.FrameDescriptorStage`.
    """

    name = "vit_crops_frames"
    unit_label = "frame crop stage"
    other_datasets = "the synthetic view library uses SyntheticCropStage"
    version = CROP_STAGE_VERSION
    strict_reasons = ("corrupt_input", "empty_mask", "unknown_class")

    def __init__(self, dataset: Mapping[str, Any], crops: CropParams, strict: bool = False,
                 frames_per_unit: int | None = 64):
        self.dataset = plain_values(dict(to_plain(dataset)))
        self.crops, self.strict = crops, bool(strict)
        self.frames_per_unit = self.check_frames_per_unit(frames_per_unit)

    def key_inputs(self) -> KeyInputs:
        r = self.reader()
        config = {"dataset": resolved_dataset_config(self.dataset, r), "reader": type(r).__name__,
                  "classes": list(r.classes), "crops": self.crops}
        return KeyInputs(config=config, shared_inputs=r.shared_manifest(), unit_inputs=self.unit_manifests())

    def compute(self, unit: str) -> UnitResult:
        group, fids = self.unit_frames(unit)
        reader = self.reader()
        classes = list(reader.classes)
        skips = SkipCounter()
        crops, cid, inst, fidx = [], [], [], []
        frames, objects, excluded = [], [], []
        for fid, frame, tags in iter_unit_frames(reader, fids, skips, excluded, self.strict):
            fi = len(frames)
            frames.append({"frame_id": fid, "tags": tags})
            has_depth = tags.get("has_depth", True)
            depth = frame.depth_m if has_depth else None
            for iid in sorted(frame.instances):
                cname = frame.instances[iid]
                try:
                    crop = make_crop(frame.rgb, depth, frame.mask(iid), frame.intrinsics, self.crops)
                except ObjectSkip as e:
                    skips.add(e, dataset=tags.get("dataset", "?"))
                    excluded.append({"frame_id": fid, "instance_id": int(iid), "class_name": cname,
                                     "reason": e.reason, "count": 1, "message": str(e), "tags": tags, "file": None})
                    continue
                crops.append(crop)
                cid.append(classes.index(cname)), inst.append(int(iid)), fidx.append(fi)
                objects.append({"frame_id": fid, "instance_id": int(iid), "class_name": cname})
        arrays = _arrays(crops, self.crops.size, {"class_id": (cid, np.int16), "instance_id": (inst, np.int32),
                                                  "frame_index": (fidx, np.int32)})
        return UnitResult(arrays=arrays, skips=skips,
                          extra={"group": group, "frames": frames, "objects": objects, "excluded": excluded})


# ----------------------------------------------------------------------------------------------------------
# Datasets and DataModules
# ----------------------------------------------------------------------------------------------------------


class CropDataset:
    """Training crops: ``__getitems__(positions)`` -> (rgb (B, 3, S, S), normals (B, 3, S, S), y (B,)).

    ``sources``: list of (rgb, normals) array pairs (memory-mapped ``ChunkedArray`` or numpy); ``index``:
    (n, 2) int64 rows (source, row); ``labels`` (n,) int64."""

    def __init__(self, sources: Sequence[tuple[Any, Any]], index: np.ndarray, labels: np.ndarray):
        self.sources = list(sources)
        self.index = np.asarray(index, dtype=np.int64).reshape(-1, 2)
        self.labels = np.asarray(labels, dtype=np.int64)

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def images(self, positions: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """(B, S, S, 3) uint8 RGB and normal crops of ``positions``, in that order."""
        pos = np.asarray(positions, dtype=np.int64)
        idx = self.index[pos]
        rgb = normals = None
        for s, (ra, na) in enumerate(self.sources):
            sel = np.flatnonzero(idx[:, 0] == s)
            if sel.size == 0:
                continue
            rows = idx[sel, 1]
            # numpy arrays index by rows (ndarray.take would flatten); ChunkedArray gathers with .take
            r = ra[rows] if isinstance(ra, np.ndarray) else ra.take(rows)
            n = na[rows] if isinstance(na, np.ndarray) else na.take(rows)
            if rgb is None:
                rgb = np.empty((pos.size,) + r.shape[1:], np.uint8)
                normals = np.empty_like(rgb)
            rgb[sel], normals[sel] = r, n
        return rgb, normals

    def __getitems__(self, positions: Sequence[int]):
        import torch

        rgb, normals = self.images(positions)
        return to_tensor(rgb), to_tensor(normals), torch.from_numpy(self.labels[np.asarray(positions, np.int64)])

    def __getitem__(self, i: int):
        r, n, y = self.__getitems__([int(i)])
        return r[0], n[0], y[0]


@dataclass(frozen=True)
class CropRecord:
    """One evaluated object: row ``index`` of the crop arrays, its frame, instance, ground truth and tags."""

    index: int
    frame_id: str
    instance_id: int
    class_name: str
    class_id: int
    tags: Mapping[str, Any]


class CropEvalDataset(CropDataset):
    """Evaluation batches: dict ``index`` (B,), ``y`` (B,), ``rgb`` / ``normals`` (B, 3, S, S)."""

    def __getitems__(self, positions: Sequence[int]):
        import torch

        pos = np.asarray(positions, dtype=np.int64)
        rgb, normals, y = super().__getitems__(pos)
        return {"index": torch.from_numpy(pos.copy()), "y": y, "rgb": rgb, "normals": normals}

    def __getitem__(self, i: int):
        return {k: v[0] for k, v in self.__getitems__([int(i)]).items()}


def to_tensor(images: np.ndarray, mean=IMAGENET_MEAN, std=IMAGENET_STD):
    """(B, S, S, 3) or (S, S, 3) uint8 -> torch float32 (B, 3, S, S) / (3, S, S): (x / 255 − mean) / std."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(images))
    single = x.ndim == 3
    if single:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ConfigError(f"crops: expected (B, S, S, 3) uint8 images, got {tuple(x.shape)}")
    x = x.permute(0, 3, 1, 2).to(torch.float32).div_(255.0)
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    x = (x - m) / s
    return x[0] if single else x
