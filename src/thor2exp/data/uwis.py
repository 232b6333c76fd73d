"""Reader of UW-IS Occluded (spec §6.1, §7) and of our generated cluttered scenes (same layout, docs/FORMATS.md).

The layout, the §7 video table and the class lists live in :mod:`thor2exp.formats.uwis` (re-exported here).
Layout (after the authors' ``reorganizeUWISOccluded.sh``)::

    <root>/dataset.yaml                       optional (our scenes): classes, intrinsics, generator, ...
    <root>/<video_id>/images/<fid>_rgb.png    8-bit RGB, 1280 x 720 (UW-IS)
    <root>/<video_id>/images/<fid>_depth.png  uint16 millimetres, aligned to colour, 0 = invalid
    <root>/<video_id>/images/<fid>_labels.png 8-bit grey, 0 = background, k > 0 = instance id
    <root>/<video_id>/images/<fid>_poses.yaml mapping object_name -> {label: k, ...}

Conditions are decoded from the video id with the §7 table: environment (warehouse < 167 <= lounge), light (1/2),
occlusion level (1/2/3 = the paper's none/low/high, [I]) and category (kitchen/food/tools). Frames of a video are
in ``sorted(glob('*_poses.yaml'))`` order as in the reference; videos in ascending id.

``dataset.yaml`` (thor2exp extension; every key optional)::

    format: thor2exp.scenes          # informational
    version: 1
    classes: [red_box, ...]          # the model classes (default: the 17 UW-IS classes)
    ignored_classes: [...]           # present but never evaluated (default: ice_cream, hot_sauce, chips_can)
    intrinsics: {fx: .., fy: .., cx: .., cy: .., width: .., height: ..}   # default: UW-IS camera
    depth_units_per_m: 1000          # depth PNG units per metre (default 1000 = millimetres)
    generator: {...}                 # free-form provenance (seed, config, ...), not read
    videos: {...}                    # free-form per-video notes, not read

Explicit constructor arguments win over ``dataset.yaml``, which wins over the UW-IS defaults.
"""

from __future__ import annotations

import re
import threading
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, DatasetError, EmptyMask, ObjectSkip, UnknownClass
from ..formats.uwis import (CATEGORIES, ENVIRONMENTS, LIGHTS, OCCLUSION_LEVELS, OCCLUSION_NAMES, UWIS_CLASSES,
                            UWIS_NEVER_EVALUATED, UWIS_VIDEO_CELLS, UWIS_VIDEO_TABLE, VideoConditions, decode_video)
from ..formats.uwis import DATASET_YAML_KEYS as _DATASET_YAML_KEYS
from ..formats.uwis import FRAME_SUFFIXES as _SUFFIXES
from .frames import ClassMap, Frame, FrameDecodeError, FrameReader, check_filter
from .imageio import label_ids, read_depth_m, read_label_image, read_rgb, read_yaml

__all__ = [
    "UWIS_CLASSES",
    "UWIS_NEVER_EVALUATED",
    "ENVIRONMENTS",
    "LIGHTS",
    "OCCLUSION_LEVELS",
    "OCCLUSION_NAMES",
    "CATEGORIES",
    "VideoConditions",
    "UWIS_VIDEO_TABLE",
    "UWIS_VIDEO_CELLS",
    "decode_video",
    "select_videos",
    "UWISReader",
]


def _norm_occlusions(values: Any) -> tuple[int, ...] | None:
    if values is None:
        return None
    if isinstance(values, (str, int)):
        values = (values,)
    by_name = {v: k for k, v in OCCLUSION_NAMES.items()}
    out = []
    for v in values:
        if isinstance(v, str) and v.lower() in by_name:
            out.append(by_name[v.lower()])
        elif isinstance(v, str) and re.fullmatch(r"level[123]", v.lower()):
            out.append(int(v[-1]))
        else:
            out.append(v)
    return check_filter("occlusions", out, OCCLUSION_LEVELS)


