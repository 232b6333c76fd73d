"""Reader of the synthetic view library written by ``thor2-render job=views`` (docs/FORMATS.md).

Layout (names from :mod:`thor2exp.formats.views`)::

    <root>/library.json
    <root>/views/<object>/p<polar:03d>/a<azimuth:03d>_rgb.png     8-bit sRGB, 3 channels
    <root>/views/<object>/p<polar:03d>/a<azimuth:03d>_depth.png   uint16, depth_scale units per metre, 0 = background
    <root>/views/<object>/COMPLETE                                 JSON, written last

Each view is a render of one object from the camera at (azimuth a, polar b) on the view sphere (spec §1.2), in the
OpenCV camera frame, so the metric back-projection of spec §2.3 is X = (c − cx) Z / fx, Y = (r − cy) Z / fy,
Z = depth.
The object pixels are those with depth > 0. Class id = position in ``library.json``'s ``objects``.

>>> lib = SyntheticLibrary("data/views")                       # doctest: +SKIP
>>> for v in lib.views("front", order="reference"):            # doctest: +SKIP
...     v.object_name, v.azimuth, v.polar, v.depth_m.shape
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import reduce
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, DatasetError
from ..formats import views as layout
from ..formats.views import view_paths
from ..hashing import file_manifest
from .frames import FrameDecodeError
from .imageio import read_depth_m, read_json, read_rgb
from .viewsets import TRAINING_FLIPS, ViewSet, sample_keys, view_set

__all__ = ["LibraryObject", "SyntheticView", "SyntheticLibrary", "view_paths"]

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class LibraryObject:
    """One object of the library (an entry of ``library.json``'s ``objects``).

    ``name`` is the folder name under ``views/`` and the class name; ``class_id`` its position; ``hpr_deg`` the
    Panda3D-style (h, p, r) orientation it was rendered with (spec §1.1, Appendix A); ``scale`` the mesh scale;
    ``extent_m`` the AABB extent (x, y, z) in metres of the mesh in that pose (``None`` in libraries rendered
    before the renderer recorded it).
    """

    name: str
    class_id: int
    mesh: str
    hpr_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    class_name: str = ""
    extent_m: tuple[float, float, float] | None = None


@dataclass(frozen=True, eq=False)
class SyntheticView:
    """One rendered view.

    rgb: (H, W, 3) uint8 sRGB; depth_m: (H, W) float32 metres, 0 = background; azimuth / polar: degrees;
    intrinsics: the render camera (OpenCV frame).
    """

    object_name: str
    class_id: int
    azimuth: int
    polar: int
    rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: Intrinsics

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool object pixels (depth > 0)."""
        return self.depth_m > 0


def _int_list(values: Any, key: str, path: Path) -> tuple[int, ...]:
    if not isinstance(values, list) or not values:
        raise DatasetError(path, f"`{key}` must be a non-empty list of whole degrees")
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or float(v) != int(v):
            raise DatasetError(path, f"`{key}` holds {v!r}; expected whole degrees (integers)")
        out.append(int(v))
    if len(set(out)) != len(out):
        raise DatasetError(path, f"`{key}` has duplicate angles")
    return tuple(sorted(out))


class SyntheticLibrary:
    """The synthetic view library at ``root`` (verified on construction).

    Parameters
    ----------
    root:
        Folder holding ``library.json``.
    require_complete:
        Every object must have its ``COMPLETE`` marker (an interrupted render otherwise raises DatasetError
        naming the object); ``False`` accepts incomplete objects (missing views then raise on load).
    check_files:
        Also check that every view's two files exist (one ``stat`` per file; ~0.1 s per 10k files).

    Attributes: ``objects`` (tuple of :class:`LibraryObject` in class order), ``classes`` (their class names),
    ``intrinsics``, ``depth_scale`` (units per metre), ``azimuths`` / ``polars`` (degrees, ascending),
    ``camera`` (the raw ``camera`` mapping, incl. ``radius_m``), ``lighting``.
    """

    def __init__(self, root: str | Path, require_complete: bool = True, check_files: bool = False):
        self.root = Path(root)
        self.require_complete = bool(require_complete)
        self.check_files = bool(check_files)
        self.verify()

    # -- verification ---------------------------------------------------------------------------------------
    def verify(self) -> None:
        """Check library.json and the per-object folders (raises DatasetError naming the bad path)."""
        if not self.root.is_dir():
            raise DatasetError(self.root, "synthetic view library folder is missing; render one with "
                                          "`thor2-render job=views` or point `root` at it")
        path = self.root / layout.LIBRARY_JSON
        if not path.is_file():
            raise DatasetError(path, "missing; expected the library manifest written by `thor2-render job=views` "
                                     "(docs/FORMATS.md)")
        meta = read_json(path, error=DatasetError)
        if not isinstance(meta, dict):
            raise DatasetError(path, "expected a JSON object with format, version, camera, depth_scale, "
                                     "azimuths_deg, polars_deg, objects")
        if meta.get("format") != layout.FORMAT:
            raise DatasetError(path, f"`format` is {meta.get('format')!r}; expected {layout.FORMAT!r}")
        if meta.get("version") != layout.VERSION:
            raise DatasetError(path, f"`version` is {meta.get('version')!r}; this reader reads version "
                                     f"{layout.VERSION}; re-render the library")
        for key in ("camera", "depth_scale", "azimuths_deg", "polars_deg", "objects"):
            if key not in meta:
                raise DatasetError(path, f"missing key `{key}`")
        cam = meta["camera"]
        if not isinstance(cam, dict) or any(k not in cam for k in _CAMERA_KEYS):
            raise DatasetError(path, f"`camera` must hold {list(_CAMERA_KEYS)}")
        try:
            self.intrinsics = Intrinsics(float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]),
                                         int(cam["width"]), int(cam["height"]))
        except (ConfigError, TypeError, ValueError) as e:
            raise DatasetError(path, f"`camera` is invalid: {e}") from None
        self.camera = dict(cam)
        ds = meta["depth_scale"]
        if isinstance(ds, bool) or not isinstance(ds, (int, float)) or not ds > 0:
            raise DatasetError(path, f"`depth_scale` is {ds!r}; expected a positive number of units per metre")
        self.depth_scale = float(ds)
        self.azimuths = _int_list(meta["azimuths_deg"], "azimuths_deg", path)
        self.polars = _int_list(meta["polars_deg"], "polars_deg", path)
        if any(not 0 <= a < 360 for a in self.azimuths) or any(not 0 <= b <= 180 for b in self.polars):
            raise DatasetError(path, "angles out of range: azimuths must lie in [0, 360), polars in [0, 180]")
        self.lighting = meta.get("lighting", {})
        objs = meta["objects"]
        if not isinstance(objs, list) or not objs:
            raise DatasetError(path, "`objects` must be a non-empty list")
        out: list[LibraryObject] = []
        for i, o in enumerate(objs):
            where = f"objects[{i}]"
            if not isinstance(o, dict) or "name" not in o:
                raise DatasetError(path, f"{where} must be a mapping with at least `name`")
            name = str(o["name"])
            if not _NAME_RE.match(name):
                raise DatasetError(path, f"{where}.name {name!r} is not a valid folder name")
            cid = o.get("class_id", i)
            if cid != i:
                raise DatasetError(path, f"{where} ({name}) has class_id {cid!r}; class id must equal the position "
                                         f"in `objects` ({i})")
            hpr = o.get("hpr_deg", [0, 0, 0])
            if not isinstance(hpr, (list, tuple)) or len(hpr) != 3:
                raise DatasetError(path, f"{where}.hpr_deg must be three numbers (h, p, r) in degrees")
            ext = o.get("extent_m")
            if ext is not None:
                if (not isinstance(ext, list) or len(ext) != 3 or any(isinstance(x, bool) or not isinstance(x, (
                        int, float)) or not math.isfinite(x) or x <= 0 for x in ext)):
                    raise DatasetError(path, f"{where}.extent_m is {ext!r}; expected three positive numbers (metres)")
                ext = tuple(float(x) for x in ext)
            try:
                out.append(LibraryObject(name, i, str(o.get("mesh", "")), tuple(float(x) for x in hpr),
                                         float(o.get("scale", 1.0)), str(o.get("class", name)), ext))
            except (TypeError, ValueError) as e:
                raise DatasetError(path, f"{where} is malformed: {e}") from None
        names = [o.name for o in out]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise DatasetError(path, f"duplicate object names in `objects`: {dup}")
        self.objects: tuple[LibraryObject, ...] = tuple(out)
        self._by_name = {o.name: o for o in out}
        for o in out:
            d = layout.object_dir(self.root, o.name)
            if not d.is_dir():
                raise DatasetError(d, f"missing view folder of object {o.name!r}; re-run the render for it")
            marker = d / layout.COMPLETE
            if not marker.is_file():
                if self.require_complete:
                    raise DatasetError(marker, f"missing: the render of {o.name!r} did not finish; re-run "
                                               f"`thor2-render job=views` (it resumes) or pass require_complete=False")
            else:
                info = read_json(marker, error=DatasetError)
                if not isinstance(info, dict):
                    raise DatasetError(marker, "expected a JSON object")
            if self.check_files:
                for b in self.polars:
                    for a in self.azimuths:
                        for p in view_paths(self.root, o.name, a, b):
                            if not p.is_file():
                                raise DatasetError(p, f"missing view file of {o.name!r} (a={a}, b={b})")

    # -- properties -----------------------------------------------------------------------------------------
    @property
    def classes(self) -> tuple[str, ...]:
        """Class names in class-id order (``class`` key of an object when given, else its ``name``)."""
        return tuple(o.class_name or o.name for o in self.objects)

    @property
    def extents(self) -> dict[str, tuple[float, float, float]]:
        """Class name -> the AABB extent (x, y, z) in metres of its mesh in the rendered pose (``extent_m`` of
        ``library.json``), for the objects that record one."""
        return {o.class_name or o.name: o.extent_m for o in self.objects if o.extent_m is not None}

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    def object(self, name: str) -> LibraryObject:
        try:
            return self._by_name[name]
        except KeyError:
            raise ConfigError(f"objects: {name!r} is not in the library; choose from {list(self._by_name)}") from None

    def _polar_grid(self) -> tuple[int, ...]:
        """The library's polars extended to the full 0–180 sphere of the same step (adds the poles the renderer
        leaves out), so that ``order="reference"`` sees the reference trainer's candidate lists."""
        b = self.polars
        if len(b) < 2:
            return b
        step = reduce(math.gcd, [y - x for x, y in zip(b, b[1:])])
        if step > 0 and b[0] % step == 0:
            return tuple(sorted(set(b) | set(range(0, 181, step))))
        return b

    def view_set(self, name: str | ViewSet = "all", order: str = "sorted") -> ViewSet:
        """The view set ``name`` on this library's grid (spec §5.1), limited to the rendered angles."""
        if isinstance(name, ViewSet):
            missing = [(a, b) for a, b in name.pairs() if a not in self.azimuths or b not in self.polars]
            if missing:
                raise ConfigError(f"view set {name.name!r} holds {len(missing)} views that this library did not "
                                  f"render, e.g. (a, b) = {missing[0]}")
            return name
        return view_set(name, self.azimuths, self._polar_grid(), order).restrict(self.azimuths, self.polars)

    # -- access ---------------------------------------------------------------------------------------------
    def _select(self, objects: Sequence[str] | None) -> tuple[LibraryObject, ...]:
        if objects is None:
            return self.objects
        if isinstance(objects, str):
            objects = [objects]
        return tuple(self.object(n) for n in objects)

    def view_keys(self, view_set: str | ViewSet = "all", objects: Sequence[str] | None = None,
                  order: str = "sorted") -> list[tuple[str, int, int]]:
        """(object, azimuth, polar) of every selected view: objects in class order, then b, then a (spec §5.2)."""
        vs = self.view_set(view_set, order)
        return [(o.name, a, b) for o in self._select(objects) for b in vs.polars for a in vs.azimuths]

    def sample_keys(self, view_set: str | ViewSet = "all", objects: Sequence[str] | None = None,
                    order: str = "sorted", flips: Sequence[int] = TRAINING_FLIPS) -> list[tuple[str, int, int, int]]:
        """Training samples (object, azimuth, polar, flip) in the reference sample order (spec §5.2)."""
        vs = self.view_set(view_set, order)
        return sample_keys(vs, [o.name for o in self._select(objects)], flips)

    def load_view(self, obj: str, azimuth: int, polar: int) -> SyntheticView:
        """Decode one view; a missing or corrupt file raises DatasetError / FrameDecodeError naming it."""
        o = self.object(obj)
        if azimuth not in self.azimuths or polar not in self.polars:
            raise ConfigError(f"view (a={azimuth}, b={polar}) is not on this library's grid")
        rgb_p, depth_p = view_paths(self.root, o.name, azimuth, polar)
        for p in (rgb_p, depth_p):
            if not p.is_file():
                raise DatasetError(p, f"missing view file of {o.name!r} (a={azimuth}, b={polar}); re-run the render")
        shape = (self.intrinsics.height, self.intrinsics.width)
        rgb = read_rgb(rgb_p, shape=shape, error=FrameDecodeError)
        depth = read_depth_m(depth_p, units_per_m=self.depth_scale, shape=shape, error=FrameDecodeError)
        return SyntheticView(o.name, o.class_id, int(azimuth), int(polar), rgb, depth, self.intrinsics)

    def views(self, view_set: str | ViewSet = "all", objects: Sequence[str] | None = None,
              order: str = "sorted") -> Iterator[SyntheticView]:
        """Lazily yield the views of ``view_set`` for ``objects`` (default all), in :meth:`view_keys` order."""
        for name, a, b in self.view_keys(view_set, objects, order):
            yield self.load_view(name, a, b)

    def manifest(self, objects: Sequence[str] | None = None, view_set: str | ViewSet = "all"
                 ) -> list[tuple[str, int, int]]:
        """(relative path, size, mtime_ns) of library.json, the COMPLETE markers and every selected view file."""
        files = [self.root / layout.LIBRARY_JSON]
        keys = self.view_keys(view_set, objects)
        for name in dict.fromkeys(k[0] for k in keys):
            marker = layout.object_dir(self.root, name) / layout.COMPLETE
            if marker.is_file():
                files.append(marker)
        for name, a, b in keys:
            for p in view_paths(self.root, name, a, b):
                if not p.is_file():
                    raise DatasetError(p, f"missing view file of {name!r} (a={a}, b={b})")
                files.append(p)
        return file_manifest(files, root=self.root)
