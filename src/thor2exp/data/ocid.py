"""Reader of OCID (Suchi et al., ICRA 2019): the ARID20 / ARID10 / YCB10 layout; THOR2 Table I uses YCB10.

Layout (datasets.md)::

    <root>/ARID20/{floor,table}/{bottom,top}/seqNN/{rgb,depth,label,pcd}/<stem>.{png|pcd}
    <root>/ARID10/{floor,table}/{bottom,top}/{box,curved,fruits,mixed,non-fruits}/seqNN/...
    <root>/YCB10/{floor,table}/{bottom,top}/{cuboid,curved,mixed}/seqNN/...

The same ``<stem>`` (``result_<YYYY-MM-DD-hh-mm-ss>``) names a frame in every folder. Other folders inside a
sequence are ignored. 640 x 480; rgb 8-bit (a standard PNG written by OpenCV; returned as R, G, B); depth uint16 mm,
0 = invalid; label uint16 with 0 = no depth, 1 = background / floor, 2 = table (table sequences only), objects above
that; pcd = organised PCL cloud (x y z rgb label) with NaN for invalid pixels. ``bottom`` / ``top`` = the paper's
lower / upper camera [I].

:attr:`Frame.labels` is normalised to the project's convention: 0 for every non-object label (0, 1 and, in table
sequences, 2), object ids unchanged.

Classes. OCID has no class file: per-instance classes come from ``class_map`` (a mapping or a YAML / JSON file
``{"<subset>/<location>/<camera>/[<group>/]seqNN": {instance_id: class_name}}``) and / or ``ocid_ref`` (OCID-Ref JSON
files whose entries carry ``scene_path``, ``sub_dataset``, ``scene_instance_id``, ``class``; the instance id is
taken as the label value plus ``ref_id_offset`` [I]). Names go through the alias table to the model's classes;
instances without a class, or with a name nothing maps, are counted (``unknown_class``), never silently dropped.

Points. ``points_from="pcd"`` takes the organised cloud (exact per-pixel XYZ), ``"depth"`` leaves
:attr:`Frame.points` ``None`` (back-project ``depth_m`` with the intrinsics), ``"auto"`` uses the pcd when the
sequence has a ``pcd`` folder. ``fit_intrinsics=True`` fits fx, fy, cx, cy per frame to the pcd by least squares
(OCID has no official intrinsics; the default is the third-party 570.3422 / 319.5 / 239.5 camera [I]).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, DatasetError, ObjectSkip, UnknownClass
from .frames import ClassMap, Frame, FrameReader, check_filter
from .imageio import label_ids, read_depth_m, read_json, read_label_image, read_rgb, read_yaml
from .pcd import read_organized_points
from .uwis import UWIS_CLASSES
from .ycb import default_aliases

__all__ = ["OCID_SUBSETS", "OCID_GROUPS", "OCID_LOCATIONS", "OCID_CAMERAS", "CAMERA_NAMES", "fit_intrinsics",
           "load_class_map", "parse_ocid_ref", "OCIDReader"]

OCID_SUBSETS = ("ARID20", "ARID10", "YCB10")
#: Scene groups per subset (ARID20 has none).
OCID_GROUPS = {"ARID20": (), "ARID10": ("box", "curved", "fruits", "mixed", "non-fruits"),
               "YCB10": ("cuboid", "curved", "mixed")}
OCID_LOCATIONS = ("floor", "table")
OCID_CAMERAS = ("bottom", "top")
#: Folder -> the paper's Table I name [I].
CAMERA_NAMES = {"bottom": "lower", "top": "upper"}
_SEQ_RE = re.compile(r"^seq\d+$")
_FOLDERS = ("rgb", "depth", "label", "pcd")


def fit_intrinsics(points: np.ndarray) -> Intrinsics | None:
    """Least-squares pinhole intrinsics of an organised cloud.

    points: (H, W, 3) metres, NaN = invalid. For every valid pixel (r, c) with z > 0: c = fx·x/z + cx and
    r = fy·y/z + cy, solved independently. Returns ``None`` with fewer than 10 valid pixels or a degenerate fit.
    """
    H, W = points.shape[:2]
    rows, cols = np.mgrid[0:H, 0:W]
    p = points.reshape(-1, 3).astype(np.float64)
    ok = np.isfinite(p).all(axis=1) & (p[:, 2] > 0)
    if ok.sum() < 10:
        return None
    u = p[ok, 0] / p[ok, 2]
    v = p[ok, 1] / p[ok, 2]
    c = cols.reshape(-1)[ok].astype(np.float64)
    r = rows.reshape(-1)[ok].astype(np.float64)

    def line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
        # ordinary least squares y = f x + o (closed form; centred sums for accuracy)
        xm, ym = x.mean(), y.mean()
        var = float(np.dot(x - xm, x - xm))
        f = float(np.dot(x - xm, y - ym)) / var if var > 0 else float("nan")
        return f, float(ym - f * xm)

    fx, cx = line(u, c)
    fy, cy = line(v, r)
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        return None
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(W), int(H))


def _seq_key(s: str) -> str:
    return "/".join(p for p in str(s).replace("\\", "/").split("/") if p)


def load_class_map(source: str | Path | Mapping[str, Mapping[Any, str]]) -> dict[str, dict[int, str]]:
    """``{sequence: {instance_id: class}}`` from a mapping or a YAML / JSON file (JSON keys may be strings)."""
    path = None
    if isinstance(source, (str, Path)):
        path = Path(source)
        reader = read_json if path.suffix.lower() == ".json" else read_yaml
        data = reader(path, error=DatasetError)
    else:
        data = source
    where = path if path is not None else Path("class_map")
    if not isinstance(data, Mapping):
        raise DatasetError(where, "expected a mapping {sequence path: {instance id: class name}}")
    out: dict[str, dict[int, str]] = {}
    for seq, inst in data.items():
        if not isinstance(inst, Mapping):
            raise DatasetError(where, f"entry {seq!r} must map instance ids to class names")
        m: dict[int, str] = {}
        for k, v in inst.items():
            try:
                kid = int(k)
            except (TypeError, ValueError):
                raise DatasetError(where, f"entry {seq!r}: instance id {k!r} is not an integer") from None
            if not isinstance(v, str):
                raise DatasetError(where, f"entry {seq!r}: class of instance {k!r} must be a string, got {v!r}")
            m[kid] = v
        out[_seq_key(seq)] = m
    return out


def parse_ocid_ref(paths: str | Path | Iterable[str | Path], id_offset: int = 0) -> dict[str, dict[int, str]]:
    """OCID-Ref JSON file(s) -> ``{sequence: {label value: class}}``.

    Entries (a list, or the values of a dict) need ``scene_path`` (e.g. ``YCB10/table/top/curved/seq13/rgb/x.png``),
    ``scene_instance_id`` and ``class``; ``sub_dataset`` is prepended when ``scene_path`` does not start with a
    subset. A conflicting class for the same instance raises DatasetError.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out: dict[str, dict[int, str]] = {}
    for path in map(Path, paths):
        data = read_json(path, error=DatasetError)
        entries = list(data.values()) if isinstance(data, dict) else data
        if not isinstance(entries, list):
            raise DatasetError(path, "expected a JSON list or object of OCID-Ref entries")
        for i, e in enumerate(entries):
            if not isinstance(e, dict) or not all(k in e for k in ("scene_path", "scene_instance_id", "class")):
                raise DatasetError(path, f"entry {i} lacks scene_path / scene_instance_id / class")
            parts = _seq_key(e["scene_path"]).split("/")
            idx = next((j for j, p in enumerate(parts) if _SEQ_RE.match(p)), None)
            if idx is None:
                raise DatasetError(path, f"entry {i}: scene_path {e['scene_path']!r} has no seqNN component")
            parts = parts[:idx + 1]
            sub = e.get("sub_dataset")
            if parts[0] not in OCID_SUBSETS and sub:
                parts = [str(sub)] + parts
            seq = "/".join(parts)
            try:
                k = int(e["scene_instance_id"]) + int(id_offset)
            except (TypeError, ValueError):
                raise DatasetError(path, f"entry {i}: scene_instance_id {e['scene_instance_id']!r} is not an "
                                         f"integer") from None
            cls = str(e["class"])
            prev = out.setdefault(seq, {}).get(k)
            if prev is not None and prev != cls:
                raise DatasetError(path, f"entry {i}: instance {k} of {seq} is both {prev!r} and {cls!r}")
            out[seq][k] = cls
    return out