def select_videos(environments: Sequence[str] | None = None, lights: Sequence[int] | None = None,
                  occlusions: Sequence[int | str] | None = None, categories: Sequence[str] | None = None
                  ) -> list[int]:
    """Ascending video ids of the §7 table matching every given filter (``None`` = no filter).

    ``occlusions`` accepts levels 1/2/3, ``level1``..``level3`` or ``none``/``low``/``high``.
    """
    envs = check_filter("environments", environments, ENVIRONMENTS)
    lts = check_filter("lights", lights, LIGHTS)
    occ = _norm_occlusions(occlusions)
    cats = check_filter("categories", categories, CATEGORIES)
    return [v for v, c in UWIS_VIDEO_TABLE.items()
            if (envs is None or c.environment in envs) and (lts is None or c.light in lts)
            and (occ is None or c.occlusion in occ) and (cats is None or c.category in cats)]


_POSE_NAME = re.compile(r"([A-Za-z_][A-Za-z0-9_.\-]*):[ ]*")
_POSE_FIELD = re.compile(r"( +)([A-Za-z_][A-Za-z0-9_]*):(.*)")
_POSE_LABEL = re.compile(r" +(0|[1-9][0-9]*)[ ]*")
_POSE_CLASS = re.compile(r" +([A-Za-z_][A-Za-z0-9_.\-]*)[ ]*")
#: plain words that YAML 1.1 (PyYAML) resolves to booleans or null rather than strings
_YAML_WORDS = frozenset("y Y yes Yes YES n N no No NO true True TRUE false False FALSE on On ON off Off OFF "
                        "null Null NULL".split())


def fast_poses(text: str) -> dict[str, dict[str, Any]] | None:
    """The ``label`` and ``class`` fields of a ``poses.yaml`` in its usual block layout, without a YAML parser; None
    for anything else (the caller then uses ``yaml.safe_load``).

    Handled: top-level ``name:`` lines (plain names), each followed by its fields at one indentation, with
    ``label: <decimal>`` and ``class: <plain name>`` read and every other field (numbers, ``- [...]`` rows, deeper
    blocks) skipped. Anything that YAML could read differently — comments, quotes, tabs, flow mappings, anchors,
    directives, duplicate names or fields, names or classes that YAML resolves to booleans / null, labels with a
    sign or a leading zero, lines at an unexpected indentation, an entry without a label — gives None. Where it
    returns a mapping, it equals ``{name: {k: v for k, v in entry.items() if k in ("label", "class")}}`` of
    ``yaml.safe_load`` (``tests/test_data_readers_uwis.py`` checks both on generated and mutated files); ~15x
    faster (0.1 vs 1.6 ms on a 6-object file of our scenes). The skipped fields are not parsed, so a malformed
    value there (which ``yaml.safe_load`` would reject) is not reported: the reader never uses those fields.
    """
    if any(c in text for c in "#'\"&*!\t\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"):
        return None
    out: dict[str, dict[str, Any]] = {}
    entry: dict[str, Any] | None = None
    indent = 0
    last = ""           # the entry's latest field, and whether it opened a block (nothing after the colon)
    block = False
    for line in text.splitlines():
        if not line.strip():
            continue
        if line[0] != " ":
            m = _POSE_NAME.fullmatch(line)
            if m is None or m.group(1) in _YAML_WORDS or m.group(1) in out:
                return None
            if entry is not None and "label" not in entry:
                return None
            entry, indent, last, block = {}, 0, "", False
            out[m.group(1)] = entry
            continue
        if entry is None:
            return None
        lead = len(line) - len(line.lstrip(" "))
        if indent == 0:
            indent = lead
        if lead > indent or lead == indent and (line[lead:lead + 2] == "- " or line[lead:] == "-"):
            if last in ("label", "class") or not last or lead == indent and not block:
                return None    # a continuation of label / class, or a sequence item where none can be
            continue           # a deeper line or a "- ..." row of another field: skipped
        if lead < indent:
            return None
        m = _POSE_FIELD.fullmatch(line)
        if m is None:
            return None
        last, value = m.group(2), m.group(3)
        block = not value.strip()
        if last in ("label", "class"):
            if last in entry:
                return None
            v = (_POSE_LABEL if last == "label" else _POSE_CLASS).fullmatch(value)
            if v is None or last == "class" and v.group(1) in _YAML_WORDS:
                return None
            entry[last] = int(v.group(1)) if last == "label" else v.group(1)
    if not out or entry is None or "label" not in entry:
        return None
    return out


