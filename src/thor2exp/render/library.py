"""Render THOR's view sphere for a set of objects into the synthetic view library (docs/FORMATS.md).

Layout (``<root>`` = ``out_root``; names from :mod:`thor2exp.formats.views`)::

    library.json                                   global camera / sphere / lighting + the object list
    meshes/<object>/textured.{obj,mtl}, texture_map.png   in-memory (procedural) objects only
    views/<object>/p<polar:03d>/a<azimuth:03d>_rgb.png     8-bit sRGB
    views/<object>/p<polar:03d>/a<azimuth:03d>_depth.png   uint16, depth_scale units per metre, 0 = background
    views/<object>/.render_key                     JSON: the object's render key (written before its first view)
    views/<object>/COMPLETE                        JSON, written last, once every view exists

Guarantees: resumable (a view whose two PNGs exist is never rendered again; every file is written through a
temporary file + ``os.replace``), deterministic (identical parameters and meshes give identical bytes; no
time stamps in any file), and safe against stale data (an object whose render key - global parameters, mesh
file contents, hpr, scale - changed has its old views removed and re-rendered; a ``library.json`` with
different global parameters is refused). Parallel over views with a process pool; each worker builds its own
``RaycastingScene`` per object and runs Open3D with ``threads_per_worker`` threads.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Sequence

import numpy as np

from ..config import params_to_dict
from ..errors import ConfigError, DatasetError
from ..formats import views as layout
from ..formats.views import view_files
from ..hashing import stable_hash
from .mesh import ObjectSpec, atomic_write_bytes, load_textured_obj, mesh_files_hash, object_pose, write_textured_obj
from .raycast import Renderer, RenderResult
from .sphere import ViewSphereParams, sphere_camera, view_grid

__all__ = [
    "LibrarySummary",
    "render_view_library",
    "encode_view",
    "posed_extent",
]

_RENDER_STAGE_VERSION = 1  # bump when the renderer's output for identical inputs changes


@dataclass(frozen=True)
class LibrarySummary:
    """What one :func:`render_view_library` call did.

    rendered / skipped : views rendered now / found complete on disk.
    per_object : name -> {"rendered", "skipped", "stale_removed" (number of stale view files deleted)}.
    seconds : wall time of the whole call (pool start-up included).
    """

    root: Path
    n_objects: int
    n_views_total: int
    rendered: int
    skipped: int
    seconds: float
    per_object: dict = field(default_factory=dict)

    @property
    def views_per_second(self) -> float:
        return self.rendered / self.seconds if self.seconds > 0 else float("nan")


def encode_view(result: RenderResult, depth_scale: int) -> tuple[bytes, bytes]:
    """PNG bytes (rgb 8-bit 3-channel, depth uint16 = round(z * depth_scale), 0 = background)."""
    import cv2

    z = result.depth.astype(np.float64) * depth_scale
    if z.size and z.max() > 65535:
        raise ConfigError(f"depth {result.depth.max():.3f} m overflows uint16 at depth_scale={depth_scale}; "
                          "lower render.views.depth_scale")
    d16 = np.rint(z).astype(np.uint16)
    d16[result.depth <= 0] = 0
    ok1, rgb_png = cv2.imencode(".png", np.ascontiguousarray(result.rgb[:, :, ::-1]))
    ok2, depth_png = cv2.imencode(".png", d16)
    if not (ok1 and ok2):  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    return rgb_png.tobytes(), depth_png.tobytes()


# ----------------------------------------------------------------------------------------------------------------------
# Worker side (runs in the pool processes, or in-process when workers <= 1)


@dataclass(frozen=True)
class _Task:
    obj_path: str
    mesh_key: str
    hpr: tuple[float, float, float]
    scale: float
    params: ViewSphereParams
    object_dir: str
    views: tuple[tuple[int, int], ...]  # (polar, azimuth)
    nthreads: int


def posed_extent(vertices: np.ndarray, triangles: np.ndarray, hpr, scale: float) -> list[float]:
    """AABB extent ``[x, y, z]`` (metres, rounded to 1 µm) of a mesh in the pose it is rendered in (``hpr`` and
    ``scale`` applied; centring does not change it), over the vertices its triangles use. ``library.json`` records
    it per object as ``extent_m``: the "actual object dimensions" from which the rule codes are derived (spec §6.6;
    :func:`thor2exp.eval.rules.derive_codes` sorts the three values, so the axis order does not matter)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles)
    if t.size:
        v = v[np.unique(t.reshape(-1))]
    w = v @ object_pose(hpr, scale)[:3, :3].T
    return [round(float(x), 6) for x in (w.max(axis=0) - w.min(axis=0))]


