"""Objects on the table: stable resting poses, footprints, and the placement strategies of the occlusion search.

A :class:`SceneObject` is an object-set entry prepared for the generator (mesh posed by the object set, resting
rotations precomputed); a :class:`PlacedObject` is one on the table (pose + footprint). :func:`initial_layout`
arranges a frame's objects for an occlusion level and :func:`repair_layout` moves one object towards the level;
:func:`thor2exp.render.scene_frame.generate_frame` drives them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..errors import ConfigError
from .mesh import ObjectSpec, TexturedMesh, transform_points
from .raycast import Camera
from .scene_params import PlacementParams

__all__ = [
    "SceneObject",
    "PlacedObject",
    "prepare_objects",
    "resting_rotations",
    "polygons_overlap",
    "initial_layout",
    "repair_layout",
]


def _rx(deg: float) -> np.ndarray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _ry(deg: float) -> np.ndarray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def _rz(rad: float) -> np.ndarray:
    c, s = math.cos(rad), math.sin(rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def _surface_centroid(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted centroid of the surface (a proxy for the centre of mass of a shell), (3,)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        return vertices.mean(axis=0)
    return ((a + b + c) / 3.0 * area[:, None]).sum(axis=0) / area.sum()


def _hull2d(points: np.ndarray) -> np.ndarray:
    """Convex hull (H, 2) float64 of 2-D points, counter-clockwise (OpenCV)."""
    h = cv2.convexHull(np.ascontiguousarray(points, dtype=np.float32), clockwise=False)
    return h.reshape(-1, 2).astype(np.float64)


def resting_rotations(mesh: TexturedMesh, upright_prob: float = 0.7,
                      contact_tol_m: float = 0.003) -> list[tuple[np.ndarray, float]]:
    """Statically stable resting orientations of a mesh on a horizontal table, with sampling weights.

    Candidates are the six axis-aligned "face down" rotations of the mesh frame (identity = the modelled, natural
    pose). A candidate is stable when the horizontal projection of the surface centroid lies strictly inside the
    support polygon (convex hull of the vertices within ``contact_tol_m`` of the lowest point). The identity gets
    weight ``upright_prob`` (if stable), the other stable ones share the rest; if nothing is stable the identity is
    returned alone. Approximate: no physics, mass assumed on the surface.
    """
    v = mesh.vertices
    cands = [np.eye(3), _rx(90), _rx(-90), _rx(180), _ry(90), _ry(-90)]
    centroid = _surface_centroid(v, mesh.triangles)
    stable = []
    for k, R in enumerate(cands):
        w = v @ R.T
        zmin = w[:, 2].min()
        contact = w[w[:, 2] <= zmin + contact_tol_m, :2]
        ok = False
        if len(contact) >= 3:
            hull = _hull2d(contact)
            c = (R @ centroid)[:2]
            if len(hull) >= 3 and cv2.contourArea(hull.astype(np.float32)) > 1e-8:
                ok = cv2.pointPolygonTest(hull.astype(np.float32).reshape(-1, 1, 2),
                                          (float(c[0]), float(c[1])), True) > 0.0005
        stable.append(ok)
    others = [k for k in range(1, 6) if stable[k]]
    if not stable[0] and not others:
        return [(np.eye(3), 1.0)]
    if not stable[0]:
        return [(cands[k], 1.0 / len(others)) for k in others]
    if not others:
        return [(np.eye(3), 1.0)]
    rest = (1.0 - upright_prob) / len(others)
    return [(np.eye(3), upright_prob)] + [(cands[k], rest) for k in others]


@dataclass(frozen=True, eq=False)
class SceneObject:
    """An object as the scene generator uses it.

    name : unique within its frames (the poses.yaml key; duplicates get ``_2``, ``_3``, ...).
    class_name / class_id : the object-set entry (class id = position in the object set).
    mesh : the object's mesh with the object set's scale / HPR applied (metres, Z up).
    rest : stable resting rotations with weights (:func:`resting_rotations`).
    """

    name: str
    class_name: str
    class_id: int
    category: str
    mesh: TexturedMesh
    rest: tuple[tuple[np.ndarray, float], ...]

    def renamed(self, name: str) -> "SceneObject":
        """The same object under another frame-unique ``name`` (a duplicate: ``mug_2`` of class ``mug``)."""
        return SceneObject(name, self.class_name, self.class_id, self.category, self.mesh, self.rest)


def prepare_objects(specs: Sequence[ObjectSpec], placement: PlacementParams = PlacementParams()
                    ) -> list[SceneObject]:
    """Object-set entries -> :class:`SceneObject` (class id = position in ``specs``), resting poses precomputed."""
    out = []
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError(f"scenes: object names must be unique, got duplicates in {names}")
    for k, s in enumerate(specs):
        mesh = s.load().transformed(s.pose, name=s.name)
        rest = tuple(resting_rotations(mesh, placement.upright_prob, placement.contact_tol_m))
        out.append(SceneObject(s.name, s.name, k, s.category, mesh, rest))
    return out


def polygons_overlap(a: np.ndarray, b: np.ndarray, gap: float = 0.0) -> bool:
    """Separating-axis test for convex polygons (N, 2) / (M, 2): True when they are closer than ``gap``."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        lens = np.linalg.norm(normals, axis=1)
        normals = normals[lens > 1e-12] / lens[lens > 1e-12, None]
        pa = a @ normals.T
        pb = b @ normals.T
        sep = np.maximum(pb.min(axis=0) - pa.max(axis=0), pa.min(axis=0) - pb.max(axis=0))
        if np.any(sep >= gap):
            return False
    return True


