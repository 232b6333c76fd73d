"""CPU ray casting of textured meshes with Open3D's ``RaycastingScene`` (no GPU, no display).

Per pixel (row r, column c) one ray leaves the camera centre through the image point (c, r) (pixel *centres*
are the integer coordinates, as in OpenCV's back-projection ``X = (c - cx) Z / fx``). The camera-frame ray
direction is ``((c - cx)/fx, (r - cy)/fy, 1)``; because its z component is 1, Open3D's ``t_hit`` (measured in
units of the direction length) **is** the z-depth along the optical axis, not the ray length.

Colour: the hit triangle's per-corner uvs are interpolated with the hit's barycentric coordinates
(Open3D/Embree convention: ``p = (1 - u - v) * P0 + u * P1 + v * P2`` for ``primitive_uvs = (u, v)``; pinned by a
test) and the texture is sampled **bilinearly** (texel centres at ``(i + 0.5) / W``; uvs outside [0, 1] repeat,
neighbours clamp to the edge). Shading: unlit by default (THOR, spec §1.1), or Lambertian with a :class:`Light`,
computed in linear light with the hit triangle's (flat) normal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError
from .mesh import TexturedMesh, transform_points

__all__ = [
    "Camera",
    "Light",
    "RenderResult",
    "Renderer",
    "render",
    "look_at",
    "colour_temperature_rgb",
    "srgb_to_linear",
    "linear_to_srgb",
    "sample_texture_bilinear",
]

_INVALID = np.uint32(0xFFFFFFFF)


# ----------------------------------------------------------------------------------------------------------------------
# Camera and light


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float]) -> np.ndarray:
    """4x4 world->camera matrix (OpenCV frame: x right, y down, z forward) for a camera at ``eye`` looking at
    ``target`` with image-up along the projection of ``up``. Raises ConfigError if ``up`` is parallel to the view."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    n = np.linalg.norm(z)
    if n == 0:
        raise ConfigError("look_at: eye and target coincide")
    z /= n
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)  # right = forward x up (up = -y)
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ConfigError("look_at: 'up' is parallel to the viewing direction; choose another up vector")
    x /= nx
    y = np.cross(z, x)  # down
    r_cw = np.stack([x, y, z], axis=1)  # camera axes in world coordinates (columns)
    m = np.eye(4)
    m[:3, :3] = r_cw.T
    m[:3, 3] = -r_cw.T @ eye
    return m


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: intrinsics + a 4x4 world->camera matrix, OpenCV frame (x right, y down, z forward).

    ``world_to_camera`` maps world points (metres) to camera coordinates; its 3x3 block must be a rotation.
    """

    intrinsics: Intrinsics
    world_to_camera: np.ndarray

    def __post_init__(self) -> None:
        m = np.array(self.world_to_camera, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise ConfigError(f"Camera.world_to_camera must be a finite 4x4 matrix, got shape {m.shape}")
        r = m[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ConfigError("Camera.world_to_camera: the 3x3 block must be a proper rotation (no scale/reflection)")
        m.setflags(write=False)
        object.__setattr__(self, "world_to_camera", m)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) world->camera rotation."""
        return self.world_to_camera[:3, :3]

    @property
    def position(self) -> np.ndarray:
        """(3,) camera centre in world coordinates (metres)."""
        return -self.rotation.T @ self.world_to_camera[:3, 3]

    @property
    def camera_to_world(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation.T
        m[:3, 3] = self.position
        return m

    @classmethod
    def look_at(cls, intrinsics: Intrinsics, eye: Sequence[float], target: Sequence[float] = (0.0, 0.0, 0.0),
                up: Sequence[float] = (0.0, 0.0, 1.0)) -> "Camera":
        return cls(intrinsics, look_at(eye, target, up))


def colour_temperature_rgb(kelvin: float) -> tuple[float, float, float]:
    """RGB gains (linear sRGB, max channel = 1) of a blackbody at ``kelvin`` (1667-25000 K).

    Approximate: Kim et al. (2002) cubic fit of the Planckian locus -> CIE xy -> XYZ (Y = 1) -> linear sRGB
    (IEC 61966-2-1 matrix), negatives clipped. ~6500 K is close to, not exactly, white (D65 lies slightly off
    the locus).
    """
    t = float(kelvin)
    if not 1667.0 <= t <= 25000.0:
        raise ConfigError(f"colour_temperature_rgb: kelvin must be in [1667, 25000], got {kelvin}")
    if t <= 4000.0:
        x = -0.2661239e9 / t**3 - 0.2343589e6 / t**2 + 0.8776956e3 / t + 0.179910
    else:
        x = -3.0258469e9 / t**3 + 2.1070379e6 / t**2 + 0.2226347e3 / t + 0.240390
    if t <= 2222.0:
        y = -1.1063814 * x**3 - 1.34811020 * x**2 + 2.18555832 * x - 0.20219683
    elif t <= 4000.0:
        y = -0.9549476 * x**3 - 1.37418593 * x**2 + 2.09137015 * x - 0.16748867
    else:
        y = 3.0817580 * x**3 - 5.87338670 * x**2 + 3.75112997 * x - 0.37001483
    xyz = np.array([x / y, 1.0, (1.0 - x - y) / y])
    m = np.array([[3.2404542, -1.5371385, -0.4985314], [-0.9692660, 1.8760108, 0.0415560],
                  [0.0556434, -0.2040259, 1.0572252]])
    rgb = np.clip(m @ xyz, 0.0, None)
    rgb = rgb / rgb.max()
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))


@dataclass(frozen=True)
class Light:
    """A directional Lambertian light.

    ``direction`` is the direction the light *travels* (from the light into the scene), in the world frame
    (``frame="world"``) or in the camera frame (``frame="camera"``, a head-light that moves with the camera).
    Shaded linear colour = texture_linear * colour * (ambient + intensity * max(0, n . (-direction))), clipped.
    """

    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    intensity: float = 0.8
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.3
    frame: str = "world"

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, dtype=np.float64)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            raise ConfigError(f"Light.direction must be a non-zero 3-vector, got {self.direction!r}")
        if len(self.colour) != 3 or min(self.colour) < 0:
            raise ConfigError(f"Light.colour must be 3 non-negative RGB gains, got {self.colour!r}")
        if self.intensity < 0 or self.ambient < 0:
            raise ConfigError("Light.intensity and Light.ambient must be >= 0")
        if self.frame not in ("world", "camera"):
            raise ConfigError(f"Light.frame must be 'world' or 'camera', got {self.frame!r}")
        object.__setattr__(self, "direction", tuple(float(x) for x in d / np.linalg.norm(d)))
        object.__setattr__(self, "colour", tuple(float(x) for x in self.colour))

    @classmethod
    def from_colour_temperature(cls, kelvin: float, **kwargs) -> "Light":
        """A light whose colour gains come from :func:`colour_temperature_rgb`."""
        return cls(colour=colour_temperature_rgb(kelvin), **kwargs)


@dataclass(frozen=True, eq=False)
class RenderResult:
    """One rendered view.

    rgb : (H, W, 3) uint8 sRGB (background = the renderer's background colour).
    depth : (H, W) float32 metres, z along the optical axis; 0 = background.
    instance : (H, W) int32, the instance id of the visible mesh; 0 = background.
    normals : (H, W, 3) float32 unit normals in the camera frame facing the camera (0 = background), or None.
    """

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    normals: np.ndarray | None = None


# ----------------------------------------------------------------------------------------------------------------------
# Colour helpers


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] -> linear (IEC 61966-2-1), float32."""
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear in [0, 1] -> sRGB in [0, 1], float32."""
    c = np.clip(np.asarray(c, dtype=np.float32), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1.0 / 2.4) - 0.055).astype(np.float32)


