"""The two descriptor stages of the cache engine (:mod:`thor2exp.cache`, their clients): synthetic training views and
evaluation frames.

* :class:`SyntheticDescriptorStage` (``synthetic_views``): every view of the synthetic view library
  (default view set ``all`` = a ∈ 0..355, b ∈ 10..170, spec §1.2) -> one descriptor per flip augmentation 0..3
  (spec §4.1) with ``thor2exp.describe.describe_synthetic_view``. Work unit = one object × one polar angle
  (e.g. 72 views × 4 flips = 288 descriptors on the reference sphere).
* :class:`FrameDescriptorStage` (``frames``): every evaluated object of every frame of a frame dataset
  (UW-IS Occluded, generated scenes, OCID) -> its 7-layer test-time descriptor and view facts with
  ``thor2exp.describe.describe_frame``, plus the excluded objects with their reason. Work unit = one video /
  sequence (the frame id up to its last ``/``), or a batch of ``frames_per_unit`` of its frames.

Stored per descriptor (float32 halves the size; the descriptors are computed in float64 and rounded once,
a relative error <= 6e-8, far below the MLP's input noise): ``images`` (n, L, 32, 32) float32 (ones beyond
the object's layers), ``embeddings`` (n, L, n_c, n_s) float32 (zeros beyond; only with a colour network),
``n_layers`` int16, ``need_to_flip`` bool, and the stage's metadata arrays (see each class).

Stages hold only parameters and paths (they are sent to worker processes); readers, the colour network
and the describe functions are opened lazily in the process that computes.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from ..describe import DESCRIBE_VERSION
from ..config import to_plain
from ..errors import ConfigError, CorruptInput, ObjectSkip, SkipCounter
from ..cache import KeyInputs, UnitResult
from ..hashing import file_manifest

__all__ = ["SyntheticDescriptorStage", "FrameDescriptorStage", "DESCRIPTOR_DTYPE", "frame_groups", "frame_units",
           "iter_unit_frames", "FrameUnits",
           "resolved_dataset_config", "excluded_objects", "strict_violations", "skip_examples"]

#: dtype of the cached persistence images and colour embeddings.
DESCRIPTOR_DTYPE = np.float32


def _colornet_key(colornet: Any) -> str | None:
    if colornet is None:
        return None
    from ..color.network import params_key

    return params_key(colornet)


def _load_palette(colornet: Any, colornet_dir: str | None):
    if colornet is None:
        return None
    from ..color import get_or_build

    return get_or_build(colornet, colornet_dir)


class _LazyStage:
    """Pickles without its lazily opened resources (reader, library, colour network)."""

    _lazy_fields = ("_lib", "_palette", "_reader", "_units_cache")

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._lazy_fields}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def _get_palette(self):
        if getattr(self, "_palette", None) is None and self.colornet is not None:
            self._palette = _load_palette(self.colornet, self.colornet_dir)
        return getattr(self, "_palette", None)


def _stack(items: list[np.ndarray], empty_shape: tuple[int, ...], dtype) -> np.ndarray:
    if not items:
        return np.zeros((0,) + tuple(empty_shape), dtype=dtype)
    return np.stack(items).astype(dtype, copy=False)


def _descriptor_arrays(descs: list[Any], with_embeddings: bool) -> dict[str, np.ndarray]:
    """images / embeddings / n_layers / need_to_flip arrays of a list of ObjectDescriptor."""
    out = {
        "images": _stack([np.asarray(d.images) for d in descs], (0, 32, 32), DESCRIPTOR_DTYPE),
        "n_layers": np.array([int(d.n_layers) for d in descs], dtype=np.int16),
        "need_to_flip": np.array([bool(d.need_to_flip) for d in descs], dtype=bool),
    }
    if with_embeddings:
        for d in descs:
            if d.embeddings is None:
                raise ConfigError("describe returned no colour embeddings although a colour network was given")
        out["embeddings"] = _stack([np.asarray(d.embeddings) for d in descs], (0, 0, 0), DESCRIPTOR_DTYPE)
    return out


# ----------------------------------------------------------------------------------------------------------
# Synthetic training views
# ----------------------------------------------------------------------------------------------------------


def _training_describe(describe: Any) -> Any:
    """The describe parameters as the training path uses them: ``view.occlusion_flip`` (test time only; a
    synthetic view is never flipped) at its default, so the ``no_object_unity`` ablation reuses the training
    descriptors."""
    import dataclasses

    view = getattr(describe, "view", None)
    if view is not None and dataclasses.is_dataclass(view) and hasattr(view, "occlusion_flip"):
        return dataclasses.replace(describe, view=dataclasses.replace(view, occlusion_flip=True))
    return describe


class SyntheticDescriptorStage(_LazyStage):
    """Descriptors of the synthetic view library, one per (object, azimuth, polar, flip).

    Parameters
    ----------
    root: the view library folder (``library.json``, docs/FORMATS.md).
    describe: ``thor2exp.describe.DescribeParams`` (the resolved ``descriptor`` config).
    colornet: ``thor2exp.color.ColorNetworkParams`` for TOPS2 embeddings, or ``None`` (TOPS only).
    colornet_dir: where the colour network is cached (it must be built before workers start: see
        :func:`thor2exp.data.datamodules.prepare_synthetic`).
    objects: object names to describe (default all, in class order).
    view_set: the views to describe (default ``all``; the training sets are subsets of it).
    strict: a corrupt view file raises instead of being counted; require_complete, check_files: passed to the
    library (:class:`thor2exp.data.synthetic.SyntheticLibrary`).

    Unit ``o<class id:03d>_p<polar:03d>``. Metadata arrays: ``class_id`` int16, ``azimuth`` int16,
    ``polar`` int16, ``flip`` int8 (0 identity, 1 flipX, 2 flipY, 3 both; spec §4.1 step 3).
    Skipped views (an ``ObjectSkip`` from describe, or a corrupt view file when ``strict`` is False) are
    counted per reason and listed in the unit's ``extra["excluded"]``.
    """

    name = "synthetic_views"
    version = 100 + DESCRIBE_VERSION  # the stage's own format (1) and the describe code's version

    def __init__(self, root: str | Path, describe: Any, colornet: Any = None, colornet_dir: str | Path | None = None,
                 objects: Sequence[str] | None = None, view_set: str = "all", strict: bool = False,
                 require_complete: bool = True, check_files: bool = False):
        self.root = str(root)
        self.require_complete = bool(require_complete)
        self.check_files = bool(check_files)  # a check only: never part of the key
        self.describe = describe
        self.colornet = colornet
        self.colornet_dir = None if colornet_dir is None else str(colornet_dir)
        self.objects = None if objects is None else tuple(str(o) for o in ([objects] if isinstance(objects, str)
                                                                             else objects))
        self.view_set = str(view_set)
        self.strict = bool(strict)

    def library(self):
        if getattr(self, "_lib", None) is None:
            from .synthetic import SyntheticLibrary

            self._lib = SyntheticLibrary(self.root, require_complete=self.require_complete,
                                         check_files=getattr(self, "check_files", False))
        return self._lib

    def _objects(self):
        lib = self.library()
        return lib.objects if self.objects is None else tuple(lib.object(n) for n in self.objects)

    #: skip reasons that a strict computation raises for: a reused entry holding them fails under ``strict``
    strict_reasons = ("corrupt_input",)

    def key_inputs(self) -> KeyInputs:
        """Key config = the resolved describe parameters, objects, view set and dtype. Inputs: every unit reads
        ``library.json`` (shared); unit ``o<c>_p<b>`` reads the rgb / depth files of its views and its
        object's ``COMPLETE`` marker, so a changed view file recomputes only its (object, polar) unit."""
        from .synthetic import view_paths

        lib = self.library()
        objs = self._objects()
        config = {"describe": _training_describe(self.describe), "objects": [o.name for o in objs],
                  "view_set": self.view_set, "dtype": np.dtype(DESCRIPTOR_DTYPE).name}
        vs = lib.view_set(self.view_set)
        azimuths, polars = sorted(vs.azimuths), sorted(vs.polars)
        root = Path(self.root)
        per_unit: dict[str, Any] = {}
        for o in objs:
            marker = root / "views" / o.name / "COMPLETE"
            extra = [marker] if marker.is_file() else []
            for b in polars:
                files = list(extra)
                for a in azimuths:
                    for p in view_paths(root, o.name, a, b):
                        if not p.is_file():
                            from ..errors import DatasetError

                            raise DatasetError(p, f"missing view file of {o.name!r} (a={a}, b={b})")
                        files.append(p)
                per_unit[f"o{o.class_id:03d}_p{b:03d}"] = file_manifest(files, root=root)
        return KeyInputs(config=config, upstream=_colornet_key(self.colornet),
                         shared_inputs=file_manifest([root / "library.json"], root=root), unit_inputs=per_unit)

    def units(self) -> list[str]:
        polars = sorted(self.library().view_set(self.view_set).polars)
        return [f"o{o.class_id:03d}_p{b:03d}" for o in self._objects() for b in polars]

    def compute(self, unit: str) -> UnitResult:
        from ..describe import describe_synthetic_view
        from .frames import FrameDecodeError

        m = re.fullmatch(r"o(\d+)_p(\d+)", unit)
        if not m:
            raise ConfigError(f"synthetic stage: malformed unit name {unit!r}")
        lib = self.library()
        obj = lib.objects[int(m.group(1))]
        polar = int(m.group(2))
        azimuths = sorted(lib.view_set(self.view_set).azimuths)
        palette = self._get_palette()
        descs: list[Any] = []
        meta: list[tuple[int, int, int, int]] = []
        skips = SkipCounter()
        excluded: list[dict[str, Any]] = []
        from .synthetic import view_paths

        for a in azimuths:
            try:
                view = lib.load_view(obj.name, a, polar)
            except FrameDecodeError as e:
                if self.strict:
                    raise
                skip = CorruptInput(str(e), object=obj.name, azimuth=a, polar=polar)
                skips.add(skip, object=obj.name)
                excluded.append({"object": obj.name, "azimuth": a, "polar": polar, "reason": skip.reason,
                                 "message": str(e), "file": e.path})
                continue
            try:
                out = describe_synthetic_view(view.rgb, view.depth_m, view.intrinsics, self.describe, palette=palette)
            except ObjectSkip as e:
                skips.add(e, object=obj.name)
                excluded.append({"object": obj.name, "azimuth": a, "polar": polar, "reason": e.reason,
                                 "message": str(e), "file": str(view_paths(Path(self.root), obj.name, a, polar)[1])})
                continue
            for flip, d in enumerate(out):
                aug = flip if getattr(d, "augmentation", None) is None else int(d.augmentation)
                descs.append(d)
                meta.append((obj.class_id, a, polar, aug))
        arrays = _descriptor_arrays(descs, palette is not None)
        mt = np.array(meta, dtype=np.int64).reshape(-1, 4)
        arrays.update(class_id=mt[:, 0].astype(np.int16), azimuth=mt[:, 1].astype(np.int16),
                      polar=mt[:, 2].astype(np.int16), flip=mt[:, 3].astype(np.int8))
        return UnitResult(arrays=arrays, skips=skips, extra={"object": obj.name, "polar": polar, "excluded": excluded})