def _object_pose(mesh_vertices: np.ndarray, hpr, scale, center: bool) -> np.ndarray:
    pose = object_pose(hpr, scale)
    if center:
        v = mesh_vertices @ pose[:3, :3].T
        pose[:3, 3] = -0.5 * (v.min(0) + v.max(0))
    return pose


@functools.lru_cache(maxsize=2)
def _cached_renderer(obj_path: str, mesh_key: str, hpr, scale: float, center: bool, nthreads: int,
                     background: tuple[int, int, int]) -> Renderer:
    """One Renderer per (mesh, pose) per process; ``mesh_key`` makes a changed file a cache miss."""
    mesh = load_textured_obj(obj_path)
    pose = _object_pose(mesh.vertices, hpr, scale, center)
    return Renderer([(mesh, pose, 1)], nthreads=nthreads, background=background)


def _render_task(task: _Task) -> tuple[int, tuple[str, str] | None]:
    """Render the missing views of one task. Returns (views rendered, None) or (0, (path, problem)) for a
    DatasetError, which is re-raised in the parent (DatasetError itself does not survive pickling)."""
    try:
        return _render_views(task), None
    except DatasetError as e:
        return 0, (e.path, e.problem)


def _render_views(task: _Task) -> int:
    p = task.params
    renderer = _cached_renderer(task.obj_path, task.mesh_key, task.hpr, task.scale, p.center_objects,
                                task.nthreads, p.background_rgb)
    K = p.intrinsics
    light = p.lighting.to_light()
    n = 0
    for polar, az in task.views:
        rgb_path, depth_path = view_files(task.object_dir, az, polar)
        if rgb_path.is_file() and depth_path.is_file():
            continue
        res = renderer.render(sphere_camera(az, polar, p.radius_m, K), light)
        rgb_png, depth_png = encode_view(res, p.depth_scale)
        # an existing file is complete (atomic writes) and identical (deterministic render): keep it
        if not depth_path.is_file():
            atomic_write_bytes(depth_path, depth_png)
        if not rgb_path.is_file():
            atomic_write_bytes(rgb_path, rgb_png)
        n += 1
    return n


def _worker_init() -> None:
    # Keep BLAS / OpenMP single-threaded inside pool workers (Open3D's ray casting threads are set per call).
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(k, "1")


# ----------------------------------------------------------------------------------------------------------------------
# Driver


def _global_block(params: ViewSphereParams) -> dict:
    return {
        "camera": params.camera_dict(),
        "depth_scale": int(params.depth_scale),
        "azimuths_deg": list(params.azimuths),
        "polars_deg": list(params.polars),
        "lighting": params.lighting.to_dict(),
        "background_rgb": list(params.background_rgb),
        "center_objects": bool(params.center_objects),
    }


def _render_key(params: ViewSphereParams) -> str:
    return stable_hash("render.views", _RENDER_STAGE_VERSION, params_to_dict(params))