@dataclass(frozen=True, eq=False)
class PlacedObject:
    """An object in a scene: ``pose`` (4, 4) maps its mesh coordinates to world metres (table top z = 0)."""

    obj: SceneObject
    pose: np.ndarray
    footprint: np.ndarray  # (H, 2) convex hull of the posed mesh on the table, world xy


def _pose_object(obj: SceneObject, rest_idx: int, yaw: float, xy: np.ndarray) -> PlacedObject:
    R = _rz(yaw) @ obj.rest[rest_idx][0]
    w = obj.mesh.vertices @ R.T
    lo, hi = w.min(axis=0), w.max(axis=0)
    centre = 0.5 * (lo[:2] + hi[:2])
    t = np.array([xy[0] - centre[0], xy[1] - centre[1], -lo[2]])
    pose = np.eye(4)
    pose[:3, :3] = R
    pose[:3, 3] = t
    foot = _hull2d(w[:, :2] + t[:2])
    return PlacedObject(obj, pose, foot)


def _moved(p: PlacedObject, xy: np.ndarray) -> PlacedObject:
    centre = 0.5 * (p.footprint.min(axis=0) + p.footprint.max(axis=0))
    d = np.asarray(xy, np.float64) - centre
    pose = p.pose.copy()
    pose[:2, 3] += d
    return PlacedObject(p.obj, pose, p.footprint + d)


def _radius(p: PlacedObject) -> float:
    c = 0.5 * (p.footprint.min(axis=0) + p.footprint.max(axis=0))
    return float(np.linalg.norm(p.footprint - c, axis=1).max())


def _centre(p: PlacedObject) -> np.ndarray:
    return 0.5 * (p.footprint.min(axis=0) + p.footprint.max(axis=0))


# -- the camera's view of the table ------------------------------------------------------------------------------------