# ----------------------------------------------------------------------------------------------------------
# Evaluation frames
# ----------------------------------------------------------------------------------------------------------


def frame_groups(frame_ids: Sequence[str]) -> dict[str, list[str]]:
    """Frame ids grouped by their container (the id up to its last ``/``: a UW-IS video, an OCID sequence),
    groups in first-seen order, frames in reader order."""
    groups: dict[str, list[str]] = {}
    for fid in frame_ids:
        groups.setdefault(fid.rsplit("/", 1)[0] if "/" in fid else "", []).append(fid)
    return groups


def _unit_name(i: int, group: str, batch: int | None) -> str:
    slug = re.sub(r"[^A-Za-z0-9_\-]+", "-", group).strip("-")[:60]
    return f"g{i:04d}" + (f"_{slug}" if slug else "") + ("" if batch is None else f"_b{batch:03d}")


def frame_units(frame_ids: Sequence[str], frames_per_unit: int | None) -> dict[str, tuple[str, list[str]]]:
    """Work units of a frame dataset: unit name -> (group, frame ids). A group (video / sequence) is one unit,
    or consecutive batches of ``frames_per_unit`` frames of it (unit names ``g<i>_<group>_b<j>``)."""
    out: dict[str, tuple[str, list[str]]] = {}
    for i, (group, fids) in enumerate(frame_groups(frame_ids).items()):
        if frames_per_unit is None or len(fids) <= frames_per_unit:
            out[_unit_name(i, group, None)] = (group, fids)
            continue
        for j in range(0, len(fids), frames_per_unit):
            out[_unit_name(i, group, j // frames_per_unit)] = (group, fids[j:j + frames_per_unit])
    return out


def iter_unit_frames(reader: Any, fids: Sequence[str], skips: SkipCounter, excluded: list[dict[str, Any]],
                     strict: bool = False, file_of: Callable[[str], Any] | None = None,
                     corrupt_message: Callable[[Exception, SkipCounter], str] | None = None
                     ) -> Iterator[tuple[str, Any, dict[str, Any]]]:
    """The frame loop of a frame dataset's work unit, shared by :class:`FrameDescriptorStage` and
    :class:`~thor2exp.data.crops.FrameCropStage`: yield ``(frame id, frame, tags)`` for every decodable frame of
    ``fids`` in order (``tags`` = the frame's tags as plain values).

    Per frame, into the unit's ``skips`` counter and ``excluded`` list: a corrupt frame raises when ``strict``;
    otherwise its annotated objects are counted (``reader.load_or_skip``) and one ``corrupt_input`` entry with
    their ``count`` is appended (``message``: ``corrupt_message(error, counter)``, default ``str(error)``; ``file``:
    the file that failed to decode). A decoded frame's own per-object skips (empty masks, unknown classes) are
    counted and appended one entry each (``file``: ``file_of(frame id)``, or None).
    """
    from .frames import FrameDecodeError, record_skips

    for fid in fids:
        local = SkipCounter()
        error = None
        try:  # strict readers raise; lenient ones count (as FrameReader.load_or_skip)
            frame = reader.load(fid)
            record_skips(local, frame)
        except FrameDecodeError as e:
            if strict:
                raise
            error = e  # the file that failed to decode; load_or_skip counts it per annotated object
            frame = reader.load_or_skip(fid, local)
        skips.merge(local)
        if frame is None:  # undecodable frame: counted once per annotated object
            bad = None if error is None else getattr(error, "path", None)
            excluded.append({"frame_id": fid, "instance_id": None, "class_name": None, "reason": "corrupt_input",
                             "count": local.total,
                             "message": str(error) if corrupt_message is None else corrupt_message(error, local),
                             "tags": {"dataset": reader.dataset},
                             "file": bad if bad is not None else (file_of(fid) if file_of else None)})
            continue
        tags = plain_values(dict(frame.tags))
        for skip in frame.skipped:  # empty masks, unknown classes (already counted above)
            excluded.append({"frame_id": fid, "instance_id": skip.context.get("instance"),
                             "class_name": skip.context.get("name"), "reason": skip.reason, "count": 1,
                             "message": str(skip), "tags": tags, "file": file_of(fid) if file_of else None})
        yield fid, frame, tags


class FrameUnits:
    """What the frame-dataset stages (descriptors here, ViT crops in :mod:`thor2exp.data.crops`) share: the reader
    built from ``self.dataset`` / ``self.strict``, its frames cut into units of ``self.frames_per_unit``
    (:func:`frame_units`), the unit lookup and the per-unit input manifests of the cache key. A subclass sets
    ``self.dataset``, ``self.strict``, ``self.frames_per_unit`` (checked by :meth:`check_frames_per_unit`),
    ``unit_label`` (error messages) and ``other_datasets`` (the hint when the dataset is not a frame dataset);
    ``_reader`` / ``_units_cache`` belong in its lazy (not pickled) fields."""

    unit_label = "frame stage"
    other_datasets = "synthetic view libraries use the synthetic stage"

    @staticmethod
    def check_frames_per_unit(frames_per_unit: Any) -> int | None:
        if frames_per_unit is not None and (isinstance(frames_per_unit, bool) or not isinstance(frames_per_unit, int)
                                            or frames_per_unit < 1):
            raise ConfigError(f"frames_per_unit={frames_per_unit!r}: must be a positive integer or null (one unit "
                              f"per video / sequence)")
        return frames_per_unit

    def reader(self):
        if getattr(self, "_reader", None) is None:
            from .frames import FrameReader, build_reader  # the readers' factory: dataset config -> reader

            reader = build_reader({**self.dataset, "strict": self.strict})
            if not isinstance(reader, FrameReader):
                raise ConfigError(f"dataset._target_={self.dataset.get('_target_')!r} is not a frame dataset "
                                  f"(UW-IS / scenes / OCID / YCB real); {self.other_datasets}")
            self._reader = reader
        return self._reader

    def _units(self) -> dict[str, tuple[str, list[str]]]:
        if getattr(self, "_units_cache", None) is None:
            self._units_cache = frame_units(self.reader().frame_ids(), self.frames_per_unit)
        return self._units_cache

    def units(self) -> list[str]:
        return list(self._units())

    def unit_frames(self, unit: str) -> tuple[str, list[str]]:
        """(video / sequence, frame ids) of ``unit``."""
        try:
            return self._units()[unit]
        except KeyError:
            raise ConfigError(f"{self.unit_label}: unknown unit {unit!r}") from None

    def unit_manifests(self) -> dict[str, Any]:
        """Each unit's input files (:meth:`FrameReader.frame_manifest`), for ``KeyInputs.unit_inputs``."""
        r = self.reader()
        return {u: r.frame_manifest(fids) for u, (_, fids) in self._units().items()}


class FrameDescriptorStage(FrameUnits, _LazyStage):
    """Test-time descriptors of every evaluated object of a frame dataset (spec §6.2-§6.4).

    Parameters
    ----------
    dataset: the dataset config (a plain mapping, as ``conf/dataset/<name>.yaml``), turned into a reader by
        ``thor2exp.data.open_reader``; ``strict`` is taken from the argument below.
    describe: ``thor2exp.describe.DescribeParams``.
    colornet, colornet_dir: as :class:`SyntheticDescriptorStage`.
    strict: corrupt frames / unknown classes raise instead of being counted.
    frames_per_unit: frames per work unit (the unit of parallelism, resumption and sharding): a video /
        sequence longer than this is split into consecutive batches; None = one unit per video / sequence.

    Unit = one video / sequence, or a batch of its frames. Arrays per object: ``images``, ``embeddings`` (with a colour network),
    ``n_layers``, ``need_to_flip``, ``class_id`` int16, ``instance_id`` int32, ``frame_index`` int32 (index
    into the unit's ``extra["frames"]``). ``extra`` holds ``frames`` (frame ids and tags), ``objects`` (per
    object: frame, instance id, class name, view facts as JSON) and ``excluded`` (frame, instance id, class
    name when known, reason, message).
    """

    name = "frames"
    unit_label = "frames stage"
    version = 100 + DESCRIBE_VERSION  # the stage's own format (1) and the describe code's version

    def __init__(self, dataset: Mapping[str, Any], describe: Any, colornet: Any = None,
                 colornet_dir: str | Path | None = None, strict: bool = False, frames_per_unit: int | None = 64):
        self.frames_per_unit = self.check_frames_per_unit(frames_per_unit)
        self.dataset = plain_values(dict(dataset))
        self.describe = describe
        self.colornet = colornet
        self.colornet_dir = None if colornet_dir is None else str(colornet_dir)
        self.strict = bool(strict)

    #: skip reasons that a strict reader / computation raises for (a reused entry holding them fails under strict)
    strict_reasons = ("corrupt_input", "empty_mask", "unknown_class")

    def key_inputs(self) -> KeyInputs:
        """Key config = the resolved dataset parameters (:func:`resolved_dataset_config`: every spelling of one
        setting gives one key), the class list, the resolved describe parameters and dtype. Inputs: the
        reader's root-level files are shared; each unit reads the files of its frames."""
        r = self.reader()
        config = {"dataset": resolved_dataset_config(self.dataset, r), "reader": type(r).__name__,
                  "classes": list(r.classes), "describe": self.describe, "dtype": np.dtype(DESCRIPTOR_DTYPE).name}
        return KeyInputs(config=config, upstream=_colornet_key(self.colornet), shared_inputs=r.shared_manifest(),
                         unit_inputs=self.unit_manifests())

    def compute(self, unit: str) -> UnitResult:
        from ..describe import describe_frame

        group, fids = self.unit_frames(unit)
        reader = self.reader()
        classes = list(reader.classes)
        palette = self._get_palette()
        skips = SkipCounter()
        descs: list[Any] = []
        class_id: list[int] = []
        instance_id: list[int] = []
        frame_index: list[int] = []
        frames: list[dict[str, Any]] = []
        objects: list[dict[str, Any]] = []
        excluded: list[dict[str, Any]] = []

        def frame_file(fid: str) -> str | None:
            """The frame's files as one glob (``.../41/images/000000_*``), or its first file."""
            files = [str(f) for f in reader.frame_files(fid)]
            if not files:
                return None
            prefix = os.path.commonprefix(files)
            return prefix + "*" if len(files) > 1 and prefix and not prefix.endswith(os.sep) else files[0]

        def exclude(fid, tags, inst, cname, skip: ObjectSkip):
            skips.add(skip, dataset=tags.get("dataset", "?"), **{k: tags[k] for k in _COND_KEYS if k in tags})
            excluded.append({"frame_id": fid, "instance_id": inst, "class_name": cname, "reason": skip.reason,
                             "count": 1, "message": str(skip), "tags": tags, "file": frame_file(fid)})

        def corrupt_message(error, counter: SkipCounter) -> str:
            return counter.examples.get("corrupt_input", "")

        for fid, frame, tags in iter_unit_frames(reader, fids, skips, excluded, self.strict, file_of=frame_file,
                                                 corrupt_message=corrupt_message):
            fi = len(frames)
            frames.append({"frame_id": fid, "tags": tags, "ignored": {str(k): v for k, v in frame.ignored.items()}})
            ids = sorted(frame.instances)
            if not ids:
                continue
            result = describe_frame(frame.rgb, frame.depth_m, frame.labels, frame.intrinsics, self.describe,
                                    palette=palette, instance_ids=ids)
            for inst, skip in result.skipped:
                exclude(fid, tags, int(inst), frame.instances.get(int(inst)), skip)
            for d in result.objects:
                cname = frame.instances[int(d.instance_id)]
                descs.append(d)
                class_id.append(classes.index(cname))
                instance_id.append(int(d.instance_id))
                frame_index.append(fi)
                objects.append({"frame_id": fid, "instance_id": int(d.instance_id), "class_name": cname,
                                "view": None if d.view is None else d.view.to_dict()})
        arrays = _descriptor_arrays(descs, palette is not None)
        arrays.update(class_id=np.array(class_id, dtype=np.int16), instance_id=np.array(instance_id, dtype=np.int32),
                      frame_index=np.array(frame_index, dtype=np.int32))
        return UnitResult(arrays=arrays, skips=skips,
                          extra={"group": group, "frames": frames, "objects": objects, "excluded": excluded})


#: Dataset config keys that may hold paths of side files: their content enters the key, not the path.
_FILE_KEYS = ("class_map", "ocid_ref")


def _file_digest(value: Any) -> Any:
    from ..hashing import stable_hash

    if isinstance(value, (str, Path)):
        p = Path(value)
        if p.is_file():
            import hashlib

            return {"sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
        if p.is_dir():
            return {"files": [(str(f.relative_to(p)), _file_digest(f)) for f in sorted(p.rglob("*")) if f.is_file()]}
        return {"missing": p.name}
    if isinstance(value, (list, tuple)):
        return [_file_digest(v) for v in value]
    return {"value": stable_hash(value)}


def resolved_dataset_config(dataset: Mapping[str, Any], reader: Any = None) -> dict[str, Any]:
    """The dataset config as it enters a cache key: resolved, so that every spelling of one setting gives one key.

    * ``_target_`` -> the reader's class path (``uwis`` and ``thor2exp.data.uwis.UWISReader`` are one reader);
    * every constructor argument is present, defaults filled in from the reader's signature (an omitted key
      and the key set to its default are one setting); an int given for a float default becomes a float;
    * ``classes`` / ``aliases`` / ``ignored`` -> the reader's resolved class map (``ClassMap.to_dict()``) when
      ``reader`` is given (``aliases: {}`` and ``aliases: null`` resolve alike);
    * without ``root`` and ``strict`` (the per-unit input manifests, relative to the root, cover the data;
      strict changes what raises, not what is stored);
    * side files (class maps, OCID-Ref) replaced by their content hashes.
    """
    import inspect

    from .frames import READER_TARGETS

    cfg = dict(plain_values(dict(dataset)))
    target = cfg.pop("_target_", None)
    by_path = {v.replace(":", "."): v for v in READER_TARGETS.values()}
    spec = READER_TARGETS.get(target) or by_path.get(target)
    out: dict[str, Any] = {"_target_": spec.replace(":", ".") if spec else target}
    params: dict[str, Any] = {}
    if reader is not None:
        sig = inspect.signature(type(reader).__init__)
        params = {n: p.default for n, p in sig.parameters.items()
                  if n != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    for k in sorted(set(params) | set(cfg)):
        if k in ("root", "strict"):
            continue
        default = params.get(k, inspect.Parameter.empty)
        v = cfg.get(k, None if default is inspect.Parameter.empty else plain_values(default))
        if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        out[k] = _file_digest(v) if k in _FILE_KEYS and v is not None else v
    cmap = getattr(reader, "class_map", None)
    if cmap is not None and hasattr(cmap, "to_dict"):
        for k in ("classes", "aliases", "ignored"):
            out.pop(k, None)
        out["class_map_resolved"] = cmap.to_dict()
    return out


def excluded_objects(entry_path: str | Path, units: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Every excluded (skipped) object recorded in the units of an entry folder, in unit order (units that do
    not exist yet, e.g. other shards', are left out). Each item has ``reason``, ``message``, ``file`` (the
    input file, where known) and the object's identity (``object``/``azimuth``/``polar`` or ``frame_id``/
    ``instance_id``/``class_name``), plus ``unit``."""
    import json

    path = Path(entry_path)
    if units is None:
        try:
            units = json.loads((path / "meta.json").read_text())["units"]
        except (OSError, ValueError, KeyError):
            units = sorted(p.name for p in (path / "units").iterdir() if not p.name.startswith(".")) \
                if (path / "units").is_dir() else []
    out = []
    for u in units:
        f = path / "units" / u / "extra.json"
        if not (path / "units" / u / "unit.json").is_file():
            continue
        try:
            extra = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        for x in extra.get("excluded", []):
            out.append({**x, "unit": u})
    return out


def skip_examples(excluded: Sequence[Mapping[str, Any]], per_reason: int = 3) -> dict[str, list[dict[str, Any]]]:
    """The first ``per_reason`` excluded objects of every reason (file, object, message), reasons sorted."""
    out: dict[str, list[dict[str, Any]]] = {}
    for x in excluded:
        lst = out.setdefault(str(x.get("reason")), [])
        if len(lst) < per_reason:
            lst.append(dict(x))
    return dict(sorted(out.items()))


def describe_excluded(x: Mapping[str, Any]) -> str:
    """One line naming an excluded object: its file, the object and the message."""
    if "object" in x:
        what = f"{x['object']} a={x.get('azimuth')} b={x.get('polar')}"
    else:
        what = f"frame {x.get('frame_id')}" + (f" instance {x['instance_id']}" if x.get("instance_id") is not None
                                               else "") + (f" ({x['class_name']})" if x.get("class_name") else "")
    msg = str(x.get("message", ""))
    f = x.get("file")
    return f"{what}: {msg}" if f and f in msg else f"{f or '?'}: {what}: {msg}"


def strict_violations(stage: Any, entry_path: str | Path) -> list[dict[str, Any]]:
    """The excluded objects of an entry that ``stage.strict`` forbids (its ``strict_reasons``); [] when lenient."""
    if not getattr(stage, "strict", False):
        return []
    reasons = list(getattr(stage, "strict_reasons", ("corrupt_input",)))
    bad = [x for x in excluded_objects(entry_path) if x.get("reason") in reasons]
    return sorted(bad, key=lambda x: reasons.index(x["reason"]))  # stable: corrupt inputs first, in unit order


#: Frame tags that become skip-counter tags (conditions).
_COND_KEYS = ("environment", "light", "occlusion", "camera", "category")


def plain_values(obj: Any) -> Any:
    """Config or record values -> JSON-ready builtins (OmegaConf containers, numpy scalars, paths)."""
    obj = to_plain(obj)
    if isinstance(obj, Mapping):
        return {str(k): plain_values(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain_values(v) for v in obj]
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj
