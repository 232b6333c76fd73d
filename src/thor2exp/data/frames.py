"""Frame records, the class-name mapping and the reader base class shared by every dataset reader.

A *frame* is one RGB-D image with its instance labels (UW-IS Occluded, OCID, our generated scenes, a YCB
real capture). Every reader turns its on-disk layout into the same :class:`Frame`, so the geometry stage
(spec §6.2) never knows which dataset it reads.

Conventions (docs/ARCHITECTURE.md, camera.py):

* ``rgb``      (H, W, 3) uint8, sRGB in R, G, B order (whatever the channel order on disk was);
* ``depth_m``  (H, W) float32 metres along the optical axis (z); 0 or NaN = invalid;
* ``labels``   (H, W) int32; 0 = not an object (background, floor, table, no depth), k > 0 = instance k;
* ``points``   (H, W, 3) float32 metres in the OpenCV camera frame, NaN = invalid, or ``None`` when the
  dataset has no organised cloud (then back-project ``depth_m`` with ``intrinsics``).

Lenient vs strict readers
-------------------------
Structural problems (a missing folder, a missing sibling file of a frame, a malformed root manifest) always
raise :class:`~thor2exp.errors.DatasetError` from ``verify()``, which every reader runs in its constructor.
Problems of one frame or one object are *counted* by a lenient reader (``strict=False``) and raised as
:class:`~thor2exp.errors.DatasetError` by a strict one:

* a frame file that cannot be decoded (corrupt PNG / YAML / PCD, wrong dtype or shape) ->
  :class:`FrameDecodeError` from :meth:`FrameReader.load`; ``frames()`` counts it as
  :class:`~thor2exp.errors.CorruptInput` once per annotated object of that frame (at least once) and skips the
  frame;
* an annotated instance with no pixel in the label image -> :class:`~thor2exp.errors.EmptyMask`;
* an instance whose class name is neither a model class, an alias of one, nor an ignored class ->
  :class:`~thor2exp.errors.UnknownClass`.

The per-object skips of a frame travel with it (:attr:`Frame.skipped`), so a frame loaded in a worker process
carries its own counts; ``frames()`` adds them to :attr:`FrameReader.skips`. If you call :meth:`FrameReader.load`
yourself, count them with :func:`record_skips` (or use :meth:`FrameReader.load_or_skip`).
"""

from __future__ import annotations

import abc
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, CorruptInput, DatasetError, ObjectSkip, SkipCounter, UnknownClass
from ..hashing import file_manifest

__all__ = [
    "Frame",
    "ClassMap",
    "FrameDecodeError",
    "FrameReader",
    "record_skips",
    "normalize_class_name",
    "check_filter",
    "READER_TARGETS",
    "build_reader",
    "declared_classes",
]


class FrameDecodeError(DatasetError):
    """One frame's file exists but cannot be decoded (corrupt image, wrong dtype/shape, malformed YAML/PCD).

    A lenient reader's ``frames()`` counts it as :class:`~thor2exp.errors.CorruptInput` and goes on; a strict
    reader lets it propagate. It is a :class:`~thor2exp.errors.DatasetError`, so it names the file.
    """


@dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame with instance labels, as every reader returns it.

    Attributes
    ----------
    rgb:
        (H, W, 3) uint8 sRGB, channels R, G, B.
    depth_m:
        (H, W) float32 metres (z along the optical axis); 0 or NaN = invalid.
    labels:
        (H, W) int32; 0 = not an object (background / floor / table / no depth), k > 0 = instance id k.
        Instance ids are those of the dataset (UW-IS ``labels.png`` values, OCID label values).
    intrinsics:
        Pinhole intrinsics of ``rgb`` / ``depth_m`` (OpenCV frame).
    instances:
        Evaluated instances only: instance id -> model class name (after aliasing), ascending ids.
    frame_id:
        Stable id, unique within the reader (``"<video>/<fid>"`` for UW-IS, the sequence path plus the stem
        for OCID, ``"<object>/<image>"`` for YCB).
    tags:
        Conditions of the frame: ``dataset`` always; UW-IS adds ``video, environment, light, occlusion,
        occlusion_level, category``; OCID adds ``subset, location, camera, group, sequence, index``; YCB adds
        ``object``.
    points:
        (H, W, 3) float32 metres, NaN = invalid (OCID organised PCD), or ``None``.
    ignored:
        Instances present in the scene but never evaluated (UW-IS: ice_cream, hot_sauce, chips_can), id -> name.
        Their pixels stay in ``labels`` (they still occlude other objects, spec §6.2 step 2).
    source_names:
        Instance id -> class name as written in the dataset (before aliasing), for every annotated instance.
    skipped:
        The per-object skips found while loading this frame (empty masks, unknown classes).
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    labels: np.ndarray
    intrinsics: Intrinsics
    instances: dict[int, str]
    frame_id: str
    tags: dict[str, Any] = field(default_factory=dict)
    points: np.ndarray | None = None
    ignored: dict[int, str] = field(default_factory=dict)
    source_names: dict[int, str] = field(default_factory=dict)
    skipped: tuple[ObjectSkip, ...] = ()

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the frame."""
        return (int(self.depth_m.shape[0]), int(self.depth_m.shape[1]))

    def mask(self, instance_id: int) -> np.ndarray:
        """(H, W) bool mask of instance ``instance_id``."""
        return self.labels == int(instance_id)


_YCB_PREFIX = re.compile(r"^\d{3}(-[a-z])?_")


def normalize_class_name(name: str, strip_ycb_prefix: bool = True) -> str:
    """Lower case, spaces / hyphens -> underscores and (optionally) without a YCB ``NNN_`` / ``NNN-x_`` prefix.

    ``"025_mug"`` -> ``"mug"``, ``"Tomato Soup"`` -> ``"tomato_soup"``, ``"073-b_lego_duplo"`` -> ``"lego_duplo"``.
    """
    n = str(name).strip().lower()
    if strip_ycb_prefix:
        n = _YCB_PREFIX.sub("", n)
    return re.sub(r"[\s\-]+", "_", n)


@dataclass(frozen=True)
class ClassMap:
    """Dataset class names -> the model's classes (class id = index in :attr:`classes`).

    Resolution of a dataset name, first match wins: (1) an exact model class; (2) an exact ignored name;
    (3) an alias (``aliases[name]``, which must name a model class or an ignored name); (4) the same three
    tests on :func:`normalize_class_name` of the name and of the alias keys, when ``normalize`` is set.
    Anything else raises :class:`~thor2exp.errors.UnknownClass`.

    >>> cm = ClassMap(("mug", "bowl"), aliases={"coffee_mug": "mug"}, ignored=("chips_can",))
    >>> cm.resolve("coffee_mug"), cm.resolve("025_mug"), cm.resolve("chips_can"), cm.id("bowl")
    ('mug', 'mug', None, 1)
    """

    classes: tuple[str, ...]
    aliases: Mapping[str, str] = field(default_factory=dict)
    ignored: tuple[str, ...] = ()
    normalize: bool = True

    def __post_init__(self) -> None:
        classes = tuple(str(c) for c in self.classes)
        if not classes:
            raise ConfigError("classes: the model's class list is empty; give at least one class name")
        if len(set(classes)) != len(classes):
            dup = sorted({c for c in classes if classes.count(c) > 1})
            raise ConfigError(f"classes: duplicate class names {dup}; each class must appear once")
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "ignored", tuple(str(c) for c in self.ignored))
        aliases = {str(k): str(v) for k, v in dict(self.aliases or {}).items()}
        targets = set(classes) | set(self.ignored)
        bad = sorted(k for k, v in aliases.items() if v not in targets)
        if bad:
            raise ConfigError(
                f"aliases: {', '.join(f'{k!r} -> {aliases[k]!r}' for k in bad)} name no model class or ignored "
                f"class; targets must be one of {sorted(targets)}"
            )
        object.__setattr__(self, "aliases", aliases)
        overlap = sorted(set(classes) & set(self.ignored))
        if overlap:
            raise ConfigError(f"ignored: {overlap} are also model classes; a name is either evaluated or ignored")

    def __len__(self) -> int:
        return len(self.classes)

    def _direct(self, name: str) -> tuple[bool, str | None]:
        if name in self.classes:
            return True, name
        if name in self.ignored:
            return True, None
        if name in self.aliases:
            target = self.aliases[name]
            return True, (None if target in self.ignored else target)
        return False, None

    def resolve(self, name: str) -> str | None:
        """Model class name for dataset name ``name``; ``None`` for an ignored class.

        Raises :class:`~thor2exp.errors.UnknownClass` when nothing maps it.
        """
        found, out = self._direct(str(name))
        if found:
            return out
        if self.normalize:
            n = normalize_class_name(name)
            for table in (self.classes, self.ignored):
                for c in table:
                    if normalize_class_name(c) == n:
                        return c if table is self.classes else None
            for k, v in self.aliases.items():
                if normalize_class_name(k) == n:
                    return None if v in self.ignored else v
        raise UnknownClass(
            f"class name {name!r} is not a model class, an ignored class or an alias; add it to `aliases` "
            f"(model classes: {list(self.classes)})",
            name=str(name),
        )

    def id(self, name: str) -> int:
        """Class id (index in :attr:`classes`) of a *model* class name (after :meth:`resolve`)."""
        try:
            return self.classes.index(name)
        except ValueError:
            raise ConfigError(f"{name!r} is not one of the model classes {list(self.classes)}") from None

    def to_dict(self) -> dict[str, Any]:
        return {"classes": list(self.classes), "aliases": dict(sorted(self.aliases.items())),
                "ignored": list(self.ignored), "normalize": self.normalize}


def record_skips(counter: SkipCounter, frame: Frame) -> None:
    """Add the per-object skips carried by ``frame`` to ``counter`` (tagged with dataset and frame id)."""
    for skip in frame.skipped:
        counter.add(skip, dataset=frame.tags.get("dataset", "?"))


class FrameReader(abc.ABC):
    """Base class of the frame readers (UW-IS / scenes, OCID, YCB real images).

    Subclasses implement :meth:`_scan` (find the frames and check their sibling files, raising
    :class:`~thor2exp.errors.DatasetError`), :meth:`_load` (decode one frame, raising
    :class:`FrameDecodeError`) and :meth:`_frame_files` (the files of one frame, for the manifest).

    Frames iterate in a sorted, deterministic order (:meth:`frame_ids`). Iteration is lazy: one frame is
    decoded at a time. The constructor runs :meth:`verify`, so a subclass sets its own attributes before calling
    ``super().__init__``.
    """

    dataset: str = "frames"

    def __init__(self, root: str | Path, *, strict: bool = False):
        self.root = Path(root)
        self.strict = bool(strict)
        self.skips = SkipCounter()
        self._ids: list[str] = []
        self._id_set: frozenset[str] = frozenset()
        self.verify()

    # -- subclass hooks -------------------------------------------------------------------------------------
    @abc.abstractmethod
    def _scan(self) -> list[str]:
        """Check the tree and return the sorted frame ids (raise DatasetError naming what is missing)."""

    @abc.abstractmethod
    def _load(self, frame_id: str) -> Frame:
        """Decode one frame (raise FrameDecodeError for a corrupt file)."""

    @abc.abstractmethod
    def _frame_files(self, frame_id: str) -> list[Path]:
        """The input files of one frame."""

    @property
    @abc.abstractmethod
    def classes(self) -> tuple[str, ...]:
        """The model's class names; class id = index."""

    # -- public API -----------------------------------------------------------------------------------------
    def verify(self) -> None:
        """Check the tree (raises :class:`~thor2exp.errors.DatasetError` naming the missing/malformed path)."""
        if not self.root.is_dir():
            raise DatasetError(self.root, f"dataset root folder is missing; point `root` at the {self.dataset} tree "
                                          f"(see docs/datasets.md)")
        ids = self._scan()
        if not ids:
            raise DatasetError(self.root, f"no {self.dataset} frames found with the current filters; check `root` "
                                          f"and the filters (see docs/datasets.md for the expected layout)")
        self._ids = list(ids)
        self._id_set = frozenset(self._ids)

    def frame_ids(self) -> list[str]:
        """Every frame id, in the reader's sorted deterministic order."""
        return list(self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def load(self, frame_id: str) -> Frame:
        """Decode frame ``frame_id``.

        Raises :class:`FrameDecodeError` for a corrupt file (always, lenient or strict) and, in strict mode,
        :class:`~thor2exp.errors.DatasetError` for an empty mask or an unknown class. A lenient reader puts
        those per-object skips on :attr:`Frame.skipped` instead (count them with :func:`record_skips`).
        """
        if frame_id not in self._id_set:
            raise DatasetError(self.root / str(frame_id), f"unknown frame id {frame_id!r}; use one of frame_ids()")
        return self._load(frame_id)

    def load_or_skip(self, frame_id: str, counter: SkipCounter | None = None) -> Frame | None:
        """:meth:`load` that counts instead of raising when lenient: ``None`` for a corrupt frame.

        The frame's per-object skips and a corrupt frame's :class:`~thor2exp.errors.CorruptInput` go to
        ``counter`` (default :attr:`skips`). A strict reader raises.
        """
        counter = self.skips if counter is None else counter
        try:
            frame = self.load(frame_id)
        except FrameDecodeError as e:
            self.count_corrupt(frame_id, e, counter)
            return None
        record_skips(counter, frame)
        return frame

    def count_corrupt(self, frame_id: str, error: FrameDecodeError, counter: SkipCounter | None = None) -> None:
        """What :meth:`load_or_skip` does with a frame whose :meth:`load` raised ``error``: a strict reader
        re-raises it, a lenient one counts one :class:`~thor2exp.errors.CorruptInput` per annotated object of the
        frame (at least one) in ``counter`` (default :attr:`skips`). For callers that load frames elsewhere (the
        worker processes of :meth:`~thor2exp.describer.FrameDescriber.describe_reader`)."""
        if self.strict:
            raise error
        counter = self.skips if counter is None else counter
        n = max(1, self._n_annotated(frame_id))
        for _ in range(n):
            counter.add(CorruptInput(str(error), frame=frame_id), dataset=self.dataset)

    def frames(self, counter: SkipCounter | None = None) -> Iterator[Frame]:
        """Lazily yield every decodable frame in :meth:`frame_ids` order, counting skips in ``counter``."""
        for fid in self._ids:
            frame = self.load_or_skip(fid, counter)
            if frame is not None:
                yield frame

    def manifest(self) -> list[tuple[str, int, int]]:
        """(path relative to root, size, mtime_ns) of every input file of every frame, sorted (cache keys)."""
        files: list[Path] = []
        for fid in self._ids:
            files.extend(self._frame_files(fid))
        files.extend(self._extra_files())
        return file_manifest(sorted(set(files)), root=self.root)

    def frame_files(self, frame_id: str) -> list[Path]:
        """The input files of one frame (for manifests and for naming a skipped object's frame)."""
        return list(self._frame_files(frame_id))

    def frame_manifest(self, frame_ids: Sequence[str]) -> list[tuple[str, int, int]]:
        """(path relative to root, size, mtime_ns) of the input files of ``frame_ids``, sorted (per-unit cache
        inputs: a changed file invalidates only the cache units of its frames)."""
        files: list[Path] = []
        for fid in frame_ids:
            files.extend(self._frame_files(fid))
        return file_manifest(sorted(set(files)), root=self.root)

    def shared_manifest(self) -> list[tuple[str, int, int]]:
        """(path relative to root, size, mtime_ns) of the root-level files every frame depends on (class lists,
        dataset manifests), sorted."""
        return file_manifest(sorted(set(self._extra_files())), root=self.root)

    def report(self) -> str:
        """One line summarising the skipped objects so far."""
        return f"{self.dataset}: {len(self)} frames; {self.skips.summary()}"

    # -- helpers for subclasses -----------------------------------------------------------------------------
    def _extra_files(self) -> list[Path]:
        """Root-level files that change the meaning of the data (class lists, manifests)."""
        return []

    def _n_annotated(self, frame_id: str) -> int:
        """Best-effort number of annotated objects of a frame (for counting a corrupt frame per object)."""
        return 1

    def _object_skip(self, skip: ObjectSkip, path: Path, skipped: list[ObjectSkip]) -> None:
        """Strict: raise DatasetError(path, ...); lenient: remember the skip on the frame."""
        if self.strict:
            raise DatasetError(path, f"{skip} (strict mode; pass strict=False to count and skip it)")
        skipped.append(skip)


def check_filter(name: str, values: Iterable[Any] | None, allowed: Sequence[Any]) -> tuple[Any, ...] | None:
    """Validate a filter option: ``None`` = everything; otherwise a non-empty subset of ``allowed``."""
    if values is None:
        return None
    if isinstance(values, (str, int)):
        values = (values,)
    vals = tuple(values)
    bad = [v for v in vals if v not in allowed]
    if bad or not vals:
        raise ConfigError(f"{name}: {bad if bad else 'empty'} not allowed; choose from {list(allowed)} "
                          f"(or null for all)")
    return vals


#: ``_target_`` values accepted by :func:`build_reader` (short name -> "module:Class").
READER_TARGETS = {
    "uwis": "thor2exp.data.uwis:UWISReader",
    "ocid": "thor2exp.data.ocid:OCIDReader",
    "ycb_real": "thor2exp.data.ycb:YCBRealReader",
    "synthetic": "thor2exp.data.synthetic:SyntheticLibrary",
}


def declared_classes(cfg: Mapping[str, Any] | Any) -> tuple[str, ...] | None:
    """The class list a dataset config declares before any frame is read: its ``classes`` when given, else what
    the reader's dataset declares on disk (``<root>/dataset.yaml`` of generated scenes), else None (the classes
    are those of the dataset's objects, known once they are read)."""
    import importlib

    from ..config import to_plain

    cfg = dict(to_plain(cfg) or {})
    if cfg.get("classes") is not None:
        return tuple(str(c) for c in cfg["classes"])
    target = cfg.get("_target_")
    by_path = {v.replace(":", "."): v for v in READER_TARGETS.values()}
    spec = READER_TARGETS.get(target) or by_path.get(target)
    if spec is None or cfg.get("root") in (None, "", "???"):
        return None
    module, name = spec.split(":")
    fn = getattr(getattr(importlib.import_module(module), name), "declared_classes", None)
    return None if fn is None else fn(cfg["root"])


def build_reader(cfg: Mapping[str, Any] | Any) -> Any:
    """A reader from a ``conf/dataset/*.yaml`` mapping: ``_target_`` (a dotted class path or a short name of
    :data:`READER_TARGETS`) plus constructor arguments (config keys = argument names; a wrong key raises
    :class:`~thor2exp.errors.ConfigError` naming it). Only the readers of :data:`READER_TARGETS` are built: a
    config never imports arbitrary code.
    """
    import importlib
    import inspect

    from ..config import to_plain
    from ..errors import require_keys

    cfg = dict(to_plain(cfg) or {})
    target = cfg.pop("_target_", None)
    if target is None:
        raise ConfigError(f"dataset: missing `_target_`; use one of {sorted(READER_TARGETS)} or their class paths")
    by_path = {v.replace(":", "."): v for v in READER_TARGETS.values()}
    spec = READER_TARGETS.get(target) or by_path.get(target)
    if spec is None:
        raise ConfigError(f"dataset._target_: {target!r} is not a reader; use one of {sorted(READER_TARGETS)} or "
                          f"{sorted(by_path)}")
    module, name = spec.split(":")
    cls = getattr(importlib.import_module(module), name)
    params = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    require_keys(cfg, params, f"dataset ({name})")
    if "root" not in cfg or cfg["root"] in (None, "", "???"):
        raise ConfigError(f"dataset.root: set the path of the dataset (e.g. dataset.root=/data/{target})")
    return cls(**cfg)
