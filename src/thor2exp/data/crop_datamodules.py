"""Lightning DataModules over the crop cache (:mod:`thor2exp.data.crops`).

* :class:`CropDataModule`: training crops of one view set with the descriptor DataModules' split
  (:class:`~thor2exp.data.library.SplitParams`, same seed -> same split function) plus, optionally, the real
  YCB crops (``real``: a ``conf/dataset/ycb_real.yaml`` mapping; its ``fraction`` / ``seed`` give the
  "S + x % YCB" subset), which all go to the training side.
* :class:`CropEvalDataModule`: the evaluated objects of a frame dataset with their crops and records.

Kept apart from the stages, which import no Lightning (seconds): cache worker processes unpickle the stages only.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import lightning as L
import numpy as np

from ..config import build_params, to_plain
from ..errors import ConfigError
from .crops import CropDataset, CropEvalDataset, CropRecord, FrameCropStage, SyntheticCropStage, crop_params

__all__ = ["CropDataModule", "CropEvalDataModule"]


def _prepare(stage, cache_dir, workers, progress):
    from .. import cache as cache_mod
    from .preparing import check_strict

    report = cache_mod.prepare(stage, cache_dir, workers=workers, progress=progress)
    check_strict(stage, report.path)
    return report


class CropDataModule(L.LightningDataModule):
    """ViT training crops (module docstring).

    Parameters (plain values; ``save_hyperparameters``)
    ----------
    root: the synthetic view library. cache_dir: the cache folder (crop entries live beside descriptor ones).
    view_set: ``front`` | ``side`` | ``top`` | ``all`` (default ``all``: the ViT sees every rendered view).
    crops: CropParams fields. split: SplitParams fields (the descriptor DataModules' split; same seed -> same
    split function over this module's view order: objects in class order, then polar, then azimuth).
    real: a YCB real-image dataset config (``conf/dataset/ycb_real.yaml``) whose crops join the training side,
    or None (synthetic only). objects: library object names (default all).
    batch_size, num_workers, shuffle_seed, prepare_workers, progress, strict: as the descriptor DataModules.

    After ``setup()``: ``train_set``, ``val_set`` (:class:`CropDataset`), ``class_names``, ``n_classes``,
    :meth:`summary`.
    """

    def __init__(self, root: str, cache_dir: str, view_set: str = "all", crops: Mapping[str, Any] | None = None,
                 split: Mapping[str, Any] | None = None, real: Mapping[str, Any] | None = None,
                 objects: Sequence[str] | None = None, batch_size: int = 32, num_workers: int = 0,
                 shuffle_seed: int = 0, prepare_workers: int = 1, progress: bool = False, strict: bool = False):
        super().__init__()
        crops, split, real = to_plain(crops), to_plain(split), to_plain(real)
        self.save_hyperparameters()
        from .library import SplitParams
        from .viewsets import VIEW_SET_NAMES

        if view_set not in VIEW_SET_NAMES:
            raise ConfigError(f"view_set={view_set!r}: choose one of {list(VIEW_SET_NAMES)}")
        self.root, self.cache_dir, self.view_set = str(root), str(cache_dir), view_set
        self.crops = crop_params(crops)
        self.split = build_params(SplitParams, split, "split")
        self.real = None if real is None else dict(real)
        if self.real is not None and self.real.get("root") in (None, "", "???"):
            raise ConfigError("real.root: the YCB real-image runs need your YCB image manifest: set "
                              "real.root=/path/to/ycb_real (the folder holding manifest.yaml, format "
                              "thor2exp.ycb-real, docs/datasets.md)")
        self.objects = None if objects is None else [str(o) for o in objects]
        self.batch_size, self.num_workers, self.shuffle_seed = int(batch_size), int(num_workers), int(shuffle_seed)
        self.prepare_workers, self.progress, self.strict = int(prepare_workers), bool(progress), bool(strict)
        self.train_set: CropDataset | None = None

    def stages(self) -> list:
        out = [SyntheticCropStage(self.root, self.crops, self.objects, self.view_set, self.strict)]
        if self.real is not None:
            real = dict(self.real)
            if real.get("classes") is None:  # the real images are read with the library's classes
                real["classes"] = list(out[0].library().classes)
            out.append(FrameCropStage(real, self.crops, strict=self.strict))
        return out

    def prepare_data(self) -> None:
        self.prepare_reports = [_prepare(s, self.cache_dir, self.prepare_workers, self.progress)
                                for s in self.stages()]

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        from .. import cache as cache_mod
        from .library import split_library

        stages = self.stages()
        syn = cache_mod.load(stages[0], self.cache_dir)
        self.class_names = tuple(stages[0].library().classes)
        self.n_classes = len(self.class_names)
        labels = syn.small("class_id").astype(np.int64)
        if labels.size == 0:
            raise ConfigError(f"{syn.path}: no crops in view set {self.view_set!r}")
        tr, va = split_library(labels, syn.small("azimuth"), syn.small("polar"), self.split)
        sources = [(syn.array("rgb"), syn.array("normals"))]
        tr_index = np.stack([np.zeros_like(tr), tr], 1)
        tr_labels = labels[tr]
        self.entries = [syn]
        self.n_real = 0
        if self.real is not None:
            real = cache_mod.load(stages[1], self.cache_dir)
            names = list(stages[1].reader().classes)
            rl = real.small("class_id").astype(np.int64)
            # map the real reader's class ids onto the library's classes by name
            missing = sorted({names[i] for i in np.unique(rl)} - set(self.class_names))
            if missing:
                raise ConfigError(f"real: classes {missing} of the YCB images are not classes of the synthetic "
                                  f"library {list(self.class_names)}; set real.classes / real.aliases")
            rl = np.array([self.class_names.index(names[i]) for i in rl], dtype=np.int64)
            sources.append((real.array("rgb"), real.array("normals")))
            ri = np.arange(rl.size, dtype=np.int64)
            tr_index = np.concatenate([tr_index, np.stack([np.ones_like(ri), ri], 1)])
            tr_labels = np.concatenate([tr_labels, rl])
            self.entries.append(real)
            self.n_real = int(rl.size)
        self.train_set = CropDataset(sources, tr_index, tr_labels)
        self.val_set = CropDataset(sources[:1], np.stack([np.zeros_like(va), va], 1), labels[va])

    def train_dataloader(self):
        from .datamodules import make_dataloader

        return make_dataloader(self.train_set, self.batch_size, shuffle=True, seed=self.shuffle_seed,
                               num_workers=self.num_workers)

    def val_dataloader(self):
        from .datamodules import make_dataloader

        return make_dataloader(self.val_set, self.batch_size, num_workers=self.num_workers)

    def summary(self) -> dict[str, Any]:
        from .library import label_counts

        return {"view_set": self.view_set, "train": len(self.train_set), "val": len(self.val_set),
                "real": self.n_real, "train_per_class": label_counts(self.train_set.labels, self.n_classes),
                "caches": [str(e.path) for e in self.entries],
                "skipped": {str(e.path): e.skips.to_dict() for e in self.entries}}


class CropEvalDataModule(L.LightningDataModule):
    """The evaluated objects of a frame dataset (UW-IS, scenes, OCID) as crops. ``dataset``: its config
    mapping; ``classes``: the model's class names (a dataset class missing from them is an error at setup).
    After ``setup()``: ``records`` (:class:`CropRecord`), ``excluded`` (dicts with reason), ``skips``,
    ``dataset`` (:class:`CropEvalDataset`)."""

    def __init__(self, dataset: Mapping[str, Any], cache_dir: str, crops: Mapping[str, Any] | None = None,
                 batch_size: int = 64, num_workers: int = 0, prepare_workers: int = 1, progress: bool = False,
                 strict: bool = False, frames_per_unit: int | None = 64):
        super().__init__()
        dataset, crops = to_plain(dataset), to_plain(crops)
        self.save_hyperparameters()
        self.dataset_cfg, self.cache_dir = dict(dataset), str(cache_dir)
        self.crops = crop_params(crops)
        self.batch_size, self.num_workers = int(batch_size), int(num_workers)
        self.prepare_workers, self.progress, self.strict = int(prepare_workers), bool(progress), bool(strict)
        self.frames_per_unit = frames_per_unit
        self.dataset: CropEvalDataset | None = None

    def stage(self) -> FrameCropStage:
        return FrameCropStage(self.dataset_cfg, self.crops, strict=self.strict, frames_per_unit=self.frames_per_unit)

    def prepare_data(self) -> None:
        self.prepare_report = _prepare(self.stage(), self.cache_dir, self.prepare_workers, self.progress)

    def setup(self, stage: str | None = None) -> None:
        if self.dataset is not None:
            return
        from .. import cache as cache_mod

        st = self.stage()
        entry = cache_mod.load(st, self.cache_dir)
        self.entry = entry
        self.class_names = tuple(st.reader().classes)
        labels = entry.small("class_id").astype(np.int64)
        inst = entry.small("instance_id")
        records, excluded, row = [], [], 0
        for extra in entry.extras():
            tags = {f["frame_id"]: f["tags"] for f in extra["frames"]}
            for o in extra["objects"]:
                records.append(CropRecord(row, o["frame_id"], int(inst[row]), o["class_name"], int(labels[row]),
                                          tags[o["frame_id"]]))
                row += 1
            excluded.extend(extra["excluded"])
        if row != len(entry):
            raise ConfigError(f"{entry.path}: {len(entry)} crops but {row} records; delete the entry and prepare again")
        self.records, self.excluded, self.skips = records, excluded, entry.skips
        self.dataset = CropEvalDataset([(entry.array("rgb"), entry.array("normals"))],
                                       np.stack([np.zeros(row, np.int64), np.arange(row)], 1), labels)

    def test_dataloader(self):
        from .datamodules import make_dataloader

        return make_dataloader(self.dataset, self.batch_size, num_workers=self.num_workers)

    def predict_dataloader(self):
        return self.test_dataloader()