def _existing_library(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(path, f"unreadable library.json ({e}); delete it or render into another folder "
                                 "(thor2-render: views_root=<new folder>)") from None
    if not isinstance(doc, dict) or doc.get("format") != layout.FORMAT:
        raise DatasetError(path, f"not a thor2exp view library (format != {layout.FORMAT!r}); render into another "
                                 "folder (thor2-render: views_root=<new folder>)")
    return doc


def _stale_cleanup(object_dir: Path) -> int:
    """Remove the rendered files of one object (only names this module writes). Returns the count."""
    n = 0
    for f in (layout.COMPLETE, layout.RENDER_KEY):
        if (object_dir / f).is_file():
            (object_dir / f).unlink()
    for pdir in sorted(object_dir.glob("p[0-9][0-9][0-9]")):
        for f in sorted(pdir.glob("a[0-9][0-9][0-9]_*.png")):
            f.unlink()
            n += 1
        for f in pdir.glob(".a*.tmp"):
            f.unlink()
    return n


def _mesh_entry(path: Path, root: Path) -> str:
    try:
        return Path(os.path.relpath(path.resolve(), root.resolve())).as_posix() \
            if path.resolve().is_relative_to(root.resolve()) else str(path.resolve())
    except ValueError:
        return str(path.resolve())


def render_view_library(objects: Sequence[ObjectSpec], out_root: str | Path,
                        params: ViewSphereParams = ViewSphereParams(), workers: int = 1,
                        threads_per_worker: int | None = None, progress: bool = True,
                        chunk_views: int = 36, start_method: str = "spawn") -> LibrarySummary:
    """Render every view of every object into ``out_root`` (format: docs/FORMATS.md, module docstring).

    Parameters
    ----------
    objects : the object set; class id = position in this list. In-memory meshes (``path=None``) are
        written to ``<root>/meshes/<name>/`` first, so every object is rendered from an OBJ on disk.
    out_root : library folder (created).
    params : the view sphere (angles, camera, depth scale, lighting).
    workers : processes (<= 1: render in this process). Never part of any key.
    threads_per_worker : Open3D ``cast_rays`` threads per process (default: 1 with a pool, all cores without).
    progress : show a tqdm bar over views.
    chunk_views : views per pool task.
    start_method : multiprocessing start method ("spawn" is safe with Open3D's thread pools; "fork" starts faster).

    Raises
    ------
    ConfigError : bad arguments, duplicate names, or ``out_root`` holding a library with other global parameters.
    DatasetError : a mesh file is missing or corrupt (checked in this process before any rendering).
    """
    t0 = time.perf_counter()
    root = Path(out_root)
    objects = list(objects)
    if not objects:
        raise ConfigError("render_view_library: no objects given")
    names = [o.name for o in objects]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"render_view_library: duplicate object names {dup}; names must be unique")
    if workers < 0 or chunk_views < 1:
        raise ConfigError("render_view_library: workers must be >= 0 and chunk_views >= 1")
    root.mkdir(parents=True, exist_ok=True)
    lib_path = root / layout.LIBRARY_JSON
    glob_block = _global_block(params)
    rkey = _render_key(params)
    old = _existing_library(lib_path)
    if old is not None:
        old_global = {k: old.get(k) for k in glob_block}
        old_key = (old.get("generator") or {}).get("render_key")
        if old_global != json.loads(json.dumps(glob_block)) or old_key != rkey:
            raise ConfigError(f"{lib_path}: this folder holds a view library rendered with other parameters "
                              "(camera / angles / depth_scale / lighting); render into another folder (thor2-render: "
                              "views_root=<new folder>) or delete this one")

    # 1. every object as a validated mesh file + its content key (in this process: clear DatasetErrors)
    entries, tasks_meta = [], []
    for cid, o in enumerate(objects):
        if o.path is None:
            obj_path = write_textured_obj(o.load(), root / "meshes" / o.name)
        else:
            obj_path = Path(o.path)
        mesh = load_textured_obj(obj_path)  # validates OBJ + MTL + texture, raises DatasetError naming the file
        mkey = mesh_files_hash(obj_path)
        okey = stable_hash("render.views.object", rkey, mkey, list(o.hpr), o.scale)
        entries.append({"name": o.name, "class_id": cid, "mesh": _mesh_entry(obj_path, root),
                        "hpr_deg": [float(x) for x in o.hpr], "scale": float(o.scale), "category": o.category,
                        "extent_m": posed_extent(mesh.vertices, mesh.triangles, o.hpr, o.scale)})
        tasks_meta.append((o, obj_path, mkey, okey))

    library = {"format": layout.FORMAT, "version": layout.VERSION, **glob_block, "objects": entries,
               "generator": {"render_key": rkey, "stage_version": _RENDER_STAGE_VERSION,
                             "params": params_to_dict(params)}}
    _write_if_changed(lib_path, json.dumps(library, indent=2, sort_keys=False) + "\n")

    # 2. per object: drop stale views, find the missing ones
    grid = view_grid(params)
    nthreads = threads_per_worker if threads_per_worker is not None else (1 if workers > 1 else 0)
    tasks: list[tuple[int, _Task]] = []
    per_object: dict[str, dict] = {}
    total_missing = 0
    for idx, (o, obj_path, mkey, okey) in enumerate(tasks_meta):
        odir = layout.object_dir(root, o.name)
        odir.mkdir(parents=True, exist_ok=True)
        key_file = odir / layout.RENDER_KEY
        stale = 0
        if key_file.is_file():
            try:
                have = json.loads(key_file.read_text()).get("key")
            except (OSError, json.JSONDecodeError, AttributeError):
                have = None
            if have != okey:
                stale = _stale_cleanup(odir)
        elif (odir / layout.COMPLETE).is_file() or any(odir.glob("p[0-9][0-9][0-9]")):
            stale = _stale_cleanup(odir)  # files without a key: unknown provenance
        _write_if_changed(key_file, json.dumps({"object": o.name, "key": okey}, sort_keys=True) + "\n")
        missing = []
        for b, a in grid:
            rp, dp = view_files(odir, a, b)
            if not (rp.is_file() and dp.is_file()):
                missing.append((b, a))
        if missing and (odir / layout.COMPLETE).is_file():
            (odir / layout.COMPLETE).unlink()
        per_object[o.name] = {"rendered": len(missing), "skipped": len(grid) - len(missing), "stale_removed": stale}
        total_missing += len(missing)
        for s in range(0, len(missing), chunk_views):
            tasks.append((idx, _Task(str(obj_path), mkey, tuple(o.hpr), float(o.scale), params, str(odir),
                                     tuple(missing[s:s + chunk_views]), int(nthreads))))

    # 3. render
    from tqdm import tqdm

    bar = tqdm(total=total_missing, disable=not progress or total_missing == 0, unit="view", desc="views")
    remaining = {i: 0 for i in range(len(tasks_meta))}
    for idx, _ in tasks:
        remaining[idx] += 1

    def finished(idx: int) -> None:
        remaining[idx] -= 1
        if remaining[idx] == 0:
            _write_complete(tasks_meta[idx], root, grid)

    def collect(out: tuple[int, tuple[str, str] | None], idx: int) -> None:
        n, err = out
        if err is not None:
            raise DatasetError(*err)
        bar.update(n)
        finished(idx)

    try:
        if workers <= 1 or len(tasks) <= 1:
            for idx, task in tasks:
                if threads_per_worker is None:
                    task = dataclasses.replace(task, nthreads=0)  # alone in this process: all cores
                collect(_render_task(task), idx)
        else:
            ctx = get_context(start_method)
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
            try:
                pending = {pool.submit(_render_task, task): idx for idx, task in tasks}
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        collect(fut.result(), pending.pop(fut))
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)
                raise
            pool.shutdown(wait=True)
    finally:
        bar.close()
    for idx, meta in enumerate(tasks_meta):
        if not (layout.object_dir(root, meta[0].name) / layout.COMPLETE).is_file():
            _write_complete(meta, root, grid)
    rendered = sum(v["rendered"] for v in per_object.values())
    return LibrarySummary(root, len(objects), len(grid) * len(objects), rendered,
                          len(grid) * len(objects) - rendered, time.perf_counter() - t0, per_object)


def _write_if_changed(path: Path, text: str) -> None:
    """Atomic write that leaves an identical file untouched (a re-run changes no byte and no mtime)."""
    data = text.encode()
    if path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
        return
    atomic_write_bytes(path, data)


def _write_complete(meta, root: Path, grid) -> None:
    o, _, mkey, okey = meta
    odir = layout.object_dir(root, o.name)
    for b, a in grid:
        rp, dp = view_files(odir, a, b)
        if not (rp.is_file() and dp.is_file()):
            raise DatasetError(rp, "a view is missing after rendering (was the folder modified meanwhile?)")
    _write_if_changed(odir / layout.COMPLETE, json.dumps({"object": o.name, "n_views": len(grid), "key": okey,
                                                      "mesh_sha256": mkey}, sort_keys=True) + "\n")
