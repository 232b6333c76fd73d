"""The static background of a generated scene: procedural tileable textures and the table top, back wall and floor
of an environment as textured quads (renderer entries with their own instance ids, mapped to 0 in labels.png).
"""

from __future__ import annotations

import math

import numpy as np

from .mesh import TexturedMesh
from .scene_params import EnvironmentParams, TextureParams

__all__ = ["make_texture", "background_meshes"]

# Instance ids of the static background meshes in the renderer (objects use 1..k; labels.png maps these to 0).
_TABLE_ID, _WALL_ID, _FLOOR_ID = 1001, 1002, 1003


def _periodic_noise(n: int, feature_px: float, rng: np.random.Generator, aspect: float = 1.0) -> np.ndarray:
    """Tileable smooth noise (n, n) float64, zero mean, unit std: white noise low-passed in the Fourier domain."""
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n)
    fy, fx = np.meshgrid(f, f, indexing="ij")
    sigma = max(feature_px, 0.5)
    # Gaussian blur with std sigma (pixels) along x and sigma * aspect along y, periodic by construction
    g = np.exp(-2.0 * (math.pi ** 2) * ((fx * sigma) ** 2 + (fy * sigma * aspect) ** 2))
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * g))
    s = out.std()
    return (out - out.mean()) / (s if s > 0 else 1.0)


def make_texture(p: TextureParams) -> np.ndarray:
    """(resolution, resolution, 3) uint8 sRGB texture, tileable, deterministic from ``p`` (incl. its seed)."""
    n = int(p.resolution)
    rng = np.random.default_rng([int(p.seed), 7])
    px_per_m = n / p.tile_m
    feat = p.feature_m * px_per_m
    c1 = np.asarray(p.colour, np.float64)
    c2 = np.asarray(p.colour2, np.float64)
    yy, xx = np.meshgrid(np.arange(n) / n, np.arange(n) / n, indexing="ij")
    if p.kind == "noise":
        coarse = _periodic_noise(n, feat * 4, rng)
        fine = _periodic_noise(n, feat, rng)
        t = np.clip(0.5 + 0.15 * coarse, 0, 1)[..., None]
        img = c1 * (1 - t) + c2 * t
        img = img * (1.0 + p.contrast * 0.5 * fine[..., None])
    elif p.kind == "wood":
        # grain runs along u: rings in v distorted by stretched noise; an integer number of rings per tile
        warp = _periodic_noise(n, feat * 3, rng, aspect=0.15)
        rings = max(1, round(1.0 / max(p.feature_m / p.tile_m * 4, 1e-3)))
        phase = 2 * math.pi * (rings * yy + 0.08 * warp)
        t = (0.5 + 0.5 * np.sin(phase)) ** 3
        img = c1 * (1 - t[..., None]) + c2 * t[..., None]
        fine = _periodic_noise(n, max(feat * 0.3, 0.5), rng, aspect=0.1)
        img = img * (1.0 + p.contrast * 0.4 * fine[..., None])
    elif p.kind == "blocks":
        rows = max(1, round(p.tile_m / p.feature_m))  # course height = feature_m
        cols = max(1, rows // 2)  # blocks twice as long as high
        v = yy * rows
        course = np.floor(v)
        u = xx * cols + 0.5 * (course % 2)
        fu, fv = u - np.floor(u), v - course
        mortar_u = 0.03 * 2
        mortar_v = 0.03 * 2 * 0.5 * 2
        mortar = (fu < mortar_u / 2) | (fu > 1 - mortar_u / 2) | (fv < mortar_v / 2) | (fv > 1 - mortar_v / 2)
        block_shade = rng.uniform(-1, 1, size=(rows, 2 * cols + 2))
        shade = block_shade[course.astype(int) % rows, np.floor(u).astype(int) % (2 * cols + 2)]
        img = c1[None, None, :] * (1.0 + p.contrast * 0.5 * shade[..., None]) * np.ones((n, n, 1))
        img[mortar] = c2
        fine = _periodic_noise(n, 1.0, rng)
        img = img * (1.0 + p.contrast * 0.3 * fine[..., None])
    else:  # stripes
        k = max(1, round(p.tile_m / p.feature_m))
        t = 0.5 + 0.5 * np.sin(2 * math.pi * k * xx)
        img = c1 * (1 - t[..., None]) + c2 * t[..., None]
        fine = _periodic_noise(n, feat, rng)
        img = img * (1.0 + p.contrast * 0.3 * fine[..., None])
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _quad(corners: np.ndarray, uv: np.ndarray, texture: np.ndarray, name: str) -> TexturedMesh:
    """Two-triangle textured rectangle; ``corners`` (4, 3) counter-clockwise seen from the front, ``uv`` (4, 2)."""
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    return TexturedMesh(np.asarray(corners, np.float64), tri, np.asarray(uv, np.float32)[tri], texture, name)


def background_meshes(env: EnvironmentParams) -> list[tuple[TexturedMesh, np.ndarray, int]]:
    """Table top, back wall and floor of an environment as renderer entries ``(mesh, pose, instance id)``."""
    sx, sy = env.table_size_m[0] / 2, env.table_size_m[1] / 2
    t_tab, t_wall, t_floor = (make_texture(p) for p in (env.table, env.wall, env.floor))
    table = _quad(np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]]),
                  np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / env.table.tile_m, t_tab, "table")
    W, Hw, yw, zf = 8.0, 3.5, env.wall_y_m, env.floor_z_m
    wall = _quad(np.array([[-W / 2, yw, zf], [W / 2, yw, zf], [W / 2, yw, zf + Hw], [-W / 2, yw, zf + Hw]]),
                 np.array([[0, 0], [W, 0], [W, Hw], [0, Hw]]) / env.wall.tile_m, t_wall, "wall")
    F = 8.0
    floor = _quad(np.array([[-F / 2, -F / 2, zf], [F / 2, -F / 2, zf], [F / 2, yw, zf], [-F / 2, yw, zf]]),
                  np.array([[0, 0], [F, 0], [F, yw + F / 2], [0, yw + F / 2]]) / env.floor.tile_m, t_floor, "floor")
    eye = np.eye(4)
    return [(table, eye, _TABLE_ID), (wall, eye, _WALL_ID), (floor, eye, _FLOOR_ID)]