class _Job:
    """``fn(*args, **kwargs)`` on a fresh daemon thread; :meth:`result` joins it and returns or re-raises.

    A thread per frame (~0.1 ms) rather than a pool kept on the reader: readers are pickled into and forked into
    worker processes, where a pool's threads would not exist.
    """

    def __init__(self, fn: Any, *args: Any, **kwargs: Any):
        self._out: Any = None
        self._err: BaseException | None = None

        def run() -> None:
            try:
                self._out = fn(*args, **kwargs)
            except BaseException as e:  # re-raised in the caller's thread by result()
                self._err = e

        self._thread = threading.Thread(target=run, daemon=True, name="thor2exp-decode")
        self._thread.start()

    def result(self) -> Any:
        self._thread.join()
        if self._err is not None:
            raise self._err
        return self._out


class UWISReader(FrameReader):
    """UW-IS Occluded / generated scenes reader.

    Parameters
    ----------
    root:
        The folder holding ``<video_id>/images/``.
    environments, lights, occlusions, categories:
        Condition filters (``None`` = all); see :func:`select_videos`.
    videos:
        Explicit video ids (must be in the §7 table); intersected with the filters.
    classes, aliases, ignored:
        Model classes (default: ``dataset.yaml``'s, else :data:`UWIS_CLASSES`), dataset-name aliases, and
        never-evaluated names (default: ``dataset.yaml``'s ``ignored_classes``, else :data:`UWIS_NEVER_EVALUATED`).
    intrinsics:
        Override (an :class:`~thor2exp.camera.Intrinsics` or a mapping); default ``dataset.yaml``'s, else UW-IS's.
    depth_units_per_m:
        Override of the depth PNG scale (default ``dataset.yaml``'s, else 1000 = millimetres).
    require_all:
        Every selected video must be present under ``root`` (default: use those present, list the others in
        :attr:`missing_videos`).
    strict:
        Raise on corrupt frames, empty masks and unknown classes instead of counting them.
    decode_threads:
        2 (default): :meth:`load` decodes the colour PNG on a second thread while the calling thread decodes depth,
        labels and poses (the PNG decoders release the GIL; the frame is the same). 1: everything in the calling
        thread (when the reading already runs beside other work on every core).

    Folders under ``root`` that are not ids of the table (other videos, ``temp``, ...) are not read; they are
    listed in :attr:`unlisted`.
    """

    dataset = "uwis"

    def __init__(self, root: str | Path, environments: Sequence[str] | None = None,
                 lights: Sequence[int] | None = None, occlusions: Sequence[int | str] | None = None,
                 categories: Sequence[str] | None = None, videos: Sequence[int] | None = None,
                 classes: Sequence[str] | None = None, aliases: Mapping[str, str] | None = None,
                 ignored: Sequence[str] | None = None, intrinsics: Intrinsics | Mapping[str, Any] | None = None,
                 depth_units_per_m: float | None = None, require_all: bool = False, strict: bool = False,
                 decode_threads: int = 2):
        if isinstance(decode_threads, bool) or not isinstance(decode_threads, int) or decode_threads < 1:
            raise ConfigError(f"decode_threads={decode_threads!r} must be an integer >= 1 (1 = decode in the "
                              f"calling thread, 2 = the colour PNG on a second thread)")
        self.decode_threads = decode_threads
        self._selected = select_videos(environments, lights, occlusions, categories)
        if videos is not None:
            if isinstance(videos, (int, str)):
                videos = [videos]
            wanted = [decode_video(v).video for v in videos]
            self._selected = [v for v in self._selected if v in set(wanted)]
            if not self._selected:
                raise ConfigError(f"videos {list(wanted)} match none of the condition filters")
        self._opts = dict(classes=classes, aliases=aliases, ignored=ignored, intrinsics=intrinsics,
                          depth_units_per_m=depth_units_per_m)
        self.require_all = bool(require_all)
        self.missing_videos: list[int] = []
        self.unlisted: list[str] = []
        self.dataset_yaml: dict[str, Any] = {}
        self._files: dict[str, tuple[Path, Path, Path, Path]] = {}
        self._conditions: dict[str, VideoConditions] = {}
        super().__init__(root, strict=strict)

    # -- configuration from dataset.yaml --------------------------------------------------------------------
    def _read_dataset_yaml(self) -> None:
        path = self.root / "dataset.yaml"
        meta: dict[str, Any] = {}
        if path.exists():
            meta = read_yaml(path, error=DatasetError)
            if meta is None:
                meta = {}
            if not isinstance(meta, dict):
                raise DatasetError(path, f"expected a mapping with keys among {list(_DATASET_YAML_KEYS)}")
            bad = sorted(set(meta) - set(_DATASET_YAML_KEYS))
            if bad:
                raise DatasetError(path, f"unknown key(s) {bad}; allowed: {list(_DATASET_YAML_KEYS)}")
        self.dataset_yaml = meta
        o = self._opts
        classes = o["classes"] if o["classes"] is not None else meta.get("classes", UWIS_CLASSES)
        ignored = o["ignored"] if o["ignored"] is not None else meta.get("ignored_classes", UWIS_NEVER_EVALUATED)
        if o["ignored"] is None and o["classes"] is not None and isinstance(ignored, (list, tuple)):
            ignored = [c for c in ignored if c not in set(classes)]  # a default never-evaluated name given as a class
        for key, val in (("classes", classes), ("ignored_classes", ignored)):
            if not isinstance(val, (list, tuple)) or not all(isinstance(c, str) for c in val):
                raise DatasetError(path, f"`{key}` must be a list of class names")
        try:
            self.class_map = ClassMap(tuple(classes), o["aliases"] or {}, tuple(ignored))
        except ConfigError as e:
            if o["classes"] is None and "classes" in meta:
                raise DatasetError(path, str(e)) from None
            raise
        intr = o["intrinsics"]
        if intr is None and "intrinsics" in meta:
            if not isinstance(meta["intrinsics"], dict):
                raise DatasetError(path, "`intrinsics` must be a mapping fx, fy, cx, cy, width, height")
            try:
                intr = Intrinsics.from_dict(meta["intrinsics"])
            except (ConfigError, TypeError, ValueError) as e:
                raise DatasetError(path, f"`intrinsics` is invalid: {e}") from None
        if intr is None:
            intr = Intrinsics.uwis()
        elif not isinstance(intr, Intrinsics):
            intr = Intrinsics.from_dict(dict(intr))
        self.intrinsics: Intrinsics = intr
        scale = o["depth_units_per_m"] if o["depth_units_per_m"] is not None else meta.get("depth_units_per_m", 1000)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
            raise DatasetError(path, f"`depth_units_per_m` is {scale!r}; expected a positive number")
        self.depth_units_per_m = float(scale)

    @property
    def classes(self) -> tuple[str, ...]:
        return self.class_map.classes

    @staticmethod
    def declared_classes(root: str | Path) -> tuple[str, ...] | None:
        """The class list ``<root>/dataset.yaml`` declares (our generated scenes), or None (real UW-IS data has no
        class file: its classes are those of its objects). Read without scanning the frames."""
        path = Path(root) / "dataset.yaml"
        if not path.is_file():
            return None
        meta = read_yaml(path, error=DatasetError)
        classes = meta.get("classes") if isinstance(meta, dict) else None
        if classes is None:
            return None
        if not isinstance(classes, list) or not all(isinstance(c, str) for c in classes):
            raise DatasetError(path, "`classes` must be a list of class names")
        return tuple(classes)

    @property
    def generated(self) -> bool:
        """True when ``dataset.yaml`` is present (our generated scenes)."""
        return (self.root / "dataset.yaml").is_file()

    # -- scanning -------------------------------------------------------------------------------------------
    def _scan(self) -> list[str]:
        self._read_dataset_yaml()
        present: dict[int, Path] = {}
        self.unlisted = []
        for d in sorted(self.root.iterdir()):
            if not d.is_dir():
                continue
            if d.name.isdigit() and int(d.name) in UWIS_VIDEO_TABLE:
                vid = int(d.name)
                if vid in present:
                    raise DatasetError(d, f"two folders name video {vid} ({present[vid].name} and {d.name}); keep one")
                present[vid] = d
            else:
                self.unlisted.append(d.name)
        self.missing_videos = [v for v in self._selected if v not in present]
        if self.require_all and self.missing_videos:
            raise DatasetError(self.root / str(self.missing_videos[0]),
                               f"missing video folder(s) {self.missing_videos}; expected <root>/<video_id>/images/ "
                               f"for every selected video (or pass require_all=False)")
        ids: list[str] = []
        self._files = {}
        self._conditions = {}
        for vid in self._selected:
            if vid not in present:
                continue
            images = present[vid] / "images"
            if not images.is_dir():
                raise DatasetError(images, "missing; expected <root>/<video_id>/images/ holding "
                                           "<fid>_rgb.png, _depth.png, _labels.png, _poses.yaml")
            fids: dict[str, set[str]] = {}
            for p in images.iterdir():
                for suf in _SUFFIXES:
                    if p.name.endswith("_" + suf):
                        fid = p.name.split("_", 1)[0]
                        if p.name != f"{fid}_{suf}":
                            continue  # e.g. '<fid>_extra_rgb.png' is not a frame file of this layout
                        fids.setdefault(fid, set()).add(suf)
            if not fids:
                raise DatasetError(images, "holds no frames; expected <fid>_rgb.png, <fid>_depth.png, "
                                           "<fid>_labels.png and <fid>_poses.yaml per frame")
            cond = UWIS_VIDEO_TABLE[vid]
            # The reference iterates sorted(glob('*.yaml')): sort by the poses file name.
            for fid in sorted(fids, key=lambda f: f + "_poses.yaml"):
                missing = [s for s in _SUFFIXES if s not in fids[fid]]
                if missing:
                    raise DatasetError(images / f"{fid}_{missing[0]}",
                                       f"missing sibling file of frame {fid} (video {vid}); every frame needs "
                                       f"{', '.join(f'{fid}_{s}' for s in _SUFFIXES)}")
                frame_id = f"{vid}/{fid}"
                self._files[frame_id] = tuple(images / f"{fid}_{s}" for s in _SUFFIXES)  # type: ignore[assignment]
                self._conditions[frame_id] = cond
                ids.append(frame_id)
        return ids

    def _frame_files(self, frame_id: str) -> list[Path]:
        return list(self._files[frame_id])

    def _extra_files(self) -> list[Path]:
        p = self.root / "dataset.yaml"
        return [p] if p.is_file() else []

    def conditions(self, frame_id: str) -> VideoConditions:
        """Recording conditions of a frame (from its video id)."""
        return self._conditions[frame_id]

    # -- decoding -------------------------------------------------------------------------------------------
    def _read_poses(self, path: Path) -> dict[int, str]:
        """poses.yaml -> {instance id: dataset class name}; malformed -> FrameDecodeError.

        The class name is the entry's ``class`` value when present (our generated scenes: duplicates of an object
        are keyed ``mug_2``, ``mug_3`` with ``class: mug``), else the object name itself (real UW-IS).
        """
        try:
            poses: Any = fast_poses(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError):
            poses = None  # read_yaml below names the problem
        if poses is None:
            poses = read_yaml(path, error=FrameDecodeError)
        if poses is None:
            return {}
        if not isinstance(poses, dict):
            raise FrameDecodeError(path, "expected a mapping object_name -> {label: k, ...}")
        out: dict[int, str] = {}
        for name, entry in poses.items():
            if not isinstance(entry, dict) or "label" not in entry:
                raise FrameDecodeError(path, f"entry {name!r} has no `label`; expected "
                                             f"object_name -> {{label: k, ...}}")
            k = entry["label"]
            if isinstance(k, bool) or not isinstance(k, int) or not 0 < k < 256:
                raise FrameDecodeError(path, f"entry {name!r} has label {k!r}; expected an integer 1..255 "
                                             f"(the value of its pixels in labels.png)")
            if k in out:
                raise FrameDecodeError(path, f"label {k} is used by both {out[k]!r} and {name!r}")
            cls = entry.get("class", name)  # generated scenes name duplicates 'mug_2' and give their class
            if not isinstance(cls, str):
                raise FrameDecodeError(path, f"entry {name!r} has class {cls!r}; expected a class name")
            out[k] = cls
        return out

    def _n_annotated(self, frame_id: str) -> int:
        try:
            names = self._read_poses(self._files[frame_id][3])
        except DatasetError:
            return 1
        n = 0
        for name in names.values():
            try:
                n += self.class_map.resolve(name) is not None
            except UnknownClass:
                n += 1
        return n

    def _decode_two_threads(self, frame_id: str, shape: tuple[int, int]
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, set[int], dict[int, str]]:
        """(rgb, depth_m, labels int32, label ids present, poses) decoded on two threads (the decoders release the
        GIL): the labels first here, then the colour image and the labels' ids on a helper thread while this one
        widens the labels and decodes depth and poses (~9 ms each on a 1280 x 720 frame). Errors are raised in the
        serial order: rgb, depth, labels, poses."""
        rgb_p, depth_p, labels_p, poses_p = self._files[frame_id]
        labels8: np.ndarray | None = None
        labels_error: DatasetError | None = None
        try:
            labels8 = read_label_image(labels_p, dtypes=(np.uint8,), shape=shape, as_int32=False)
        except DatasetError as e:
            labels_error = e

        def colour() -> tuple[np.ndarray, set[int] | None]:
            rgb = read_rgb(rgb_p, shape=shape)
            return rgb, None if labels8 is None else set(label_ids(labels8))

        job = _Job(colour)
        labels = None if labels8 is None else labels8.astype(np.int32)
        try:
            depth = read_depth_m(depth_p, units_per_m=self.depth_units_per_m, shape=shape)
        except DatasetError:
            job.result()  # a corrupt colour image is reported first, as when read in order
            raise
        rgb, present = job.result()
        if labels_error is not None:
            raise labels_error
        assert labels is not None and present is not None
        return rgb, depth, labels, present, self._read_poses(poses_p)

    def _load(self, frame_id: str) -> Frame:
        rgb_p, depth_p, labels_p, poses_p = self._files[frame_id]
        shape = (self.intrinsics.height, self.intrinsics.width)
        if self.decode_threads > 1:
            rgb, depth, labels, present, names = self._decode_two_threads(frame_id, shape)
        else:
            rgb = read_rgb(rgb_p, shape=shape)
            depth = read_depth_m(depth_p, units_per_m=self.depth_units_per_m, shape=shape)
            labels8 = read_label_image(labels_p, dtypes=(np.uint8,), shape=shape, as_int32=False)
            names = self._read_poses(poses_p)
            present = set(label_ids(labels8))
            labels = labels8.astype(np.int32)
        cond = self._conditions[frame_id]
        instances: dict[int, str] = {}
        ignored: dict[int, str] = {}
        skipped: list[ObjectSkip] = []
        ctx = dict(frame=frame_id, video=cond.video)
        for k in sorted(names):
            name = names[k]
            try:
                cls = self.class_map.resolve(name)
            except UnknownClass:
                self._object_skip(UnknownClass(f"class name {name!r} (label {k}) is not a model class, an ignored "
                                               f"class or an alias; add it to `aliases`", name=name, instance=k, **ctx),
                                  poses_p, skipped)
                continue
            if cls is None:
                ignored[k] = name
                continue
            if k not in present:
                self._object_skip(EmptyMask(f"{name!r} (label {k}) has no pixel in labels.png", instance=k, **ctx),
                                  labels_p, skipped)
                continue
            instances[k] = cls
        for k in sorted(present - set(names)):
            self._object_skip(UnknownClass(f"label {k} has pixels in labels.png but no entry in poses.yaml",
                                           instance=k, **ctx), poses_p, skipped)
        tags = {"dataset": self.dataset, "frame": frame_id.split("/", 1)[1], "generated": self.generated,
                **cond.tags()}
        return Frame(rgb=rgb, depth_m=depth, labels=labels, intrinsics=self.intrinsics, instances=instances,
                     frame_id=frame_id, tags=tags, points=None, ignored=ignored,
                     source_names=dict(sorted(names.items())),
                     skipped=tuple(skipped))