def sample_texture_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup. texture (H, W, 3) uint8, uv (N, 2) OBJ convention (v up) -> (N, 3) float32 in
    [0, 255]. Texel (i, j) covers u in [j/W, (j+1)/W]; uvs outside [0, 1] repeat; neighbours clamp to the edge."""
    h, w = texture.shape[:2]
    u = uv[:, 0].astype(np.float32)
    v = uv[:, 1].astype(np.float32)
    out_of = (u < 0) | (u > 1)
    if out_of.any():
        u = np.where(out_of, u - np.floor(u), u)
    out_of = (v < 0) | (v > 1)
    if out_of.any():
        v = np.where(out_of, v - np.floor(v), v)
    x = u * w - 0.5
    y = (1.0 - v) * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    x1 = np.clip(x0 + 1, 0, w - 1)
    y1 = np.clip(y0 + 1, 0, h - 1)
    x0 = np.clip(x0, 0, w - 1)
    y0 = np.clip(y0, 0, h - 1)
    t00 = texture[y0, x0].astype(np.float32)
    t01 = texture[y0, x1].astype(np.float32)
    t10 = texture[y1, x0].astype(np.float32)
    t11 = texture[y1, x1].astype(np.float32)
    top = t00 + (t01 - t00) * fx
    bot = t10 + (t11 - t10) * fx
    return top + (bot - top) * fy


# ----------------------------------------------------------------------------------------------------------------------
# Renderer


@dataclass
class _Item:
    mesh: TexturedMesh
    instance_id: int
    world_vertices: np.ndarray  # (V, 3) float64


class Renderer:
    """A set of posed meshes in one ``RaycastingScene``, built once and reused for any number of views.

    Parameters
    ----------
    scene_meshes : sequence of ``(mesh, pose, instance_id)``: ``pose`` (4, 4) maps mesh coordinates to world
        metres (may include a uniform scale); ``instance_id`` int in [1, 2**31 - 1] (0 is the background).
        Several meshes may share an instance id.
    nthreads : Open3D threads for ``cast_rays`` (0 = all cores; use 1 inside a process pool).
    background : RGB of pixels that hit nothing.
    """

    def __init__(self, scene_meshes: Sequence[tuple[TexturedMesh, np.ndarray, int]], nthreads: int = 0,
                 background: Sequence[int] = (0, 0, 0)):
        import open3d as o3d

        self._o3d = o3d
        self.nthreads = int(nthreads)
        self.background = np.asarray(background, dtype=np.uint8).reshape(3)
        self._scene = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
        self._items: list[_Item] = []
        gid_to_item: list[int] = []
        for k, entry in enumerate(scene_meshes):
            try:
                mesh, pose, iid = entry
            except (TypeError, ValueError):
                raise ConfigError(f"Renderer: scene_meshes[{k}] must be (TexturedMesh, 4x4 pose, instance_id)") from None
            if not isinstance(mesh, TexturedMesh):
                raise ConfigError(f"Renderer: scene_meshes[{k}][0] must be a TexturedMesh, got {type(mesh).__name__}")
            iid = int(iid)
            if not 1 <= iid <= 2**31 - 1:
                raise ConfigError(f"Renderer: instance_id of scene_meshes[{k}] must be in [1, 2**31-1] (0 = background)")
            pose = np.asarray(pose, dtype=np.float64)
            if pose.shape != (4, 4):
                raise ConfigError(f"Renderer: pose of scene_meshes[{k}] must be 4x4, got {pose.shape}")
            wv = transform_points(pose, mesh.vertices)
            gid = self._scene.add_triangles(
                o3d.core.Tensor(wv.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
            while len(gid_to_item) <= gid:
                gid_to_item.append(-1)
            gid_to_item[gid] = len(self._items)
            self._items.append(_Item(mesh, iid, wv))
        self._gid_to_item = np.asarray(gid_to_item, dtype=np.int64)
        self._all_vertices = (np.concatenate([it.world_vertices for it in self._items])
                              if self._items else np.zeros((0, 3)))

    @property
    def n_meshes(self) -> int:
        return len(self._items)

    def _roi(self, camera: Camera) -> tuple[int, int, int, int] | None:
        """Pixel window (r0, r1, c0, c1), inclusive, that contains every possible hit; None = nothing visible.

        Exact: when every vertex is in front of the camera, each triangle projects inside the bounding box of
        the projected vertices; otherwise the whole image is cast.
        """
        K = camera.intrinsics
        if len(self._all_vertices) == 0:
            return None
        pc = transform_points(camera.world_to_camera, self._all_vertices)
        if pc[:, 2].min() <= 1e-6:
            return 0, K.height - 1, 0, K.width - 1
        u = K.fx * pc[:, 0] / pc[:, 2] + K.cx
        v = K.fy * pc[:, 1] / pc[:, 2] + K.cy
        c0 = max(int(math.floor(u.min())) - 1, 0)
        c1 = min(int(math.ceil(u.max())) + 1, K.width - 1)
        r0 = max(int(math.floor(v.min())) - 1, 0)
        r1 = min(int(math.ceil(v.max())) + 1, K.height - 1)
        if c0 > c1 or r0 > r1:
            return None
        return r0, r1, c0, c1

    def cast(self, camera: Camera, window: tuple[int, int, int, int] | None = None) -> dict[str, np.ndarray]:
        """Raw Open3D hits for the pixel window (r0, r1, c0, c1) (default: the exact ROI).

        Returns numpy arrays of shape (h, w[, k]): ``t_hit`` (= z-depth, inf on miss), ``geometry_ids``,
        ``primitive_ids`` (uint32, 0xFFFFFFFF on miss), ``primitive_uvs`` (h, w, 2), ``primitive_normals``
        (h, w, 3, world frame), plus ``window``.
        """
        K = camera.intrinsics
        if window is None:
            window = self._roi(camera)
        if window is None:
            return {"window": None}
        r0, r1, c0, c1 = window
        rt = camera.rotation.T.astype(np.float64)  # camera axes in world coordinates (columns)
        xs = (np.arange(c0, c1 + 1, dtype=np.float64) - K.cx) / K.fx
        ys = (np.arange(r0, r1 + 1, dtype=np.float64) - K.cy) / K.fy
        d = (xs[None, :, None] * rt[:, 0] + ys[:, None, None] * rt[:, 1] + rt[:, 2]).astype(np.float32)
        rays = np.empty(d.shape[:2] + (6,), dtype=np.float32)
        rays[..., :3] = camera.position.astype(np.float32)
        rays[..., 3:] = d
        ans = self._scene.cast_rays(self._o3d.core.Tensor(rays), nthreads=self.nthreads)
        out = {k: ans[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids", "primitive_uvs",
                                            "primitive_normals")}
        out["window"] = window
        out["directions"] = d
        return out

    def render(self, camera: Camera, light: Light | None = None, with_normals: bool = False) -> RenderResult:
        """Render one view. ``light=None`` = unlit texture colour (THOR). Shapes: see :class:`RenderResult`."""
        K = camera.intrinsics
        H, W = K.height, K.width
        rgb = np.empty((H, W, 3), dtype=np.uint8)
        rgb[:] = self.background
        depth = np.zeros((H, W), dtype=np.float32)
        inst = np.zeros((H, W), dtype=np.int32)
        normals = np.zeros((H, W, 3), dtype=np.float32) if with_normals else None
        hits = self.cast(camera)
        if hits["window"] is None:
            return RenderResult(rgb, depth, inst, normals)
        r0, r1, c0, c1 = hits["window"]
        t = hits["t_hit"]
        gids = hits["geometry_ids"]
        hit = np.isfinite(t) & (gids != _INVALID)
        if not hit.any():
            return RenderResult(rgb, depth, inst, normals)
        rr, cc = np.nonzero(hit)
        g = gids[rr, cc].astype(np.int64)
        item_idx = self._gid_to_item[g]
        prim = hits["primitive_ids"][rr, cc].astype(np.int64)
        bary = hits["primitive_uvs"][rr, cc]
        colours = np.empty((len(rr), 3), dtype=np.float32)
        iids = np.empty(len(rr), dtype=np.int32)
        for k in np.unique(item_idx):
            sel = item_idx == k
            it = self._items[int(k)]
            corner = it.mesh.uvs[prim[sel]]  # (n, 3, 2)
            b = bary[sel]
            w0 = (1.0 - b[:, 0] - b[:, 1])[:, None]
            uv = w0 * corner[:, 0] + b[:, 0:1] * corner[:, 1] + b[:, 1:2] * corner[:, 2]
            colours[sel] = sample_texture_bilinear(it.mesh.texture, uv)
            iids[sel] = it.instance_id
        n_world = None
        if light is not None or with_normals:
            n_world = hits["primitive_normals"][rr, cc].astype(np.float32)
            nn = np.linalg.norm(n_world, axis=1, keepdims=True)
            n_world = n_world / np.where(nn > 0, nn, 1.0)
            dirs = hits["directions"][rr, cc]
            flip = np.einsum("ij,ij->i", n_world, dirs) > 0
            n_world[flip] *= -1.0
        if light is not None:
            ldir = np.asarray(light.direction, dtype=np.float64)
            if light.frame == "camera":
                ldir = camera.rotation.T @ ldir
            lam = np.clip(n_world @ (-ldir).astype(np.float32), 0.0, None)
            shade = (light.ambient + light.intensity * lam)[:, None] * np.asarray(light.colour, dtype=np.float32)
            lin = srgb_to_linear(colours / 255.0) * shade
            colours = linear_to_srgb(lin) * 255.0
        R = rr + r0
        C = cc + c0
        rgb[R, C] = np.clip(np.rint(colours), 0, 255).astype(np.uint8)
        depth[R, C] = t[rr, cc]
        inst[R, C] = iids
        if with_normals:
            assert normals is not None and n_world is not None
            normals[R, C] = n_world @ camera.rotation.T.astype(np.float32)
        return RenderResult(rgb, depth, inst, normals)


def render(scene_meshes: Sequence[tuple[TexturedMesh, np.ndarray, int]], camera: Camera, light: Light | None = None,
           with_normals: bool = False, background: Sequence[int] = (0, 0, 0)) -> RenderResult:
    """One-shot :class:`Renderer` (build the scene, render one view). Reuse a Renderer for several views."""
    return Renderer(scene_meshes, background=background).render(camera, light, with_normals)
