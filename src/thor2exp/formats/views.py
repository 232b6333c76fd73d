"""The synthetic view library layout (docs/FORMATS.md), shared by its writer and its reader.

Layout (``<root>`` = the library folder)::

    <root>/library.json                                    global camera / sphere / lighting + the object list
    <root>/meshes/<object>/textured.{obj,mtl}, texture_map.png   in-memory (procedural) objects only
    <root>/views/<object>/p<polar:03d>/a<azimuth:03d>_rgb.png     8-bit sRGB, 3 channels
    <root>/views/<object>/p<polar:03d>/a<azimuth:03d>_depth.png   uint16, depth_scale units per metre, 0 = background
    <root>/views/<object>/.render_key                      JSON: the object's render key (before its first view)
    <root>/views/<object>/COMPLETE                         JSON, written last, once every view exists

Written by :mod:`thor2exp.render.library` (``thor2-render job=views``), read by :mod:`thor2exp.data.synthetic`.
Angles are whole degrees; every function takes them in the order (azimuth, polar).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["FORMAT", "VERSION", "LIBRARY_JSON", "COMPLETE", "RENDER_KEY", "object_dir", "view_files", "view_paths"]

#: ``format`` / ``version`` of ``library.json`` (checked by the reader).
FORMAT = "thor2exp.synthetic-views"
VERSION = 1
LIBRARY_JSON = "library.json"
#: Per-object marker files inside ``views/<object>/``.
COMPLETE = "COMPLETE"
RENDER_KEY = ".render_key"


def object_dir(root: str | Path, obj: str) -> Path:
    """``<root>/views/<obj>``, the folder holding one object's views and markers."""
    return Path(root) / "views" / obj


def view_files(obj_dir: str | Path, azimuth: int, polar: int) -> tuple[Path, Path]:
    """(rgb, depth) PNG paths of the view (azimuth, polar) inside an object's folder ``views/<object>/``."""
    d = Path(obj_dir) / f"p{int(polar):03d}"
    return d / f"a{int(azimuth):03d}_rgb.png", d / f"a{int(azimuth):03d}_depth.png"


def view_paths(root: str | Path, obj: str, azimuth: int, polar: int) -> tuple[Path, Path]:
    """(rgb, depth) PNG paths of object ``obj``'s view (azimuth, polar) in the library at ``root``."""
    return view_files(object_dir(root, obj), azimuth, polar)
