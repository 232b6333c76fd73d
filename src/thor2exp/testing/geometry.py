"""Analytic RGB-D stand-ins for tests and benchmarks (not used by the library itself).

* :class:`Box` / :class:`Cylinder`: solids in the camera frame (metres, OpenCV axes), ray-cast exactly per pixel.
* :func:`render_scene`: z-buffered depth (metres, 0 = background), instance labels (1..n in list order) and
  colours (a per-face / per-half colour, so TOPS2 sees colour structure).
* :func:`demo_frame`: six boxes and cylinders at 0.8-1.5 m in a 1280 x 720 UW-IS frame, some overlapping.
* :func:`box_surface`: a dense sample of a box's surface (for view-normalisation tests without rendering).
* :func:`camera_pose` / :func:`box_view`: THOR's view-sphere camera and the exact depth image of an axis-aligned
  box at the origin seen from it (slab-method ray casting; the synthetic view libraries the tests fabricate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..camera import Intrinsics

__all__ = ["Box", "Cylinder", "render_scene", "demo_frame", "random_rotation", "box_surface", "camera_pose",
           "box_view"]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation (3, 3) (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 2] = -q[:, 2]
    return q


@dataclass(frozen=True)
class Box:
    """Box with centre (3,) m, rotation (3, 3) (columns = box axes in the camera frame), half extents (3,) m,
    and one uint8 colour per face (6, 3) in the order +x, +y, +z, −x, −y, −z of the box frame."""

    center: tuple[float, float, float]
    rotation: np.ndarray
    half: tuple[float, float, float]
    colors: np.ndarray

    def corners(self) -> np.ndarray:
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return (s * np.asarray(self.half)) @ np.asarray(self.rotation).T + np.asarray(self.center)

    def intersect(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameters t (M,) (inf = miss) and face ids (M,) for rays from the origin along d (M, 3)."""
        r = np.asarray(self.rotation)
        o = -np.asarray(self.center) @ r  # origin in box coordinates
        dl = d @ r
        h = np.asarray(self.half)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-h - o) / dl
            t2 = (h - o) / dl
        tlo, thi = np.minimum(t1, t2), np.maximum(t1, t2)
        tlo = np.where(np.isnan(tlo), -np.inf, tlo)
        thi = np.where(np.isnan(thi), np.inf, thi)
        tmin, tmax = tlo.max(axis=1), thi.min(axis=1)
        axis = tlo.argmax(axis=1)
        hit = (tmax >= tmin) & (tmin > 0)
        side = np.take_along_axis(dl, axis[:, None], 1)[:, 0] > 0  # entering through the -face
        face = np.where(side, axis + 3, axis)
        return np.where(hit, tmin, np.inf), face


