"""The embedded procedural household object set (the project's default data, no downloads).

16 objects built from parameters (surfaces of revolution, swept tubes, boxes), realistic sizes in metres
(every object 0.05-0.28 m long, so that it fits TOPS' 0.30 m slicing range), each with a painted texture
(base colour + smooth, seeded colour variation + design elements such as labels, stripes and spots) and a
UW-IS-style category (kitchen / food / tools). The set contains

* **shape groups** (identical geometry, different colour: only colour separates them, exercising M2 / TOPS2):
  ``can_{red,green,blue}``, ``mug_{red,blue}``, ``cereal_box_{yellow,purple}``, ``ball_{orange,green}``;
* **colour groups** (the same palette colour, different shape: only shape separates them, exercising M1 / TOPS):
  red = ``can_red, mug_red, bowl_red, apple_red``; blue = ``can_blue, mug_blue, bottle_blue``;
  yellow = ``cereal_box_yellow, banana_yellow``;
* singletons: ``plate_cream``, ``hammer``, ``screwdriver``.

Every object is modelled in its natural resting pose (Z up, resting on z = min), then translated so its
bounding-box centre is at the origin; ``hpr = (0, 0, 0)``. The seed changes the colour-variation patterns
and, per shape group (shared by all members), small size variations (±4 %); the same seed gives identical
meshes and textures. Objects are returned in memory; :func:`write_object_set` saves them as ordinary
textured OBJ folders (+ ``manifest.yaml``), so they go through the same loader as user meshes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .mesh import ObjectSpec, TexturedMesh, write_mesh_manifest, write_textured_obj

__all__ = ["CATEGORIES", "PALETTE", "procedural_objects", "write_object_set"]

CATEGORIES = ("kitchen", "food", "tools")

#: sRGB base colours shared by the colour groups (identical base colour = "same colour").
PALETTE: dict[str, tuple[int, int, int]] = {
    "red": (196, 30, 36),
    "green": (40, 150, 60),
    "blue": (30, 70, 180),
    "yellow": (235, 200, 40),
    "purple": (120, 50, 150),
    "orange": (240, 120, 20),
    "ball_green": (190, 220, 50),
    "cream": (236, 226, 200),
    "white": (245, 245, 240),
    "silver": (180, 182, 186),
    "steel": (120, 124, 130),
    "wood": (160, 110, 60),
    "black": (30, 30, 32),
    "brown": (90, 60, 30),
}

_TEX_W = 256
Painter = Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]


@dataclass
class _Part:
    """Geometry with local uvs in [0, 1]^2 (per corner) and a painter for its own band of the texture."""

    vertices: np.ndarray  # (V, 3)
    triangles: np.ndarray  # (F, 3)
    uv: np.ndarray  # (F, 3, 2) local
    painter: Painter
    rows: int = 96


# ----------------------------------------------------------------------------------------------------------------------
# Geometry primitives


def _lathe(profile: np.ndarray, n_seg: int = 48) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface of revolution about +Z of a (P, 2) (r, z) profile; outward for a profile running bottom -> top
    along the outside. Local uv: u = angle / 2pi, v = normalised arc length along the profile."""
    prof = np.asarray(profile, dtype=np.float64)
    P = len(prof)
    seg = np.linalg.norm(np.diff(prof, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    v = s / s[-1]
    th = np.linspace(0.0, 2.0 * math.pi, n_seg + 1)
    th[-1] = 0.0  # exact closure of the seam (same position, u = 1)
    r = prof[:, 0][:, None]
    verts = np.stack([r * np.cos(th)[None, :], r * np.sin(th)[None, :],
                      np.repeat(prof[:, 1][:, None], n_seg + 1, axis=1)], axis=2).reshape(-1, 3)
    tris, uvs = _grid_triangles(P, n_seg, v)
    return verts, tris, uvs


def _grid_triangles(P: int, n_seg: int, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles and per-corner uvs of a (P rings) x (n_seg + 1 columns) vertex grid (ring-major), u = column /
    n_seg, v = ``v`` (P,) per ring; two triangles (a, b, c), (a, c, d) per quad."""
    u = np.linspace(0.0, 1.0, n_seg + 1)
    ii, jj = np.meshgrid(np.arange(P - 1), np.arange(n_seg), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    a = ii * (n_seg + 1) + jj
    b = a + 1
    c = a + (n_seg + 1) + 1
    d = a + (n_seg + 1)
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    uv_a = np.stack([u[jj], v[ii]], 1)
    uv_b = np.stack([u[jj + 1], v[ii]], 1)
    uv_c = np.stack([u[jj + 1], v[ii + 1]], 1)
    uv_d = np.stack([u[jj], v[ii + 1]], 1)
    uvs = np.concatenate([np.stack([uv_a, uv_b, uv_c], 1), np.stack([uv_a, uv_c, uv_d], 1)])
    return tris, uvs


def _tube(centre: np.ndarray, radius: np.ndarray, n_seg: int = 32,
          modulation: Callable[[np.ndarray], np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tube swept along a (P, 3) centre line with (P,) radii (0 at both ends closes it), parallel-transport
    frames. Local uv: u = angle / 2pi, v = normalised arc length."""
    c = np.asarray(centre, dtype=np.float64)
    P = len(c)
    tang = np.gradient(c, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n = np.cross(tang[0], ref)
    n /= np.linalg.norm(n)
    normals = [n]
    for k in range(1, P):
        n = n - tang[k] * np.dot(n, tang[k])
        n /= np.linalg.norm(n)
        normals.append(n)
    N = np.array(normals)
    B = np.cross(tang, N)
    th = np.linspace(0.0, 2.0 * math.pi, n_seg + 1)
    th[-1] = 0.0
    rad = np.asarray(radius, dtype=np.float64)[:, None] * np.ones((1, n_seg + 1))
    if modulation is not None:
        rad = rad * modulation(th)[None, :]
    verts = (c[:, None, :] + rad[:, :, None] * (np.cos(th)[None, :, None] * N[:, None, :]
                                                + np.sin(th)[None, :, None] * B[:, None, :])).reshape(-1, 3)
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    v = s / s[-1]
    # orientation: outward normal (N cos + B sin); (a, b, c) runs counter-clockwise seen from outside
    tris, uvs = _grid_triangles(P, n_seg, v)
    return verts, tris, uvs


def _box_faces(size: tuple[float, float, float], centre: tuple[float, float, float] = (0, 0, 0)) -> list[tuple]:
    """Six quads of an axis-aligned box, each (vertices (4,3), triangles (2,3), local uv (2,3,2)), outward,
    with local (s, t) = (right, up) as seen from outside (top/bottom: s along +x)."""
    sx, sy, sz = (0.5 * x for x in size)
    cx, cy, cz = centre
    # (origin corner, s-edge, t-edge) with s x t pointing outward
    quads = [
        ((-sx, -sy, -sz), (2 * sx, 0, 0), (0, 0, 2 * sz)),   # front (-y)
        ((sx, -sy, -sz), (0, 2 * sy, 0), (0, 0, 2 * sz)),    # right (+x)
        ((sx, sy, -sz), (-2 * sx, 0, 0), (0, 0, 2 * sz)),    # back (+y)
        ((-sx, sy, -sz), (0, -2 * sy, 0), (0, 0, 2 * sz)),   # left (-x)
        ((-sx, -sy, sz), (2 * sx, 0, 0), (0, 2 * sy, 0)),    # top (+z)
        ((-sx, sy, -sz), (2 * sx, 0, 0), (0, -2 * sy, 0)),   # bottom (-z)
    ]
    out = []
    for o, e1, e2 in quads:
        o = np.array(o) + np.array([cx, cy, cz])
        e1 = np.array(e1, dtype=np.float64)
        e2 = np.array(e2, dtype=np.float64)
        v = np.array([o, o + e1, o + e1 + e2, o + e2])
        t = np.array([[0, 1, 2], [0, 2, 3]])
        st = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
        out.append((v, t, st[t]))
    return out


def _rot_y90(v: np.ndarray) -> np.ndarray:
    """Rotate +Z onto +X (lathe axis -> horizontal): (x, y, z) -> (z, y, -x)."""
    return np.stack([v[:, 2], v[:, 1], -v[:, 0]], axis=1)


# ----------------------------------------------------------------------------------------------------------------------
# Painting


def _smooth_noise(u: np.ndarray, v: np.ndarray, rng: np.random.Generator, n_terms: int = 6) -> np.ndarray:
    """Smooth zero-mean noise in about [-1, 1], periodic in u (integer u-frequencies), from ``rng``."""
    out = np.zeros_like(u)
    for _ in range(n_terms):
        ku = int(rng.integers(1, 9))
        kv = float(rng.uniform(0.5, 6.0))
        ph = float(rng.uniform(0, 2 * math.pi))
        out += np.sin(2 * math.pi * (ku * u + kv * v) + ph)
    return out / math.sqrt(n_terms / 2.0)


def _solid(colour: tuple[int, int, int], amp: float = 10.0) -> Painter:
    def paint(u, v, rng):
        n = _smooth_noise(u, v, rng)
        return np.asarray(colour, dtype=np.float64)[None, None, :] * (1.0 + amp / 255.0 * n[..., None])
    return paint


def _banded(bands: list[tuple[float, float, tuple[int, int, int]]], base: tuple[int, int, int],
            amp: float = 8.0, stripes: tuple[int, int, int] | None = None) -> Painter:
    """Base colour with horizontal (constant-v) bands; optional thin diagonal stripes on the widest band."""
    def paint(u, v, rng):
        img = np.empty(u.shape + (3,))
        img[:] = np.asarray(base, dtype=np.float64)
        for v0, v1, col in bands:
            m = (v >= v0) & (v < v1)
            img[m] = col
        if stripes is not None:
            m = (np.sin(2 * math.pi * (6 * u + 3 * v)) > 0.85)
            img[m] = stripes
        n = _smooth_noise(u, v, rng)
        return img * (1.0 + amp / 255.0 * n[..., None])
    return paint


def _spotted(base: tuple[int, int, int], spot: tuple[int, int, int], n_spots: int, spot_r: float,
             tip: tuple[int, int, int] | None = None, tip_len: float = 0.0, amp: float = 12.0) -> Painter:
    """Fruit-like skin: base + smooth variation + round spots (+ darker tips at both ends of v)."""
    def paint(u, v, rng):
        img = np.empty(u.shape + (3,))
        img[:] = np.asarray(base, dtype=np.float64)
        n = _smooth_noise(u, v, rng)
        img *= 1.0 + amp / 255.0 * n[..., None]
        for _ in range(n_spots):
            su, sv = rng.uniform(0, 1), rng.uniform(0.1, 0.9)
            du = np.minimum(np.abs(u - su), 1 - np.abs(u - su))
            m = (du ** 2 + (v - sv) ** 2) < spot_r ** 2
            img[m] = 0.5 * img[m] + 0.5 * np.asarray(spot, dtype=np.float64)
        if tip is not None and tip_len > 0:
            m = (v < tip_len) | (v > 1 - tip_len)
            img[m] = tip
        return img
    return paint


def _label(base: tuple[int, int, int], logo: tuple[int, int, int], text_col: tuple[int, int, int],
           amp: float = 6.0) -> Painter:
    """Box face: base colour, a large ellipse 'logo', a row of small 'text' bars."""
    def paint(u, v, rng):
        img = np.empty(u.shape + (3,))
        img[:] = np.asarray(base, dtype=np.float64)
        m = ((u - 0.5) / 0.35) ** 2 + ((v - 0.62) / 0.2) ** 2 < 1
        img[m] = logo
        bars = (v > 0.2) & (v < 0.3) & (np.sin(2 * math.pi * 9 * u) > 0.2) & (u > 0.12) & (u < 0.88)
        img[bars] = text_col
        n = _smooth_noise(u, v, rng)
        return img * (1.0 + amp / 255.0 * n[..., None])
    return paint


# ----------------------------------------------------------------------------------------------------------------------
# Assembly


def _assemble(parts: list[_Part], name: str, rng: np.random.Generator) -> TexturedMesh:
    """Merge parts into one mesh with one texture (parts stacked in v-bands, sampled at texel centres so the
    bilinear lookup never bleeds across bands), drop zero-area triangles, centre the bounding box at 0."""
    H = sum(p.rows for p in parts)
    tex = np.zeros((H, _TEX_W, 3), dtype=np.float64)
    verts, tris, uvs = [], [], []
    row0 = 0
    off = 0
    for p in parts:
        n = p.rows
        uu, vv = np.meshgrid(np.arange(_TEX_W) / (_TEX_W - 1), (n - 1 - np.arange(n)) / (n - 1))
        tex[row0:row0 + n] = p.painter(uu, vv, rng)
        uv = np.array(p.uv, dtype=np.float64)
        g = np.empty_like(uv)
        g[..., 0] = (0.5 + uv[..., 0] * (_TEX_W - 1)) / _TEX_W
        g[..., 1] = 1.0 - (row0 + (n - 1) * (1.0 - uv[..., 1]) + 0.5) / H
        v = np.asarray(p.vertices, dtype=np.float64)
        t = np.asarray(p.triangles, dtype=np.int64)
        area = np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
        keep = area > 1e-12
        verts.append(v)
        tris.append(t[keep] + off)
        uvs.append(g[keep])
        off += len(v)
        row0 += n
    V = np.concatenate(verts)
    lo, hi = V.min(0), V.max(0)
    V = V - 0.5 * (lo + hi)
    texture = np.clip(np.rint(tex), 0, 255).astype(np.uint8)
    return TexturedMesh(V, np.concatenate(tris).astype(np.int32), np.concatenate(uvs).astype(np.float32),
                        texture, name)


def _smooth_profile(points: list[tuple[float, float]], n: int = 10) -> np.ndarray:
    """Densify a polyline by Chaikin corner cutting (2 rounds) for gently rounded edges; endpoints kept."""
    p = np.asarray(points, dtype=np.float64)
    for _ in range(2):
        q = [p[0]]
        for a, b in zip(p[:-1], p[1:]):
            q.append(0.75 * a + 0.25 * b)
            q.append(0.25 * a + 0.75 * b)
        q.append(p[-1])
        p = np.asarray(q)
    return p


# ----------------------------------------------------------------------------------------------------------------------
# The object builders (sizes in metres)


def _can(s: float, body: tuple[int, int, int]) -> list[_Part]:
    r, h = 0.033 * s, 0.122 * s
    prof = np.array([(0, 0), (0.027 * s, 0), (r, 0.008 * s), (r, h - 0.008 * s), (0.029 * s, h), (0, h)])
    v, t, uv = _lathe(_resample(prof, 40), 48)
    # the profile's arc length: bottom disc ~0.22, side ~0.62, top ~0.2 of v
    bands = [(0.0, 0.2, PALETTE["silver"]), (0.42, 0.5, PALETTE["white"]), (0.8, 1.01, PALETTE["silver"])]
    return [_Part(v, t, uv, _banded(bands, body, stripes=PALETTE["white"]), rows=128)]


def _mug(s: float, body: tuple[int, int, int]) -> list[_Part]:
    ro, h, w = 0.041 * s, 0.096 * s, 0.004 * s
    prof = _smooth_profile([(0, 0), (ro - 0.004 * s, 0), (ro, 0.006 * s), (ro, h), (ro - w, h),
                            (ro - w, 0.008 * s), (0, 0.008 * s)])
    v, t, uv = _lathe(_resample(prof, 48), 56)
    # handle: a half ring in the x-z plane outside +x
    ang = np.linspace(-math.pi / 2, math.pi / 2, 24)
    rc = 0.028 * s
    centre = np.stack([ro - 0.006 * s + rc * np.cos(ang), np.zeros_like(ang), 0.5 * h + rc * np.sin(ang)], 1)
    rad = np.full(len(ang), 0.0055 * s)
    rad[0] = rad[-1] = 0.0
    hv, ht, huv = _tube(centre, rad, 16)
    return [_Part(v, t, uv, _banded([(0.55, 1.01, _shade(body, 0.85))], body), rows=128),
            _Part(hv, ht, huv, _solid(body), rows=32)]


def _cereal_box(s: float, body: tuple[int, int, int]) -> list[_Part]:
    faces = _box_faces((0.14 * s, 0.05 * s, 0.19 * s))
    parts = []
    for k, (v, t, uv) in enumerate(faces):
        if k in (0, 2):
            painter = _label(body, PALETTE["white"], PALETTE["black"])
        else:
            painter = _banded([(0.45, 0.55, PALETTE["white"])], body)
        parts.append(_Part(v, t, uv, painter, rows=48))
    return parts


def _ball(s: float, body: tuple[int, int, int], seam: tuple[int, int, int]) -> list[_Part]:
    R = 0.034 * s
    th = np.linspace(0, math.pi, 40)
    prof = np.stack([R * np.sin(th), -R * np.cos(th)], 1)
    prof[0, 0] = prof[-1, 0] = 0.0
    v, t, uv = _lathe(prof, 48)

    def paint(u, vv, rng):
        base = _solid(body, 14.0)(u, vv, rng)
        # a tennis-ball-like seam: a curve that wanders up and down twice around the equator
        curve = 0.5 + 0.22 * np.sin(4 * math.pi * u)
        m = np.abs(vv - curve) < 0.02
        base[m] = seam
        return base
    return [_Part(v, t, uv, paint, rows=128)]


def _apple(s: float, body: tuple[int, int, int]) -> list[_Part]:
    R = 0.04 * s
    th = np.linspace(0, math.pi, 44)
    r = R * np.sin(th) * (1.0 - 0.08 * np.cos(th))
    z = -0.92 * R * np.cos(th)
    z = z + 0.012 * s * np.exp(-(th / 0.35) ** 2) - 0.015 * s * np.exp(-((math.pi - th) / 0.35) ** 2)
    r[0] = r[-1] = 0.0
    v, t, uv = _lathe(np.stack([r, z], 1), 48)
    stem_c = np.stack([np.zeros(8), np.zeros(8), np.linspace(z[-1] - 0.002 * s, z[-1] + 0.014 * s, 8)], 1)
    stem_c[:, 0] += np.linspace(0, 0.003 * s, 8)
    sr = np.full(8, 0.002 * s)
    sr[0] = sr[-1] = 0.0
    sv, st, suv = _tube(stem_c, sr, 8)
    skin = _spotted(body, PALETTE["yellow"], 14, 0.03)
    return [_Part(v, t, uv, skin, rows=128), _Part(sv, st, suv, _solid(PALETTE["brown"]), rows=16)]


def _banana(s: float, body: tuple[int, int, int]) -> list[_Part]:
    Rc, span = 0.12 * s, 1.45
    ang = np.linspace(-span / 2, span / 2, 48)
    centre = np.stack([Rc * np.sin(ang), Rc * np.cos(ang) - Rc, 0.012 * s * np.sin(np.linspace(0, math.pi, 48))], 1)
    x = np.linspace(0, 1, 48)
    rad = 0.0175 * s * np.sqrt(np.clip(np.sin(math.pi * x), 0, 1)) + 0.0
    rad[1] = rad[-2] = 0.004 * s
    rad[0] = rad[-1] = 0.0
    v, t, uv = _tube(centre, rad, 30, modulation=lambda th: 1.0 + 0.07 * np.cos(5 * th))
    skin = _spotted(body, PALETTE["brown"], 20, 0.015, tip=PALETTE["brown"], tip_len=0.04)
    return [_Part(v, t, uv, skin, rows=128)]


def _bowl(s: float, body: tuple[int, int, int]) -> list[_Part]:
    th = np.linspace(0, math.pi / 2, 12)
    outer = [(0.0, 0.0), (0.035 * s, 0.0)] + [(0.035 * s + 0.045 * s * math.sin(a), 0.055 * s * (1 - math.cos(a)) * 1.0)
                                              for a in th[1:]]
    inner = [(0.076 * s - 0.041 * s * math.sin(a), 0.055 * s * (1 - math.cos(a)) + 0.006 * s)
             for a in th[::-1][:-1]] + [(0.035 * s, 0.006 * s), (0.0, 0.006 * s)]
    prof = outer + [(0.078 * s, 0.057 * s)] + inner
    prof = np.array(prof)
    prof[:, 1] = np.minimum(prof[:, 1], 0.057 * s)
    v, t, uv = _lathe(_resample(prof, 48), 56)
    return [_Part(v, t, uv, _banded([(0.44, 0.5, PALETTE["white"])], body), rows=128)]


def _plate(s: float, body: tuple[int, int, int]) -> list[_Part]:
    prof = _smooth_profile([(0, 0.0), (0.07 * s, 0.0), (0.11 * s, 0.018 * s), (0.108 * s, 0.021 * s),
                            (0.07 * s, 0.005 * s), (0.0, 0.005 * s)])
    v, t, uv = _lathe(_resample(prof, 40), 64)
    return [_Part(v, t, uv, _banded([(0.43, 0.47, PALETTE["blue"]), (0.53, 0.57, PALETTE["blue"])], body, amp=5.0),
                  rows=128)]


def _bottle(s: float, body: tuple[int, int, int]) -> list[_Part]:
    prof = _smooth_profile([(0, 0), (0.033 * s, 0), (0.035 * s, 0.006 * s), (0.035 * s, 0.13 * s),
                            (0.03 * s, 0.16 * s), (0.014 * s, 0.18 * s), (0.013 * s, 0.2 * s),
                            (0.015 * s, 0.2 * s), (0.015 * s, 0.22 * s), (0, 0.22 * s)])
    v, t, uv = _lathe(_resample(prof, 60), 48)
    bands = [(0.3, 0.55, PALETTE["white"]), (0.86, 1.01, PALETTE["black"])]
    return [_Part(v, t, uv, _banded(bands, body), rows=160)]


def _hammer(s: float) -> list[_Part]:
    L = 0.23 * s
    prof = _smooth_profile([(0, 0), (0.012 * s, 0), (0.014 * s, 0.05 * s), (0.012 * s, L - 0.02 * s),
                            (0.011 * s, L - 0.01 * s), (0, L - 0.01 * s)])
    hv, ht, huv = _lathe(_resample(prof, 40), 24)
    hv = _rot_y90(hv)
    parts = [_Part(hv, ht, huv, _banded([(0.0, 0.3, PALETTE["black"])], PALETTE["wood"], amp=14.0), rows=96)]
    for v, t, uv in _box_faces((0.028 * s, 0.11 * s, 0.028 * s), centre=(L - 0.014 * s, 0.015 * s, 0.0)):
        parts.append(_Part(v, t, uv, _solid(PALETTE["steel"], 8.0), rows=16))
    return parts


def _screwdriver(s: float) -> list[_Part]:
    ridges = [(0.016 * s if k % 2 == 0 else 0.0145 * s, 0.01 * s + 0.08 * s * k / 10) for k in range(11)]
    prof = [(0, 0), (0.012 * s, 0.0), (0.015 * s, 0.004 * s)] + ridges + [(0.009 * s, 0.1 * s),
                                                                          (0.0035 * s, 0.1 * s), (0.0035 * s, 0.19 * s),
                                                                          (0.0015 * s, 0.2 * s), (0, 0.2 * s)]
    v, t, uv = _lathe(_resample(np.array(prof), 60), 32)
    v = _rot_y90(v)
    # the handle covers v < ~0.55 of the profile length
    return [_Part(v, t, uv, _banded([(0.0, 0.5, PALETTE["red"]), (0.5, 0.56, PALETTE["black"])],
                                   PALETTE["silver"], stripes=None), rows=128)]


def _resample(profile: np.ndarray, n: int) -> np.ndarray:
    """Insert points so that no profile segment is longer than total_length / n (keeps every corner)."""
    p = np.asarray(profile, dtype=np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    step = seg.sum() / n
    out = [p[0]]
    for a, b, L in zip(p[:-1], p[1:], seg):
        k = max(1, int(math.ceil(L / step)))
        for j in range(1, k + 1):
            out.append(a + (b - a) * j / k)
    return np.asarray(out)


def _shade(c: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    return (int(round(c[0] * f)), int(round(c[1] * f)), int(round(c[2] * f)))


# (name, category, shape group, colour group, builder(size factor) -> parts)
def _catalogue() -> list[tuple[str, str, str, str, Callable[[float], list[_Part]]]]:
    P = PALETTE
    return [
        ("can_red", "food", "can", "red", lambda s: _can(s, P["red"])),
        ("can_green", "food", "can", "green", lambda s: _can(s, P["green"])),
        ("can_blue", "food", "can", "blue", lambda s: _can(s, P["blue"])),
        ("cereal_box_yellow", "food", "cereal_box", "yellow", lambda s: _cereal_box(s, P["yellow"])),
        ("cereal_box_purple", "food", "cereal_box", "purple", lambda s: _cereal_box(s, P["purple"])),
        ("apple_red", "food", "apple", "red", lambda s: _apple(s, P["red"])),
        ("banana_yellow", "food", "banana", "yellow", lambda s: _banana(s, P["yellow"])),
        ("mug_red", "kitchen", "mug", "red", lambda s: _mug(s, P["red"])),
        ("mug_blue", "kitchen", "mug", "blue", lambda s: _mug(s, P["blue"])),
        ("bowl_red", "kitchen", "bowl", "red", lambda s: _bowl(s, P["red"])),
        ("plate_cream", "kitchen", "plate", "cream", lambda s: _plate(s, P["cream"])),
        ("bottle_blue", "kitchen", "bottle", "blue", lambda s: _bottle(s, P["blue"])),
        ("ball_orange", "tools", "ball", "orange", lambda s: _ball(s, P["orange"], P["white"])),
        ("ball_green", "tools", "ball", "ball_green", lambda s: _ball(s, P["ball_green"], P["white"])),
        ("hammer", "tools", "hammer", "wood", _hammer),
        ("screwdriver", "tools", "screwdriver", "red_silver", _screwdriver),
    ]


def procedural_objects(seed: int = 0) -> list[ObjectSpec]:
    """The 16 procedural objects (in memory), deterministic from ``seed``.

    Returns ObjectSpecs with ``mesh`` set, ``path=None``, ``hpr=(0, 0, 0)``, ``scale=1`` and
    ``info = {"shape_group", "colour_group", "size_factor"}``. Members of a shape group share the size factor
    (so their geometry is identical); texture variation comes from a per-object stream of the seed.
    """
    seed = int(seed)
    cat = _catalogue()
    groups = sorted({g for _, _, g, _, _ in cat})
    grng = np.random.default_rng([seed, 0])
    size = {g: float(np.round(grng.uniform(0.96, 1.04), 4)) for g in groups}
    out = []
    for k, (name, category, shape, colour, build) in enumerate(cat):
        s = size[shape]
        mesh = _assemble(build(s), name, np.random.default_rng([seed, 1, k]))
        out.append(ObjectSpec(name, category, mesh, (0.0, 0.0, 0.0), 1.0, None,
                              {"shape_group": shape, "colour_group": colour, "size_factor": s}))
    return out


def write_object_set(out_dir: str | Path, seed: int = 0, objects: list[ObjectSpec] | None = None) -> list[ObjectSpec]:
    """Write the procedural set (or ``objects``) as ``<out_dir>/<name>/textured.{obj,mtl}`` + ``texture_map.png``
    and ``<out_dir>/manifest.yaml`` (loadable with :func:`load_mesh_manifest`). Returns the specs with paths."""
    out_dir = Path(out_dir)
    objs = procedural_objects(seed) if objects is None else list(objects)
    written = []
    for o in objs:
        p = write_textured_obj(o.load(), out_dir / o.name)
        written.append(o.with_path(p))
    write_mesh_manifest(written, out_dir / "manifest.yaml")
    return written
