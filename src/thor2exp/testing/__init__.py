"""Stand-ins for tests and benchmarks: never imported by the library itself.

* :mod:`thor2exp.testing.color`: :func:`small_network`, a quick 8³ Mapper colour network (``SMALL_PARAMS``).
* :mod:`thor2exp.testing.descriptors`: :class:`FakePalette` (a palette with a known Δ, 64 colour sets),
  :func:`color_set_id`, :func:`aligned_cloud` (a THOR-like final aligned cloud).
* :mod:`thor2exp.testing.geometry`: analytic solids (:class:`Box`, :class:`Cylinder`) ray-cast exactly per pixel by
  :func:`render_scene`, :func:`demo_frame` (six solids in a UW-IS frame), :func:`box_surface`,
  :func:`random_rotation`; :func:`camera_pose` (THOR's view-sphere camera) and :func:`box_view` (the exact depth
  of a box seen from it). These small exact ray casters are independent of the renderer (``thor2exp.render``), so
  the geometry, descriptor and reader tests do not depend on it.
"""

from .color import SMALL_PARAMS, small_network
from .descriptors import N_SETS, FakePalette, aligned_cloud, color_set_id
from .geometry import Box, Cylinder, box_surface, box_view, camera_pose, demo_frame, random_rotation, render_scene

__all__ = [
    "SMALL_PARAMS",
    "small_network",
    "N_SETS",
    "FakePalette",
    "aligned_cloud",
    "color_set_id",
    "Box",
    "Cylinder",
    "box_surface",
    "box_view",
    "camera_pose",
    "demo_frame",
    "random_rotation",
    "render_scene",
]