@dataclass(frozen=True)
class Cylinder:
    """Cylinder with centre (3,) m, unit axis (3,), radius and half height in metres, colours (2, 3) uint8 for
    the two halves along the axis (plus caps in the colour of their half)."""

    center: tuple[float, float, float]
    axis: tuple[float, float, float]
    radius: float
    half_height: float
    colors: np.ndarray

    def corners(self) -> np.ndarray:
        a = np.asarray(self.axis, dtype=np.float64)
        a = a / np.linalg.norm(a)
        c = np.asarray(self.center)
        e = self.radius * np.ones(3)
        pts = [c + s * self.half_height * a + np.array([i, j, k]) * e
               for s in (-1, 1) for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]
        return np.array(pts)

    def intersect(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(self.axis, dtype=np.float64)
        a = a / np.linalg.norm(a)
        o = -np.asarray(self.center, dtype=np.float64)
        da = d @ a
        oa = o @ a
        dp = d - da[:, None] * a
        op = o - oa * a
        A = np.einsum("ij,ij->i", dp, dp)
        B = 2 * (dp @ op)
        C = op @ op - self.radius ** 2
        disc = B * B - 4 * A * C
        best = np.full(len(d), np.inf)
        with np.errstate(invalid="ignore", divide="ignore"):
            sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
            for t in ((-B - sq) / (2 * A), (-B + sq) / (2 * A)):
                z = oa + t * da
                ok = (t > 0) & (np.abs(z) <= self.half_height)
                best = np.where(ok & (t < best), t, best)
            for s in (-1.0, 1.0):
                t = (s * self.half_height - oa) / da
                p = o + t[:, None] * d
                rr = p - (p @ a)[:, None] * a
                ok = (t > 0) & (np.einsum("ij,ij->i", rr, rr) <= self.radius ** 2)
                best = np.where(ok & (t < best), t, best)
        z = oa + best * da
        half = np.where(np.isfinite(z) & (z > 0), 1, 0)
        return best, half


def render_scene(objects: list, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast ``objects`` -> rgb (H, W, 3) uint8, depth (H, W) float64 metres (0 = background), labels
    (H, W) uint8 (object i -> i + 1). Only each object's projected bounding rectangle is ray-cast."""
    h, w = intrinsics.height, intrinsics.width
    depth = np.zeros((h, w))
    zbuf = np.full((h, w), np.inf)
    labels = np.zeros((h, w), dtype=np.uint8)
    rgb = np.full((h, w, 3), 40, dtype=np.uint8)
    for i, obj in enumerate(objects):
        cr = obj.corners()
        if (cr[:, 2] <= 0).any():
            raise ValueError("objects must lie in front of the camera")
        u = intrinsics.fx * cr[:, 0] / cr[:, 2] + intrinsics.cx
        v = intrinsics.fy * cr[:, 1] / cr[:, 2] + intrinsics.cy
        c0, c1 = max(int(math.floor(u.min())) - 1, 0), min(int(math.ceil(u.max())) + 2, w)
        r0, r1 = max(int(math.floor(v.min())) - 1, 0), min(int(math.ceil(v.max())) + 2, h)
        if c0 >= c1 or r0 >= r1:
            continue
        rr, cc = np.mgrid[r0:r1, c0:c1]
        d = np.stack([(cc.ravel() - intrinsics.cx) / intrinsics.fx, (rr.ravel() - intrinsics.cy) / intrinsics.fy,
                      np.ones(rr.size)], axis=1)
        t, part = obj.intersect(d)
        t = t.reshape(rr.shape)
        part = part.reshape(rr.shape)
        win = zbuf[r0:r1, c0:c1]
        nearer = t < win
        win[nearer] = t[nearer]
        depth[r0:r1, c0:c1][nearer] = t[nearer]  # ray d has d_z = 1, so t is the depth Z
        labels[r0:r1, c0:c1][nearer] = i + 1
        rgb[r0:r1, c0:c1][nearer] = np.asarray(obj.colors, dtype=np.uint8)[part[nearer]]
    return rgb, depth, labels


def demo_frame(seed: int = 0, intrinsics: Intrinsics | None = None, noise_m: float = 0.0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Six boxes / cylinders (8-22 cm) at 0.8-1.5 m in a 1280 x 720 frame (UW-IS intrinsics), neighbours
    overlapping in the image (so some objects are occluded) and the first one cut by the left image border.
    ``noise_m``: Gaussian depth noise (m) on object pixels, then millimetre quantisation, like a real sensor.
    Returns rgb, depth_m, labels (1..6) and the solids."""
    rng = np.random.default_rng(seed)
    K = intrinsics or Intrinsics.uwis()
    objs: list = []
    for i in range(6):
        col, row = i % 3, i // 3
        z = 0.8 + 0.7 * rng.random()
        x = (col - 1) * 0.17 * z + rng.normal(0, 0.01) - (0.47 * z if i == 0 else 0.0)
        y = (row - 0.5) * 0.16 * z + rng.normal(0, 0.01)
        colors = rng.integers(0, 256, (6, 3)).astype(np.uint8)
        if i % 2 == 0:
            half = tuple(sorted(rng.uniform(0.04, 0.11, 3), reverse=True))
            objs.append(Box((x, y, z), random_rotation(rng), half, colors))
        else:
            ax = rng.normal(size=3)
            objs.append(Cylinder((x, y, z), tuple(ax / np.linalg.norm(ax)), float(rng.uniform(0.03, 0.05)),
                                 float(rng.uniform(0.05, 0.10)), colors[:2]))
    rgb, depth, labels = render_scene(objs, K)
    if noise_m > 0:
        m = depth > 0
        depth[m] = np.round((depth[m] + rng.normal(0, noise_m, int(m.sum()))) * 1000.0) / 1000.0
    return rgb, depth, labels, objs


def box_surface(extent: tuple[float, float, float], step: float, rng: np.random.Generator | None = None,
                jitter: float = 0.0) -> np.ndarray:
    """Points (N, 3) on the six faces of an axis-aligned box [0, ex] x [0, ey] x [0, ez] on a grid of spacing
    <= ``step`` that includes the edges, optionally jittered by Gaussian noise of ``jitter`` (same unit)."""
    ex, ey, ez = extent
    out = []
    for axis, (a, b) in enumerate(((ey, ez), (ex, ez), (ex, ey))):
        u, v = np.meshgrid(np.linspace(0, a, int(math.ceil(a / step)) + 1),
                           np.linspace(0, b, int(math.ceil(b / step)) + 1), indexing="ij")
        u, v = u.ravel(), v.ravel()
        for val in (0.0, extent[axis]):
            p = np.zeros((len(u), 3))
            others = [k for k in range(3) if k != axis]
            p[:, axis] = val
            p[:, others[0]] = u
            p[:, others[1]] = v
            out.append(p)
    pts = np.unique(np.round(np.concatenate(out), 12), axis=0)
    if rng is not None and jitter > 0:
        pts = pts + rng.normal(0, jitter, pts.shape)
    return pts


# -- the view-sphere camera and a box seen from it (fabricated synthetic view libraries) ------------------------------


def camera_pose(azimuth_deg: float, polar_deg: float, radius: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """THOR's view-sphere camera (spec §1.2): (position (3,), R (3, 3) whose columns are the OpenCV camera axes
    x = right, y = down, z = forward in world coordinates). World: Z up; a = 0 is on the −Y side looking along +Y.
    """
    a, b = math.radians(azimuth_deg), math.radians(polar_deg)
    pos = radius * np.array([math.sin(b) * math.sin(a), -math.sin(b) * math.cos(a), math.cos(b)])
    h, p = a, b - math.pi / 2  # Panda3D HPR = (a, b - 90, 0): M = Rz(h) Rx(p)
    Rz = np.array([[math.cos(h), -math.sin(h), 0], [math.sin(h), math.cos(h), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    M = Rz @ Rx
    right, forward, up = M[:, 0], M[:, 1], M[:, 2]
    return pos, np.stack([right, -up, forward], axis=1)


def box_view(half_extents: Sequence[float], azimuth: float, polar: float, K: Intrinsics,
             radius: float = 1.5) -> np.ndarray:
    """Depth (H, W) float64 metres (z along the optical axis, 0 = background) of an axis-aligned box centred at the
    world origin, seen from the view-sphere camera (a, b). Slab-method ray casting."""
    pos, R = camera_pose(azimuth, polar, radius)
    rows, cols = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    d_cam = np.stack([(cols - K.cx) / K.fx, (rows - K.cy) / K.fy, np.ones_like(cols)], axis=-1)  # z = 1
    d_w = d_cam @ R.T
    he = np.asarray(half_extents, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-he - pos) / d_w
        t2 = (he - pos) / d_w
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, 0.0)  # t along a ray with unit z component = depth z