def _view_axes(cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(target on the table, forward (2,), right (2,)): the optical axis projected on the table plane."""
    c = cam.position
    fwd3 = cam.rotation[2]  # camera z axis in world coordinates
    t = -c[2] / fwd3[2] if fwd3[2] < -1e-9 else 1.0
    target = c + t * fwd3
    f = fwd3[:2] / max(np.linalg.norm(fwd3[:2]), 1e-9)
    right = np.array([f[1], -f[0]])
    return target[:2], f, right


def _in_frame(p: PlacedObject, cam: Camera, margin_px: float) -> bool:
    pc = transform_points(cam.world_to_camera @ p.pose, p.obj.mesh.vertices)
    if pc[:, 2].min() < 0.1:
        return False
    K = cam.intrinsics
    u = K.fx * pc[:, 0] / pc[:, 2] + K.cx
    v = K.fy * pc[:, 1] / pc[:, 2] + K.cy
    return bool(u.min() >= margin_px and v.min() >= margin_px and u.max() <= K.width - 1 - margin_px
                and v.max() <= K.height - 1 - margin_px)


# -- placement strategies ---------------------------------------------------------------------------------------------


def _free(cand: PlacedObject, others: Sequence[PlacedObject], gap: float) -> bool:
    return not any(polygons_overlap(cand.footprint, o.footprint, gap) for o in others)


def _random_pose(obj: SceneObject, rng: np.random.Generator) -> tuple[int, float]:
    w = np.array([r[1] for r in obj.rest], dtype=np.float64)
    k = int(rng.choice(len(w), p=w / w.sum()))
    return k, float(rng.uniform(0.0, 2.0 * math.pi))


def _uniform_spot(p: PlacedObject, others: Sequence[PlacedObject], cam: Camera, pp: PlacementParams,
                  margin: float, rng: np.random.Generator, tries: int = 30) -> PlacedObject | None:
    target, f, right = _view_axes(cam)
    for _ in range(tries):
        a, b = rng.uniform(-1, 1, size=2)
        cand = _moved(p, target + a * pp.region_m[0] * right + b * pp.region_m[1] * f)
        if _free(cand, others, pp.min_gap_m) and _in_frame(cand, cam, margin):
            return cand
    return None


def _line_of_sight_spot(p: PlacedObject, anchor: PlacedObject, others: Sequence[PlacedObject], cam: Camera,
                        level: int, pp: PlacementParams, margin: float, rng: np.random.Generator
                        ) -> PlacedObject | None:
    """Put ``p`` behind or in front of ``anchor`` along the view direction (lateral offset by level)."""
    _, f, right = _view_axes(cam)
    ra, rp = _radius(anchor), _radius(p)
    s = 1.0 if rng.uniform() < 0.5 else -1.0  # behind (p occluded) or in front (p occludes)
    lateral = rng.uniform(-0.35, 0.35) if level == 3 else rng.choice([-1.0, 1.0]) * rng.uniform(0.45, 1.0)
    base = _centre(anchor) + lateral * (ra + rp) * right
    for step in range(24):
        d = (0.3 + 0.1 * step) * (ra + rp)
        cand = _moved(p, base + s * d * f)
        if _free(cand, others, pp.min_gap_m):
            return cand if _in_frame(cand, cam, margin) else None
    return None


def initial_layout(objs: Sequence[SceneObject], level: int, cam: Camera, pp: PlacementParams, margin: float,
                   rng: np.random.Generator) -> list[PlacedObject] | None:
    """Place ``objs`` one by one at random poses, spread out (level 1) or mostly behind / in front of an object
    already placed (levels 2, 3), inside the frame with ``margin`` pixels; None when an object finds no spot."""
    placed: list[PlacedObject] = []
    target, _, _ = _view_axes(cam)
    for obj in objs:
        k, yaw = _random_pose(obj, rng)
        p = _pose_object(obj, k, yaw, target)
        cand = None
        if level > 1 and placed and rng.uniform() < 0.75:
            cand = _line_of_sight_spot(p, placed[int(rng.integers(len(placed)))], placed, cam, level, pp, margin, rng)
        if cand is None:
            cand = _uniform_spot(p, placed, cam, pp, margin, rng)
        if cand is None:
            return None
        placed.append(cand)
    return placed


def repair_layout(placed: list[PlacedObject], frac: np.ndarray, target: int, got: int | None, cam: Camera,
                  pp: PlacementParams, margin: float, rng: np.random.Generator) -> list[PlacedObject] | None:
    """Move one object towards the target level: the most occluded one away, or one behind / in front of another."""
    out = list(placed)
    if got is None or got > target:  # too occluded
        k = int(np.argmin(frac))
        others = out[:k] + out[k + 1:]
        cand = _uniform_spot(out[k], others, cam, pp, margin, rng)
    else:  # not occluded enough
        k = int(rng.integers(len(out)))
        others = out[:k] + out[k + 1:]
        anchor = others[int(rng.integers(len(others)))] if others else None
        cand = None if anchor is None else _line_of_sight_spot(out[k], anchor, others, cam, target, pp, margin, rng)
    if cand is None:
        return None
    out[k] = cand
    return out
