"""Textured triangle meshes: the in-memory type, an OBJ/MTL reader and writer, HPR poses, user-mesh manifests.

Conventions
-----------
* World frame: Z up, metres (Panda3D's default, as THOR's renderer; thor-reference-spec.md §1.1).
* ``uvs`` are stored **per triangle corner** (F, 3, 2), so seams and atlases need no vertex splitting.
  (u, v) follows OBJ: u to the right, v **up** from the bottom row of the texture image.
* ``hpr_matrix`` reproduces Panda3D ``setHpr``: heading about +Z, pitch about +X, roll about +Y, degrees,
  right-handed, applied roll first, then pitch, then heading (column vectors: ``Rz(h) @ Rx(p) @ Ry(r)``).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..runinfo import atomic_write_bytes
from ..errors import DatasetError

__all__ = [
    "TexturedMesh",
    "ObjectSpec",
    "load_textured_obj",
    "write_textured_obj",
    "encode_textured_obj",
    "atomic_write_bytes",
    "mesh_files",
    "mesh_files_hash",
    "hpr_matrix",
    "object_pose",
    "transform_points",
    "load_mesh_manifest",
    "write_mesh_manifest",
    "NAME_PATTERN",
]

#: Object names become folder names: letters, digits, ``_``, ``-`` and ``.`` only.
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class TexturedMesh:
    """A triangle mesh with one RGB texture.

    Attributes
    ----------
    vertices : (V, 3) float64, metres, object frame.
    triangles : (F, 3) int32, indices into ``vertices``; counter-clockwise = outward (only used for shading).
    uvs : (F, 3, 2) float32, texture coordinates of each triangle corner (OBJ convention: v up).
    texture : (H, W, 3) uint8 sRGB, row 0 = top of the image.
    name : free text (used in messages only).

    The arrays are copied and made read-only, so a mesh can be shared safely.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    uvs: np.ndarray
    texture: np.ndarray
    name: str = "mesh"

    def __post_init__(self) -> None:
        v = np.array(self.vertices, dtype=np.float64)
        t = np.array(self.triangles)
        uv = np.array(self.uvs, dtype=np.float32)
        tex = np.array(self.texture)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
            raise ValueError(f"TexturedMesh {self.name!r}: vertices must be (V>=3, 3), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"TexturedMesh {self.name!r}: vertices contain NaN/inf")
        if t.ndim != 2 or t.shape[1] != 3 or len(t) < 1 or not np.issubdtype(t.dtype, np.integer):
            raise ValueError(f"TexturedMesh {self.name!r}: triangles must be integer (F>=1, 3), got {t.shape} {t.dtype}")
        if t.min() < 0 or t.max() >= len(v):
            raise ValueError(f"TexturedMesh {self.name!r}: triangle index out of range [0, {len(v)})")
        if uv.shape != (len(t), 3, 2):
            raise ValueError(f"TexturedMesh {self.name!r}: uvs must be (F, 3, 2) = {(len(t), 3, 2)}, got {uv.shape}")
        if not np.all(np.isfinite(uv)):
            raise ValueError(f"TexturedMesh {self.name!r}: uvs contain NaN/inf")
        if tex.dtype != np.uint8 or tex.ndim != 3 or tex.shape[2] != 3 or tex.shape[0] < 1 or tex.shape[1] < 1:
            raise ValueError(f"TexturedMesh {self.name!r}: texture must be (H, W, 3) uint8, got {tex.shape} {tex.dtype}")
        object.__setattr__(self, "vertices", _readonly(v))
        object.__setattr__(self, "triangles", _readonly(t.astype(np.int32)))
        object.__setattr__(self, "uvs", _readonly(uv))
        object.__setattr__(self, "texture", _readonly(tex))

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min (3,), max (3,)) of the vertices, metres."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @property
    def extent(self) -> np.ndarray:
        """(3,) axis-aligned size in metres."""
        lo, hi = self.bounds
        return hi - lo

    def transformed(self, matrix: np.ndarray, name: str | None = None) -> "TexturedMesh":
        """A copy with vertices mapped by a 4x4 (or 3x3) matrix (uvs and texture shared)."""
        return TexturedMesh(transform_points(matrix, self.vertices), self.triangles, self.uvs, self.texture,
                            name or self.name)

    def content_hash(self) -> str:
        """sha256 of the arrays (shape, dtype and bytes): identical meshes give identical hashes."""
        h = hashlib.sha256()
        for a in (self.vertices, self.triangles, self.uvs, self.texture):
            h.update(str((a.shape, a.dtype.str)).encode())
            h.update(a.tobytes())
        return h.hexdigest()


