"""Lightning DataModules over the descriptor cache: the M1 / M2 training libraries and the evaluation set.

``prepare_data()`` computes (the cache, :func:`thor2exp.cache.prepare`), ``setup()`` only loads
(memory-mapped). Constructors take plain values only (strings, numbers, mappings), so a checkpoint's
hyper-parameters rebuild the module without Hydra; parameter mappings are validated at construction
(a misspelt key raises :class:`~thor2exp.errors.ConfigError`).

* :class:`SyntheticLibraryDataModule`: one view set (front / side / top, spec §5.1) and one layer count L;
  batches ``(x, y)`` with x (B, D) float32 = X_L (spec §4.5 / A13 / A14) and y (B,) int64 class ids, a
  stratified train / validation split seeded apart from the training seed (spec §5.2).
* :class:`EvalDataModule`: every evaluated object of a frame dataset with its 7-layer descriptors, view facts,
  ground truth and condition tags (:class:`EvalRecord`), and the excluded objects with their reason
  (:class:`ExcludedObject`); batches are dicts (see :meth:`EvalDataModule.test_dataloader`).
* :func:`make_dataloader`: the one dataloader factory (batched gathers from the memory maps, seeded shuffling).

Vocabulary (the same in every module and config): ``features`` = ``tops`` (M1) | ``tops2`` (M2);
``descriptor`` = the descriptor parameters (``DescribeParams`` fields, the ``conf/descriptor/`` group);
``layers`` = L of X_L (1-based); ``n_layers`` = an object's true slice count. X_L is assembled by
:func:`thor2exp.descriptors.layer_features` only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import lightning as L
import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, Dataset, RandomSampler, SequentialSampler

from ..config import build_params
from ..geometry import ViewFacts
from ..errors import ConfigError, SkipCounter
from .. import cache as cache_mod
from ..cache import CacheEntry, ChunkedArray
from ..descriptors.features import FEATURES, feature_dim, layer_features
from .library import LibraryRows, SplitParams, label_counts, library_rows, split_library
from .preparing import check_strict, colornet_dir, colornet_params, describe_params, prepare_stage
from .stages import FrameDescriptorStage, SyntheticDescriptorStage

__all__ = [
    "make_dataloader",
    "DescriptorDataset",
    "EvalDataset",
    "EvalRecord",
    "ExcludedObject",
    "SyntheticLibraryDataModule",
    "EvalDataModule",
    "describe_params",
    "check_strict",
    "colornet_params",
    "prepare_stage",
]

SAMPLE_ORDERS = ("reference", "sorted")


# ----------------------------------------------------------------------------------------------------------
# Datasets and the dataloader factory
# ----------------------------------------------------------------------------------------------------------


def _batch_identity(batch: Any) -> Any:
    """collate_fn: the datasets below already return whole batches (``__getitems__``)."""
    return batch


def make_dataloader(dataset: Dataset, batch_size: int, *, shuffle: bool = False, seed: int = 0,
                    num_workers: int = 0, drop_last: bool = False,
                    generator_state: torch.Tensor | None = None) -> DataLoader:
    """The one dataloader factory.

    Batches are gathered in one call per batch (``dataset.__getitems__``), so a batch costs one fancy-index
    per memory-mapped unit file rather than one Python call per sample. ``shuffle`` draws a new permutation
    every epoch from a ``torch.Generator`` seeded with ``seed`` (identical across runs). The last partial
    batch is kept unless ``drop_last`` (THOR keeps it). ``generator_state`` (a ``torch.Generator.get_state()``)
    continues a shuffle sequence where it stopped (a resumed training: the epochs after the resume draw the
    permutations the uninterrupted run draws); the loader's generator is ``loader.batch_sampler.sampler.generator``.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"batch_size={batch_size!r}: must be a positive integer (THOR 32)")
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 0:
        raise ConfigError(f"num_workers={num_workers!r}: must be an integer >= 0")
    if shuffle:
        g = torch.Generator()
        g.manual_seed(int(seed))
        if generator_state is not None:
            g.set_state(generator_state)
        sampler = RandomSampler(dataset, generator=g)
    else:
        sampler = SequentialSampler(dataset)
    return DataLoader(dataset, batch_sampler=BatchSampler(sampler, batch_size, drop_last=drop_last),
                      collate_fn=_batch_identity, num_workers=num_workers, persistent_workers=num_workers > 0)


