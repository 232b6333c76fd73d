"""Synthetic data engine: textured meshes, CPU ray casting, THOR's view sphere, the procedural object set.

Public API (docs/render.md has a usage example):

* meshes: :class:`TexturedMesh`, :func:`load_textured_obj`, :func:`write_textured_obj`, :class:`ObjectSpec`,
  :func:`load_mesh_manifest`, :func:`hpr_matrix` (Panda3D setHpr), :func:`object_pose`;
* rendering: :class:`Camera`, :class:`Light`, :class:`Renderer`, :func:`render` -> :class:`RenderResult`;
* view sphere: :class:`ViewSphereParams`, :class:`LightingParams`, :func:`sphere_camera`, :func:`view_grid`,
  :func:`render_view_library` -> :class:`LibrarySummary`;
* objects: :func:`procedural_objects`, :func:`write_object_set`, :class:`ObjectSetParams`, :func:`load_object_set`.

(The cluttered-scene generator builds on this API: ``scenes`` (the dataset, its public entry point) with
``scene_params``, ``backdrop``, ``arrangement``, ``scene_camera``, ``scene_frame``, ``uwis_writer`` and ``sensor``;
``app`` and ``contact`` are the ``thor2-render`` app and its contact sheet. Layout names and tables come from
:mod:`thor2exp.formats`.)
"""

from .library import LibrarySummary, render_view_library
from .mesh import (
    ObjectSpec,
    TexturedMesh,
    hpr_matrix,
    load_mesh_manifest,
    load_textured_obj,
    mesh_files_hash,
    object_pose,
    transform_points,
    write_mesh_manifest,
    write_textured_obj,
)
from .objects import ObjectSetParams, load_object_set
from .procedural import CATEGORIES, procedural_objects, write_object_set
from .raycast import Camera, Light, RenderResult, Renderer, colour_temperature_rgb, look_at, render
from .sphere import LightingParams, ViewSphereParams, sphere_camera, view_grid

__all__ = [
    "CATEGORIES",
    "Camera",
    "LibrarySummary",
    "Light",
    "LightingParams",
    "ObjectSetParams",
    "ObjectSpec",
    "RenderResult",
    "Renderer",
    "TexturedMesh",
    "ViewSphereParams",
    "colour_temperature_rgb",
    "hpr_matrix",
    "load_mesh_manifest",
    "load_object_set",
    "load_textured_obj",
    "look_at",
    "mesh_files_hash",
    "object_pose",
    "procedural_objects",
    "render",
    "render_view_library",
    "sphere_camera",
    "transform_points",
    "view_grid",
    "write_mesh_manifest",
    "write_object_set",
    "write_textured_obj",
]