@dataclass(frozen=True, eq=False)
class ObjectSpec:
    """One object of a set: a mesh (in memory or on disk) plus THOR's per-object reorientation.

    Attributes
    ----------
    name : folder-safe identifier (``NAME_PATTERN``); class names downstream.
    category : UW-IS-style group (``kitchen`` / ``food`` / ``tools``) or free text for user meshes.
    mesh : the mesh, or ``None`` when only ``path`` is known (loaded lazily by :meth:`load`).
    hpr : (h, p, r) degrees, Panda3D ``setHpr`` semantics (spec §1.1, Appendix A), applied after ``scale``.
    scale : uniform scale factor applied to the mesh vertices (THOR: 1).
    path : the ``textured.obj`` on disk, or ``None`` for in-memory meshes.
    info : free-form metadata (e.g. procedural shape / colour group); never enters a render.
    """

    name: str
    category: str
    mesh: TexturedMesh | None = None
    hpr: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    path: Path | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not NAME_PATTERN.match(self.name):
            raise ValueError(f"ObjectSpec name {self.name!r} must match {NAME_PATTERN.pattern} (it names folders)")
        if self.mesh is None and self.path is None:
            raise ValueError(f"ObjectSpec {self.name!r}: give a mesh or a path")
        hpr = tuple(float(x) for x in self.hpr)
        if len(hpr) != 3:
            raise ValueError(f"ObjectSpec {self.name!r}: hpr must be 3 angles in degrees, got {self.hpr!r}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"ObjectSpec {self.name!r}: scale must be > 0, got {self.scale!r}")
        object.__setattr__(self, "hpr", hpr)
        object.__setattr__(self, "scale", float(self.scale))
        if self.path is not None:
            object.__setattr__(self, "path", Path(self.path))

    def load(self) -> TexturedMesh:
        """The mesh in its own frame (before ``scale`` / ``hpr``)."""
        if self.mesh is not None:
            return self.mesh
        assert self.path is not None
        return load_textured_obj(self.path)

    @property
    def pose(self) -> np.ndarray:
        """4x4 model matrix: scale, then HPR rotation, at the origin (spec §1.1)."""
        return object_pose(self.hpr, self.scale)

    def with_path(self, path: Path) -> "ObjectSpec":
        return ObjectSpec(self.name, self.category, self.mesh, self.hpr, self.scale, Path(path), dict(self.info))


# ----------------------------------------------------------------------------------------------------------------------
# Poses


def hpr_matrix(h: float, p: float, r: float) -> np.ndarray:
    """Panda3D ``setHpr`` rotation (Z-up world), degrees -> (3, 3) float64.

    ``R = Rz(h) @ Rx(p) @ Ry(r)`` with right-handed elementary rotations: H = 90 turns +X into +Y,
    P = 90 turns +Y (forward) into +Z, R = 90 turns +Z into +X. (Panda3D composes roll, pitch, heading in
    row-vector order, ``compose_matrix``; spec §1.1.)
    """
    h, p, r = (math.radians(float(x)) for x in (h, p, r))
    ch, sh, cp, sp, cr, sr = math.cos(h), math.sin(h), math.cos(p), math.sin(p), math.cos(r), math.sin(r)
    rz = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    ry = np.array([[cr, 0.0, sr], [0.0, 1.0, 0.0], [-sr, 0.0, cr]])
    return rz @ rx @ ry


def object_pose(hpr: Sequence[float] = (0.0, 0.0, 0.0), scale: float = 1.0,
                translation: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 model matrix ``T(translation) @ R_hpr @ S(scale)`` (metres, degrees)."""
    m = np.eye(4)
    m[:3, :3] = hpr_matrix(*hpr) * float(scale)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) affine or (3, 3) linear matrix to (N, 3) points -> (N, 3) float64."""
    m = np.asarray(matrix, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if m.shape == (3, 3):
        return p @ m.T
    if m.shape != (4, 4):
        raise ValueError(f"transform_points: matrix must be 3x3 or 4x4, got {m.shape}")
    return p @ m[:3, :3].T + m[:3, 3]


# ----------------------------------------------------------------------------------------------------------------------
# OBJ / MTL reader


def _read_text(path: Path, what: str) -> str:
    if not path.is_file():
        raise DatasetError(path, f"missing {what}")
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        try:
            return path.read_bytes().decode("latin-1")
        except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes everything
            raise DatasetError(path, f"not a text {what}") from None
    except OSError as e:
        raise DatasetError(path, f"cannot read {what}: {e}") from None


@dataclass
class _Material:
    name: str
    kd: tuple[float, float, float] = (1.0, 1.0, 1.0)
    map_kd: Path | None = None


def _parse_mtl(path: Path) -> dict[str, _Material]:
    text = _read_text(path, "material library (.mtl)")
    mats: dict[str, _Material] = {}
    cur: _Material | None = None
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.strip().split()
        if not parts or parts[0].startswith("#"):
            continue
        key = parts[0]
        if key == "newmtl":
            name = " ".join(parts[1:]) or "default"
            cur = mats.setdefault(name, _Material(name))
        elif key == "Kd" and cur is not None:
            try:
                vals = [float(x) for x in parts[1:4]]
            except ValueError:
                raise DatasetError(path, f"line {lineno}: cannot parse Kd {line.strip()!r}") from None
            if len(vals) == 1:
                vals = vals * 3
            if len(vals) != 3:
                raise DatasetError(path, f"line {lineno}: Kd needs 3 numbers, got {line.strip()!r}")
            cur.kd = (vals[0], vals[1], vals[2])
        elif key == "map_Kd" and cur is not None:
            if len(parts) < 2:
                raise DatasetError(path, f"line {lineno}: map_Kd without a file name")
            # Options (-s, -o, -bm, ...) precede the file name; texture names with spaces are not supported.
            cur.map_kd = (path.parent / parts[-1].replace("\\", "/")).resolve()
    return mats


def _read_texture(path: Path, referenced_by: Path) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise DatasetError(path, f"missing texture image (referenced by map_Kd in {referenced_by})")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise DatasetError(path, "cannot decode texture image (expected PNG or JPEG)")
    if img.dtype == np.uint16:
        img = (img.astype(np.uint32) * 255 + 32767) // 65535
        img = img.astype(np.uint8)
    elif img.dtype != np.uint8:
        raise DatasetError(path, f"unsupported texture dtype {img.dtype}; expected 8- or 16-bit")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise DatasetError(path, f"unsupported texture with {img.shape[2]} channels")
    return np.ascontiguousarray(img)


def _obj_index(tok: str, n: int, path: Path, lineno: int, what: str) -> int:
    try:
        i = int(tok)
    except ValueError:
        raise DatasetError(path, f"line {lineno}: bad {what} index {tok!r}") from None
    if i > 0:
        i -= 1
    elif i < 0:
        i += n
    else:
        raise DatasetError(path, f"line {lineno}: {what} index 0 is invalid (OBJ indices start at 1)")
    if not 0 <= i < n:
        raise DatasetError(path, f"line {lineno}: {what} index {tok} out of range (have {n})")
    return i


def load_textured_obj(path: str | Path, name: str | None = None) -> TexturedMesh:
    """Read a textured Wavefront OBJ (+ its MTL + texture image) into a :class:`TexturedMesh`.

    Accepts the YCB ``google_16k`` layout (``textured.obj``, ``textured.mtl``, ``texture_map.png``) and the
    shared-assets layout (``textured.obj``, ``textured.obj.mtl``, ``texture_map.jpg``); the MTL is the one named
    by ``mtllib``. Polygons are fan-triangulated; negative (relative) indices are supported; per-vertex colours
    and normals are ignored (shading uses face normals).

    Materials: faces before any ``usemtl`` use the first material of the MTL. All used materials must share
    one ``map_Kd`` image, or none of them may have one (then each material's ``Kd`` colour becomes a texel
    of a small palette texture).

    Raises
    ------
    DatasetError
        Naming the OBJ, MTL or image that is missing, unreadable or malformed.
    """
    path = Path(path)
    text = _read_text(path, "mesh file (textured .obj)")
    verts: list[list[float]] = []
    tcs: list[list[float]] = []
    faces_v: list[tuple[int, int, int]] = []
    faces_t: list[tuple[int, int, int] | None] = []
    faces_m: list[str | None] = []
    mtllibs: list[str] = []
    cur_mat: str | None = None
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line[0] == "#":
            continue
        parts = line.split()
        key = parts[0]
        if key == "v":
            try:
                xyz = [float(parts[1]), float(parts[2]), float(parts[3])]
            except (ValueError, IndexError):
                raise DatasetError(path, f"line {lineno}: cannot parse vertex {line[:80]!r}") from None
            verts.append(xyz)
        elif key == "vt":
            try:
                uv = [float(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0]
            except (ValueError, IndexError):
                raise DatasetError(path, f"line {lineno}: cannot parse texture coordinate {line[:80]!r}") from None
            tcs.append(uv)
        elif key == "f":
            if len(parts) < 4:
                raise DatasetError(path, f"line {lineno}: a face needs at least 3 vertices: {line[:80]!r}")
            vi: list[int] = []
            ti: list[int] = []
            for tok in parts[1:]:
                sub = tok.split("/")
                vi.append(_obj_index(sub[0], len(verts), path, lineno, "vertex"))
                if len(sub) > 1 and sub[1]:
                    ti.append(_obj_index(sub[1], len(tcs), path, lineno, "texture coordinate"))
            has_t = len(ti) == len(vi)
            for k in range(1, len(vi) - 1):
                faces_v.append((vi[0], vi[k], vi[k + 1]))
                faces_t.append((ti[0], ti[k], ti[k + 1]) if has_t else None)
                faces_m.append(cur_mat)
        elif key == "mtllib":
            if len(parts) < 2:
                raise DatasetError(path, f"line {lineno}: mtllib without a file name")
            mtllibs.append(line[len("mtllib"):].strip())
        elif key == "usemtl":
            cur_mat = line[len("usemtl"):].strip()
    if not faces_v:
        raise DatasetError(path, "no faces ('f' lines); expected a triangle mesh")
    if not mtllibs:
        raise DatasetError(path, "no 'mtllib' line; a textured OBJ must name its .mtl file (e.g. textured.mtl)")

    mats: dict[str, _Material] = {}
    first_mat: str | None = None
    mtl_path = path.parent
    for lib in mtllibs:
        mtl_path = (path.parent / lib.replace("\\", "/")).resolve()
        parsed = _parse_mtl(mtl_path)
        if first_mat is None and parsed:
            first_mat = next(iter(parsed))
        for k, m in parsed.items():
            mats.setdefault(k, m)
    if not mats:
        raise DatasetError(mtl_path, "no material ('newmtl') defined")

    used = sorted({m if m is not None else first_mat for m in faces_m}, key=str)
    for m in used:
        if m not in mats:
            raise DatasetError(path, f"usemtl {m!r} is not defined in {mtl_path.name}")
    maps = {mats[m].map_kd for m in used}
    F = len(faces_v)
    tri = np.asarray(faces_v, dtype=np.int64)
    if maps == {None}:
        # Untextured materials: a 1 x K palette of Kd colours, every face samples its material's texel centre.
        order = list(used)
        pal = np.array([[min(max(c, 0.0), 1.0) for c in mats[m].kd] for m in order])
        texture = np.rint(pal * 255.0).astype(np.uint8)[None, :, :]
        col = np.array([order.index(m if m is not None else first_mat) for m in faces_m], dtype=np.float64)
        uvs = np.empty((F, 3, 2), dtype=np.float32)
        uvs[:, :, 0] = ((col + 0.5) / len(order))[:, None]
        uvs[:, :, 1] = 0.5
    elif len(maps) == 1:
        (tex_path,) = maps
        assert tex_path is not None
        texture = _read_texture(tex_path, mtl_path)
        if any(t is None for t in faces_t):
            raise DatasetError(path, "some faces have no texture coordinates (f v/vt/...) but the material is textured")
        tc = np.asarray(tcs, dtype=np.float64)
        uvs = tc[np.asarray(faces_t, dtype=np.int64)].astype(np.float32)
    else:
        raise DatasetError(path, f"the faces use {len(maps)} different texture setups ({sorted(map(str, maps))}); "
                                 "merge the materials into one texture image (e.g. bake in Blender) first")
    v = np.asarray(verts, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise DatasetError(path, "vertex coordinates contain NaN or inf")
    return TexturedMesh(v, tri.astype(np.int32), uvs, texture, name or path.parent.name)


# ----------------------------------------------------------------------------------------------------------------------
# Writer


def _fmt_rows(fmt: str, arr: np.ndarray) -> str:
    return "\n".join(fmt % tuple(row) for row in arr.tolist())


def encode_textured_obj(mesh: TexturedMesh) -> dict[str, bytes]:
    """The bytes of ``textured.obj``, ``textured.mtl`` and ``texture_map.png`` for ``mesh`` (YCB layout).

    Deterministic: identical meshes give identical bytes (coordinates printed with 7 decimals, i.e. 0.1 µm;
    texture coordinates deduplicated with ``np.unique``).
    """
    import cv2

    uv_flat = np.round(mesh.uvs.reshape(-1, 2).astype(np.float64), 7)
    uniq, inv = np.unique(uv_flat, axis=0, return_inverse=True)
    inv = inv.reshape(-1, 3) + 1
    tri = mesh.triangles.astype(np.int64) + 1
    face_rows = np.stack([tri[:, 0], inv[:, 0], tri[:, 1], inv[:, 1], tri[:, 2], inv[:, 2]], axis=1)
    lines = [
        "# thor2exp textured mesh",
        f"# name: {mesh.name}",
        f"# vertices: {len(mesh.vertices)}, faces: {len(mesh.triangles)}",
        "mtllib textured.mtl",
        _fmt_rows("v %.7f %.7f %.7f", mesh.vertices),
        _fmt_rows("vt %.7f %.7f", uniq),
        "usemtl material_0",
        _fmt_rows("f %d/%d %d/%d %d/%d", face_rows),
        "",
    ]
    mtl = "# thor2exp material\nnewmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd texture_map.png\n"
    ok, png = cv2.imencode(".png", np.ascontiguousarray(mesh.texture[:, :, ::-1]))
    if not ok:  # pragma: no cover - encoding a valid uint8 image cannot fail
        raise ValueError("PNG encoding of the texture failed")
    return {"textured.obj": "\n".join(lines).encode(), "textured.mtl": mtl.encode(), "texture_map.png": png.tobytes()}


def write_textured_obj(mesh: TexturedMesh, folder: str | Path) -> Path:
    """Write ``mesh`` as ``textured.obj`` + ``textured.mtl`` + ``texture_map.png`` into ``folder``.

    Each file is written atomically, and only when its bytes change (re-writing an identical mesh touches
    nothing). The texture goes first and the OBJ last, so a complete OBJ always has its MTL and texture.
    Returns the OBJ path.
    """
    folder = Path(folder)
    files = encode_textured_obj(mesh)
    for fname in ("texture_map.png", "textured.mtl", "textured.obj"):
        target = folder / fname
        data = files[fname]
        if target.is_file() and target.stat().st_size == len(data) and target.read_bytes() == data:
            continue
        atomic_write_bytes(target, data)
    return folder / "textured.obj"


def mesh_files(obj_path: str | Path) -> list[Path]:
    """The OBJ, its MTL file(s) and texture image(s), in a fixed order (missing ones raise DatasetError)."""
    obj_path = Path(obj_path)
    text = _read_text(obj_path, "mesh file (textured .obj)")
    out = [obj_path]
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("mtllib"):
            mtl = (obj_path.parent / s[len("mtllib"):].strip().replace("\\", "/")).resolve()
            out.append(mtl)
            for m in _parse_mtl(mtl).values():
                if m.map_kd is not None and m.map_kd not in out:
                    out.append(m.map_kd)
    return out


def mesh_files_hash(obj_path: str | Path) -> str:
    """sha256 over the bytes of the OBJ, MTL and texture files (a content key; paths and mtimes excluded)."""
    h = hashlib.sha256()
    for p in mesh_files(obj_path):
        if not p.is_file():
            raise DatasetError(p, f"missing (referenced by {obj_path})")
        h.update(p.read_bytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------------------------------
# Manifest of user meshes

_MANIFEST_KEYS = {"name", "path", "hpr", "scale", "category"}


def load_mesh_manifest(path: str | Path) -> list[ObjectSpec]:
    """Read a YAML manifest of user meshes into :class:`ObjectSpec` s (meshes are loaded lazily).

    Format (``path`` is relative to ``root``, which is relative to the manifest's folder; default ``.``)::

        root: meshes            # optional
        objects:
          - name: soap          # required, folder-safe
            path: soap/textured.obj
            hpr: [0, 0, 0]      # optional, degrees, Panda3D setHpr
            scale: 1.0          # optional
            category: kitchen   # optional (default "user")

    Raises :class:`DatasetError` naming the manifest (and the key or entry) or the missing mesh file.
    """
    import yaml

    path = Path(path)
    text = _read_text(path, "mesh manifest (YAML)")
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise DatasetError(path, f"invalid YAML: {e}") from None
    if isinstance(doc, list):
        doc = {"objects": doc}
    if not isinstance(doc, dict) or not isinstance(doc.get("objects"), list):
        raise DatasetError(path, "expected a mapping with an 'objects' list (entries: name, path, hpr, scale, category)")
    extra = sorted(set(doc) - {"root", "objects"})
    if extra:
        raise DatasetError(path, f"unknown top-level key(s) {extra}; allowed: ['objects', 'root']")
    root = (path.parent / str(doc.get("root", "."))).resolve()
    out: list[ObjectSpec] = []
    seen: set[str] = set()
    for i, entry in enumerate(doc["objects"]):
        where = f"objects[{i}]"
        if not isinstance(entry, dict):
            raise DatasetError(path, f"{where}: expected a mapping with keys {sorted(_MANIFEST_KEYS)}")
        bad = sorted(set(entry) - _MANIFEST_KEYS)
        if bad:
            raise DatasetError(path, f"{where}: unknown key(s) {bad}; allowed: {sorted(_MANIFEST_KEYS)}")
        for req in ("name", "path"):
            if req not in entry:
                raise DatasetError(path, f"{where}: missing required key {req!r}")
        name = str(entry["name"])
        if not NAME_PATTERN.match(name):
            raise DatasetError(path, f"{where}.name {name!r}: use letters, digits, '_', '-', '.' only")
        if name in seen:
            raise DatasetError(path, f"{where}.name {name!r} is duplicated; names must be unique")
        seen.add(name)
        hpr = entry.get("hpr", [0, 0, 0])
        try:
            hpr_t = tuple(float(x) for x in hpr)
            scale = float(entry.get("scale", 1.0))
        except (TypeError, ValueError):
            raise DatasetError(path, f"{where}: hpr must be 3 numbers (degrees) and scale a number") from None
        if len(hpr_t) != 3 or not all(math.isfinite(x) for x in hpr_t):
            raise DatasetError(path, f"{where}.hpr must be 3 finite numbers (degrees), got {hpr!r}")
        if not (math.isfinite(scale) and scale > 0):
            raise DatasetError(path, f"{where}.scale must be > 0, got {scale!r}")
        obj = (root / str(entry["path"])).resolve()
        if not obj.is_file():
            raise DatasetError(obj, f"missing mesh file (listed as {where}.path in manifest {path})")
        out.append(ObjectSpec(name, str(entry.get("category", "user")), None, hpr_t, scale, obj))  # type: ignore[arg-type]
    return out


def write_mesh_manifest(objects: Sequence[ObjectSpec], path: str | Path) -> Path:
    """Write a manifest (the format of :func:`load_mesh_manifest`) for objects that have a ``path``.

    Paths are written relative to the manifest's folder when possible. Deterministic bytes.
    """
    import os

    import yaml

    path = Path(path)
    base = path.parent.resolve()
    entries = []
    for o in objects:
        if o.path is None:
            raise ValueError(f"write_mesh_manifest: object {o.name!r} has no path; write its mesh first")
        p = Path(o.path).resolve()
        rel = os.path.relpath(p, base)
        entries.append({"name": o.name, "path": rel.replace(os.sep, "/"), "hpr": [float(x) for x in o.hpr],
                        "scale": float(o.scale), "category": o.category})
    data = yaml.safe_dump({"objects": entries}, sort_keys=False).encode()
    if not (path.is_file() and path.read_bytes() == data):
        atomic_write_bytes(path, data)
    return path