class OCIDReader(FrameReader):
    """OCID frames with per-instance classes.

    Parameters
    ----------
    root: the OCID root (holding ``ARID20/``, ``ARID10/``, ``YCB10/``).
    subsets, locations, cameras, groups: filters (``cameras`` also accepts ``lower`` / ``upper``); ``None`` = all.
    sequences: explicit sequence paths relative to root (intersected with the filters).
    classes, aliases, ignored: the model's classes (default UW-IS's 17), alias table (default: the YCB -> UW-IS
        aliases whose targets are in ``classes``) and names to ignore.
    class_map, ocid_ref, ref_id_offset: the per-instance class sources (at least one is required).
    points_from: ``pcd`` | ``depth`` | ``auto``.
    intrinsics, fit_intrinsics: camera (default :meth:`Intrinsics.ocid_default`), or a per-frame fit to the pcd.
    depth_units_per_m: depth PNG scale (1000 = mm).
    swap_rb: set when the rgb PNGs hold B and R swapped.
    strict: raise on corrupt frames and unknown classes instead of counting them.
    """

    dataset = "ocid"

    def __init__(self, root: str | Path, subsets: Sequence[str] | None = ("YCB10",),
                 locations: Sequence[str] | None = None, cameras: Sequence[str] | None = None,
                 groups: Sequence[str] | None = None, sequences: Sequence[str] | None = None,
                 classes: Sequence[str] | None = None, aliases: Mapping[str, str] | None = None,
                 ignored: Sequence[str] = (), class_map: str | Path | Mapping | None = None,
                 ocid_ref: str | Path | Sequence[str | Path] | None = None, ref_id_offset: int = 0,
                 points_from: str = "auto", intrinsics: Intrinsics | Mapping[str, Any] | None = None,
                 fit_intrinsics: bool = False, depth_units_per_m: float = 1000.0, swap_rb: bool = False,
                 strict: bool = False):
        self.subsets = check_filter("subsets", subsets, OCID_SUBSETS)
        self.locations = check_filter("locations", locations, OCID_LOCATIONS)
        if cameras is not None:
            by_name = {v: k for k, v in CAMERA_NAMES.items()}
            cameras = [by_name.get(c, c) for c in ([cameras] if isinstance(cameras, str) else cameras)]
        self.cameras = check_filter("cameras", cameras, OCID_CAMERAS)
        all_groups = sorted({g for gs in OCID_GROUPS.values() for g in gs})
        self.groups = check_filter("groups", groups, all_groups)
        self._sequences = None if sequences is None else {_seq_key(s) for s in
                                                          ([sequences] if isinstance(sequences, str) else sequences)}
        if points_from not in ("pcd", "depth", "auto"):
            raise ConfigError(f"points_from: {points_from!r}; choose 'pcd', 'depth' or 'auto'")
        self.points_from = points_from
        if fit_intrinsics and points_from == "depth":
            raise ConfigError("fit_intrinsics needs the organised pcd; set points_from to 'pcd' or 'auto'")
        self.fit = bool(fit_intrinsics)
        if intrinsics is None:
            intrinsics = Intrinsics.ocid_default()
        elif not isinstance(intrinsics, Intrinsics):
            intrinsics = Intrinsics.from_dict(dict(intrinsics))
        self.intrinsics: Intrinsics = intrinsics
        if isinstance(depth_units_per_m, bool) or not depth_units_per_m > 0:
            raise ConfigError(f"depth_units_per_m: {depth_units_per_m!r} must be > 0")
        self.depth_units_per_m = float(depth_units_per_m)
        self.swap_rb = bool(swap_rb)
        classes = tuple(classes) if classes is not None else UWIS_CLASSES
        self.class_map = ClassMap(classes, default_aliases(classes) if aliases is None else dict(aliases),
                                  tuple(ignored))
        if class_map is None and ocid_ref is None:
            raise ConfigError("OCID has no class file: give `class_map` ({sequence: {instance id: class}}) and/or "
                              "`ocid_ref` (OCID-Ref JSON files); see docs/datasets.md")
        self._class_sources: list[Path] = []
        instance_classes: dict[str, dict[int, str]] = {}
        if ocid_ref is not None:
            refs = [ocid_ref] if isinstance(ocid_ref, (str, Path)) else list(ocid_ref)
            self._class_sources += [Path(p) for p in refs]
            instance_classes = parse_ocid_ref(refs, ref_id_offset)
        if class_map is not None:
            if isinstance(class_map, (str, Path)):
                self._class_sources.append(Path(class_map))
            for seq, m in load_class_map(class_map).items():
                cur = instance_classes.setdefault(seq, {})
                for k, v in m.items():
                    if k in cur and cur[k] != v:
                        raise DatasetError(class_map if isinstance(class_map, (str, Path)) else "class_map",
                                           f"instance {k} of {seq}: class {v!r} conflicts with OCID-Ref's {cur[k]!r}")
                    cur[k] = v
        self.instance_classes = instance_classes
        self._frames: dict[str, dict[str, Any]] = {}
        super().__init__(root, strict=strict)

    @property
    def classes(self) -> tuple[str, ...]:
        return self.class_map.classes

    # -- scanning -------------------------------------------------------------------------------------------
    def _sequence_dirs(self) -> list[tuple[str, str, str, str | None, Path]]:
        out = []
        present = [s for s in OCID_SUBSETS if (self.root / s).is_dir()]
        if not present:
            raise DatasetError(self.root, f"no OCID subset folder found; expected one of {list(OCID_SUBSETS)} "
                                          f"under the OCID root")
        wanted = self.subsets or OCID_SUBSETS
        missing = [s for s in wanted if s not in present]
        if self.subsets is not None and missing:
            raise DatasetError(self.root / missing[0], f"missing subset folder; expected <root>/{missing[0]}/"
                                                       f"{{floor,table}}/{{bottom,top}}/...")
        for sub in wanted:
            if sub not in present:
                continue
            for loc in (self.locations or OCID_LOCATIONS):
                for cam in (self.cameras or OCID_CAMERAS):
                    base = self.root / sub / loc / cam
                    if not base.is_dir():
                        continue
                    if OCID_GROUPS[sub]:
                        for gdir in sorted(p for p in base.iterdir() if p.is_dir()):
                            if self.groups is not None and gdir.name not in self.groups:
                                continue
                            for sdir in sorted(p for p in gdir.iterdir() if p.is_dir() and _SEQ_RE.match(p.name)):
                                out.append((sub, loc, cam, gdir.name, sdir))
                    else:
                        for sdir in sorted(p for p in base.iterdir() if p.is_dir() and _SEQ_RE.match(p.name)):
                            out.append((sub, loc, cam, None, sdir))
        return out

    def _scan(self) -> list[str]:
        ids: list[str] = []
        self._frames = {}
        seen: set[str] = set()
        for sub, loc, cam, group, sdir in self._sequence_dirs():
            seq = sdir.relative_to(self.root).as_posix()
            if self._sequences is not None and seq not in self._sequences:
                continue
            seen.add(seq)
            for folder in ("rgb", "depth", "label"):
                if not (sdir / folder).is_dir():
                    raise DatasetError(sdir / folder, f"missing; every OCID sequence holds "
                                                      f"{{rgb,depth,label,pcd}}/<stem>.png|.pcd")
            has_pcd = (sdir / "pcd").is_dir()
            use_pcd = self.points_from == "pcd" or (self.points_from == "auto" and has_pcd)
            if use_pcd and not has_pcd:
                raise DatasetError(sdir / "pcd", "missing; points_from='pcd' needs the organised clouds "
                                                 "(or use points_from='depth')")
            stems = sorted(p.stem for p in (sdir / "rgb").glob("*.png"))
            if not stems:
                raise DatasetError(sdir / "rgb", "holds no frames; expected result_<date>.png files")
            for stem in stems:
                files = {"rgb": sdir / "rgb" / f"{stem}.png", "depth": sdir / "depth" / f"{stem}.png",
                         "label": sdir / "label" / f"{stem}.png"}
                if use_pcd:
                    files["pcd"] = sdir / "pcd" / f"{stem}.pcd"
                for kind, p in files.items():
                    if not p.is_file():
                        raise DatasetError(p, f"missing sibling file of frame {stem} in {seq}; each frame needs "
                                              f"{', '.join(f'{k}/{stem}' for k in files)}")
            for index, stem in enumerate(stems):
                fid = f"{seq}/{stem}"
                self._frames[fid] = dict(subset=sub, location=loc, camera=cam, group=group, sequence=seq,
                                         stem=stem, index=index, use_pcd=use_pcd, dir=sdir)
                ids.append(fid)
        if self._sequences is not None:
            missing = sorted(self._sequences - seen)
            if missing:
                raise DatasetError(self.root / missing[0], "requested sequence is missing or excluded by the "
                                                           "subset / location / camera / group filters")
        return ids

    def _files(self, frame_id: str) -> dict[str, Path]:
        f = self._frames[frame_id]
        d, s = f["dir"], f["stem"]
        files = {"rgb": d / "rgb" / f"{s}.png", "depth": d / "depth" / f"{s}.png", "label": d / "label" / f"{s}.png"}
        if f["use_pcd"]:
            files["pcd"] = d / "pcd" / f"{s}.pcd"
        return files

    def _frame_files(self, frame_id: str) -> list[Path]:
        return list(self._files(frame_id).values())

    def _extra_files(self) -> list[Path]:
        return [p for p in self._class_sources if p.is_file()]

    def _n_annotated(self, frame_id: str) -> int:
        return self._frames[frame_id]["index"] + 1  # each frame adds one object

    def background_max(self, location: str) -> int:
        """Largest non-object label: 1 on the floor (0 no depth, 1 floor), 2 on a table (2 = table)."""
        return 2 if location == "table" else 1

    # -- decoding -------------------------------------------------------------------------------------------
    def _load(self, frame_id: str) -> Frame:
        f = self._frames[frame_id]
        files = self._files(frame_id)
        shape = (self.intrinsics.height, self.intrinsics.width)
        rgb = read_rgb(files["rgb"], swap_rb=self.swap_rb, shape=shape)
        depth = read_depth_m(files["depth"], units_per_m=self.depth_units_per_m, shape=shape)
        raw = read_label_image(files["label"], dtypes=(np.uint16, np.uint8), shape=shape)
        labels = np.where(raw > self.background_max(f["location"]), raw, 0).astype(np.int32)
        points = read_organized_points(files["pcd"], shape) if f["use_pcd"] else None
        intr = self.intrinsics
        fitted = False
        if self.fit and points is not None:
            fit = fit_intrinsics(points)
            if fit is not None:
                intr, fitted = fit, True
        classes = self.instance_classes.get(f["sequence"], {})
        instances: dict[int, str] = {}
        ignored: dict[int, str] = {}
        names: dict[int, str] = {}
        skipped: list[ObjectSkip] = []
        ctx = dict(frame=frame_id, sequence=f["sequence"])
        where = self._class_sources[0] if self._class_sources else self.root
        for k in label_ids(labels):
            name = classes.get(k)
            if name is None:
                self._object_skip(UnknownClass(f"instance {k} of {f['sequence']} has no class in class_map / "
                                               f"ocid_ref", instance=k, **ctx), where, skipped)
                continue
            names[k] = name
            try:
                cls = self.class_map.resolve(name)
            except UnknownClass:
                self._object_skip(UnknownClass(f"class name {name!r} (instance {k}) is not a model class, an "
                                               f"ignored class or an alias; add it to `aliases`", name=name,
                                               instance=k, **ctx), where, skipped)
                continue
            if cls is None:
                ignored[k] = name
            else:
                instances[k] = cls
        tags = {"dataset": self.dataset, "subset": f["subset"], "location": f["location"], "camera": f["camera"],
                "camera_name": CAMERA_NAMES[f["camera"]], "group": f["group"], "sequence": f["sequence"],
                "stem": f["stem"], "index": f["index"], "intrinsics_fitted": fitted}
        return Frame(rgb=rgb, depth_m=depth, labels=labels, intrinsics=intr, instances=instances, frame_id=frame_id,
                     tags=tags, points=points, ignored=ignored, source_names=names, skipped=tuple(skipped))