class DescriptorDataset(Dataset):
    """Training samples X_L of a cache entry: ``ds[i]`` -> (x (D,), y ()), ``ds.__getitems__(idx)`` -> (x (B, D), y (B,)).

    Parameters
    ----------
    images: (N, K, 32, 32) cached persistence images (memory-mapped :class:`ChunkedArray`, K = max_layers).
    rows: (n,) cache rows of this dataset's samples; labels: (n,) int64 class ids.
    layers: L (1-based); features: ``tops`` | ``tops2``; embeddings: (N, K, n_c, n_s) for ``tops2``.
    """

    def __init__(self, images: ChunkedArray, rows: np.ndarray, labels: np.ndarray, layers: int,
                 features: str = "tops", embeddings: ChunkedArray | None = None):
        if features == "tops2" and embeddings is None:
            raise ConfigError("features='tops2' needs a cache prepared with a colour network")
        self.images, self.embeddings = images, embeddings
        self.rows = np.asarray(rows, dtype=np.int64)
        self.labels = np.asarray(labels, dtype=np.int64)
        self.layers, self.features_kind = int(layers), features
        self._x: torch.Tensor | None = None  # preload(): every row's X_L, computed once

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    @property
    def dim(self) -> int:
        n_c, n_s = (self.embeddings.shape[2], self.embeddings.shape[3]) if self.embeddings is not None else (0, 0)
        return feature_dim(self.features_kind, self.layers, n_c, n_s, self.images.shape[2] * self.images.shape[3])

    def features(self, positions: np.ndarray) -> np.ndarray:
        """X_L rows for dataset positions (B,) -> (B, D) float32."""
        rows = self.rows[np.asarray(positions, dtype=np.int64)]
        emb = self.embeddings.take(rows) if (self.features_kind == "tops2") else None
        return layer_features(self.images.take(rows), self.layers, emb, self.features_kind)

    def preload(self, max_bytes: int = 1 << 30) -> bool:
        """Compute every row's X_L once and keep it in memory when it takes at most ``max_bytes`` (a batch is then
        one row gather instead of a gather from the memory maps plus padding and ``nan_to_num``; the values are the
        same bit for bit). Returns whether it did. Not for ``num_workers > 0`` loaders (the tensor would be copied
        to every worker)."""
        if self._x is None and len(self) * self.dim * 4 <= max_bytes:
            self._x = torch.from_numpy(self.features(np.arange(len(self))))
        return self._x is not None

    def __getitems__(self, positions: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        pos = np.asarray(positions, dtype=np.int64)
        if self._x is not None:
            return self._x[torch.from_numpy(pos)], torch.from_numpy(self.labels[pos])
        return torch.from_numpy(self.features(pos)), torch.from_numpy(self.labels[pos])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        x, y = self.__getitems__([int(i)])
        return x[0], y[0]


# ----------------------------------------------------------------------------------------------------------
# Training library
# ----------------------------------------------------------------------------------------------------------


class SyntheticLibraryDataModule(L.LightningDataModule):
    """M1 / M2 training data of one view set and layer count, from the synthetic view library.

    Parameters
    ----------
    root: the synthetic view library (docs/FORMATS.md).
    cache_dir: the descriptor cache folder (the colour network goes to ``<cache_dir>/colornet``).
    view_set: ``front`` | ``side`` | ``top`` (spec §5.1) or ``all``.
    layers: L, the number of layers of X_L (1-based; THOR 1..7).
    features: ``tops`` (M1, 1024·L inputs) or ``tops2`` (M2, L·(1024 + n_c·n_s) inputs, interleaved).
    descriptor: the ``descriptor`` config (DescribeParams fields); enters the cache key.
    colornet: the ``colornet`` config (ColorNetworkParams fields), or None. Required for ``tops2``. With a
        colour network, M1 and M2 share one cache entry (TOPS images are part of it).
    split: SplitParams fields (mode ``random`` | ``view_grouped``, val_fraction, seed, group sizes).
    sample_order: ``reference`` (CPython set order of the reference trainer, spec §5.2: needed for the
        reference split) or ``sorted``.
    objects: object names (default all, in class order).
    batch_size, num_workers, shuffle_seed: dataloader settings (never enter the cache key).
    prepare_workers, progress, strict: pre-computation settings (workers never enter the key).

    After ``setup()``: :attr:`n_classes`, :attr:`class_names`, :attr:`input_dim`, :attr:`train_set`,
    :attr:`val_set`, :attr:`rows` (the library), :meth:`summary`.
    """

    def __init__(self, root: str, cache_dir: str, view_set: str = "front", layers: int = 7,
                 features: str = "tops", descriptor: Mapping[str, Any] | None = None,
                 colornet: Mapping[str, Any] | None = None, split: Mapping[str, Any] | None = None,
                 sample_order: str = "reference", objects: Sequence[str] | None = None, batch_size: int = 32,
                 num_workers: int = 0, shuffle_seed: int = 0, prepare_workers: int = 1, progress: bool = False,
                 strict: bool = False):
        super().__init__()
        self.save_hyperparameters()
        if features not in FEATURES:
            raise ConfigError(f"features={features!r}: choose one of {list(FEATURES)}")
        if isinstance(layers, bool) or not isinstance(layers, int) or layers < 1:
            raise ConfigError(f"layers={layers!r}: must be a positive integer (THOR 1..7)")
        if sample_order not in SAMPLE_ORDERS:
            raise ConfigError(f"sample_order={sample_order!r}: choose one of {list(SAMPLE_ORDERS)}")
        from .viewsets import VIEW_SET_NAMES

        if view_set not in VIEW_SET_NAMES:
            raise ConfigError(f"view_set={view_set!r}: choose one of {list(VIEW_SET_NAMES)}")
        self.root, self.cache_dir = str(root), str(cache_dir)
        self.view_set, self.layers, self.features = view_set, int(layers), features
        self.descriptor = describe_params(descriptor)
        self.colornet = colornet_params(colornet)
        if features == "tops2" and self.colornet is None:
            raise ConfigError("features='tops2' needs a colour network: pass colornet={} (defaults) or its config")
        self.split = build_params(SplitParams, split, "split")
        self.sample_order = sample_order
        self.objects = None if objects is None else [str(o) for o in objects]
        self.batch_size, self.num_workers, self.shuffle_seed = batch_size, num_workers, int(shuffle_seed)
        self.prepare_workers, self.progress, self.strict = int(prepare_workers), bool(progress), bool(strict)
        self.entry: CacheEntry | None = None
        self.train_set: DescriptorDataset | None = None
        self.val_set: DescriptorDataset | None = None
        self._resume_shuffle: torch.Tensor | None = None
        self._shuffle_generator: torch.Generator | None = None

    def stage(self) -> SyntheticDescriptorStage:
        """The cache stage (all views of the library: the three training sets share one entry)."""
        return SyntheticDescriptorStage(self.root, self.descriptor, self.colornet, colornet_dir(self.cache_dir),
                                        objects=self.objects, view_set="all", strict=self.strict)

    def prepare_data(self) -> None:
        self.prepare_report = prepare_stage(self.stage(), self.cache_dir, workers=self.prepare_workers,
                                            progress=self.progress)

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        st = self.stage()
        self.entry = cache_mod.load(st, self.cache_dir)
        lib = st.library()
        meta = {k: self.entry.small(k) for k in ("class_id", "azimuth", "polar", "flip")}
        samples = [(lib.object(o).class_id, a, b, f)
                   for o, a, b, f in lib.sample_keys(self.view_set, self.objects, order=self.sample_order)]
        self.rows: LibraryRows = library_rows(samples, **meta)
        if len(self.rows) == 0:
            raise ConfigError(f"view set {self.view_set!r} has no described samples in {self.entry.path}")
        pos_tr, pos_va = split_library(self.rows.labels, meta["azimuth"][self.rows.rows],
                                       meta["polar"][self.rows.rows], self.split)
        self.class_names = tuple(lib.classes)
        self.n_classes = len(self.class_names)
        images = self.entry.array("images")
        emb = self.entry.array("embeddings") if "embeddings" in self.entry.array_names else None
        if self.features == "tops2" and emb is None:
            raise ConfigError(f"{self.entry.path} holds no colour embeddings; prepare it with a colour network")
        mk = lambda p: DescriptorDataset(images, self.rows.rows[p], self.rows.labels[p], self.layers,
                                         self.features, emb if self.features == "tops2" else None)
        self.train_set, self.val_set = mk(pos_tr), mk(pos_va)
        self.input_dim = self.train_set.dim

    def train_dataloader(self) -> DataLoader:
        loader = make_dataloader(self.train_set, self.batch_size, shuffle=True, seed=self.shuffle_seed,
                                 num_workers=self.num_workers, generator_state=self._resume_shuffle)
        self._resume_shuffle = None
        self._shuffle_generator = loader.batch_sampler.sampler.generator
        return loader

    def val_dataloader(self) -> DataLoader:
        return make_dataloader(self.val_set, self.batch_size, num_workers=self.num_workers)

    # A Lightning checkpoint records the shuffle generator of the last training loader (its state after the
    # epochs drawn so far); a fit resumed from it makes its loader continue from that state. Every other fit
    # starts from ``shuffle_seed`` (one DataModule serves several fits with group=false).
    def state_dict(self) -> dict[str, Any]:
        g = getattr(self, "_shuffle_generator", None)
        return {} if g is None else {"shuffle_generator": g.get_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._resume_shuffle = state_dict.get("shuffle_generator")

    def summary(self) -> dict[str, Any]:
        """Counts of the assembled library: samples, missing (skipped) samples, per-class train/val counts."""
        return {"view_set": self.view_set, "layers": self.layers, "features": self.features,
                "input_dim": self.input_dim, "samples": len(self.rows), "expected": self.rows.n_expected,
                "missing": len(self.rows.missing), "train": label_counts(self.train_set.labels, self.n_classes),
                "val": label_counts(self.val_set.labels, self.n_classes), "cache": str(self.entry.path),
                "skipped_views": self.entry.skips.to_dict()}


# ----------------------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalRecord:
    """One evaluated object (ground truth + facts; its descriptors are row :attr:`index` of the module's arrays).

    tags: the frame's conditions (``dataset``; UW-IS ``video, environment, light, occlusion,
    occlusion_level, category``; OCID ``subset, location, camera, ...``). view: the geometry stage's
    :class:`~thor2exp.geometry.ViewFacts` (return code, model sets, face areas, the layers L to use), or None.
    n_layers: the object's true slice count.
    """

    index: int
    frame_id: str
    instance_id: int
    class_name: str
    class_id: int
    n_layers: int
    need_to_flip: bool
    tags: Mapping[str, Any]
    view: ViewFacts | None


@dataclass(frozen=True)
class ExcludedObject:
    """An object that has no descriptor, and why (``reason`` = an ObjectSkip reason code).

    ``instance_id`` / ``class_name`` are None when unknown (an undecodable frame counts ``count`` objects).
    """

    frame_id: str
    instance_id: int | None
    class_name: str | None
    reason: str
    message: str
    count: int
    tags: Mapping[str, Any]


class EvalDataset(Dataset):
    """Evaluation batches: dict ``index`` (B,) int64, ``y`` (B,) int64, ``tops`` (B, 1024·L) float32 and, with
    a colour network, ``tops2`` (B, L·(1024 + n_c·n_s)) float32."""

    def __init__(self, images: ChunkedArray, embeddings: ChunkedArray | None, labels: np.ndarray, layers: int = 7):
        self.images, self.embeddings = images, embeddings
        self.labels = np.asarray(labels, dtype=np.int64)
        self.layers = int(layers)

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def __getitems__(self, positions: Sequence[int]) -> dict[str, torch.Tensor]:
        pos = np.asarray(positions, dtype=np.int64)
        imgs = self.images.take(pos)
        out = {"index": torch.from_numpy(pos.copy()), "y": torch.from_numpy(self.labels[pos]),
               "tops": torch.from_numpy(layer_features(imgs, self.layers, None, "tops"))}
        if self.embeddings is not None:
            out["tops2"] = torch.from_numpy(layer_features(imgs, self.layers, self.embeddings.take(pos), "tops2"))
        return out

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([int(i)]).items()}


class EvalDataModule(L.LightningDataModule):
    """The evaluation objects of a frame dataset (UW-IS Occluded, generated scenes, OCID).

    Parameters
    ----------
    dataset: the dataset config (as ``conf/dataset/<name>.yaml``; read by ``thor2exp.data.open_reader``).
    cache_dir: the descriptor cache folder.
    descriptor, colornet: as :class:`SyntheticLibraryDataModule` (colornet None -> TOPS only).
    layers: L of the evaluated descriptors (THOR: always 7; models with L' layers use the first L').
    batch_size, num_workers, prepare_workers, progress, strict: as :class:`SyntheticLibraryDataModule`.
    frames_per_unit: frames per cache work unit (a longer video / sequence is split); None = one per video.

    After ``setup()``: :attr:`records` (list of :class:`EvalRecord`, in dataset order), :attr:`excluded`
    (list of :class:`ExcludedObject`), :attr:`skips` (SkipCounter), :attr:`class_names`, :attr:`dataset`
    (:class:`EvalDataset`), :meth:`features`.
    """

    def __init__(self, dataset: Mapping[str, Any], cache_dir: str, descriptor: Mapping[str, Any] | None = None,
                 colornet: Mapping[str, Any] | None = None, layers: int = 7, batch_size: int = 256,
                 num_workers: int = 0, prepare_workers: int = 1, progress: bool = False, strict: bool = False,
                 frames_per_unit: int | None = 64):
        super().__init__()
        self.save_hyperparameters()
        from ..config import to_plain

        self.dataset_cfg = dict(to_plain(dataset))
        self.cache_dir = str(cache_dir)
        self.descriptor = describe_params(descriptor)
        self.colornet = colornet_params(colornet)
        if isinstance(layers, bool) or not isinstance(layers, int) or layers < 1:
            raise ConfigError(f"layers={layers!r}: must be a positive integer (THOR 7)")
        self.layers, self.batch_size, self.num_workers = int(layers), batch_size, num_workers
        self.prepare_workers, self.progress, self.strict = int(prepare_workers), bool(progress), bool(strict)
        self.frames_per_unit = frames_per_unit
        self.entry: CacheEntry | None = None
        self.dataset: EvalDataset | None = None

    def stage(self) -> FrameDescriptorStage:
        return FrameDescriptorStage(self.dataset_cfg, self.descriptor, self.colornet, colornet_dir(self.cache_dir),
                                    strict=self.strict, frames_per_unit=self.frames_per_unit)

    def prepare_data(self) -> None:
        self.prepare_report = prepare_stage(self.stage(), self.cache_dir, workers=self.prepare_workers,
                                            progress=self.progress)

    def setup(self, stage: str | None = None) -> None:
        if self.dataset is not None:
            return
        st = self.stage()
        self.entry = cache_mod.load(st, self.cache_dir)
        self.class_names = tuple(st.reader().classes)
        labels = self.entry.small("class_id").astype(np.int64)
        n_layers = self.entry.small("n_layers")
        flip = self.entry.small("need_to_flip")
        inst = self.entry.small("instance_id")
        records: list[EvalRecord] = []
        excluded: list[ExcludedObject] = []
        row = 0
        for extra in self.entry.extras():
            frames = extra["frames"]
            by_id = {f["frame_id"]: f for f in frames}
            for obj in extra["objects"]:
                tags = by_id[obj["frame_id"]]["tags"]
                records.append(EvalRecord(index=row, frame_id=obj["frame_id"], instance_id=int(inst[row]),
                                          class_name=obj["class_name"], class_id=int(labels[row]),
                                          n_layers=int(n_layers[row]), need_to_flip=bool(flip[row]), tags=tags,
                                          view=None if obj["view"] is None else ViewFacts.from_dict(obj["view"])))
                row += 1
            for ex in extra["excluded"]:
                excluded.append(ExcludedObject(frame_id=ex["frame_id"], instance_id=ex["instance_id"],
                                               class_name=ex["class_name"], reason=ex["reason"],
                                               message=ex["message"], count=int(ex.get("count", 1)),
                                               tags=ex.get("tags", {})))
        if row != len(self.entry):
            raise ConfigError(f"{self.entry.path}: {len(self.entry)} descriptor rows but {row} object records; "
                              f"the entry is inconsistent, delete it and run prepare_data again")
        self.records, self.excluded = records, excluded
        self.skips: SkipCounter = self.entry.skips
        emb = self.entry.array("embeddings") if "embeddings" in self.entry.array_names else None
        self.dataset = EvalDataset(self.entry.array("images"), emb, labels, self.layers)

    def features(self, features: str = "tops", layers: int | None = None, rows: np.ndarray | None = None
                 ) -> np.ndarray:
        """(n, D) float32 descriptors of ``rows`` (default all objects): X_L of spec §4.5 / A13 with
        ``features`` = ``tops`` | ``tops2`` and L = ``layers`` (default the module's)."""
        rows = np.arange(len(self.records)) if rows is None else np.asarray(rows, dtype=np.int64)
        emb = self.dataset.embeddings.take(rows) if features == "tops2" and self.dataset.embeddings is not None \
            else None
        return layer_features(self.dataset.images.take(rows), layers or self.layers, emb, features)

    def test_dataloader(self) -> DataLoader:
        """Batches: dict with ``index``, ``y``, ``tops`` and (with a colour network) ``tops2``; dataset order."""
        return make_dataloader(self.dataset, self.batch_size, num_workers=self.num_workers)

    def predict_dataloader(self) -> DataLoader:
        return self.test_dataloader()

    def summary(self) -> dict[str, Any]:
        by_reason: dict[str, int] = {}
        for ex in self.excluded:
            by_reason[ex.reason] = by_reason.get(ex.reason, 0) + ex.count
        return {"objects": len(self.records), "excluded": sum(e.count for e in self.excluded),
                "excluded_by_reason": dict(sorted(by_reason.items())), "cache": str(self.entry.path)}
