"""Choosing the object set of a run from config: the embedded procedural set or a manifest of user meshes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import ConfigError
from .mesh import ObjectSpec, load_mesh_manifest

__all__ = ["ObjectSetParams", "load_object_set"]


@dataclass(frozen=True)
class ObjectSetParams:
    """Which objects to render.

    source : ``"procedural"`` (the embedded set, :func:`procedural_objects`) or ``"manifest"`` (user meshes). A
        ``manifest`` given with ``source="procedural"`` (``thor2-render render.objects.manifest=m.yaml`` over the
        default object group) selects the manifest: naming one is asking for those meshes.
    seed : procedural set seed.
    manifest : path of the YAML manifest (source = manifest), a relative path is relative to ``base_dir``
        (default: the working folder, the apps' rule for every path a user types).
    include : optional subset of object names, in the order to use (empty = all, in set order).
    """

    source: str = "procedural"
    seed: int = 0
    manifest: str | None = None
    include: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.source not in ("procedural", "manifest"):
            raise ConfigError(f"objects.source must be 'procedural' or 'manifest', got {self.source!r}")
        if self.source == "procedural" and self.manifest not in (None, ""):
            object.__setattr__(self, "source", "manifest")
        if self.source == "manifest" and not self.manifest:
            raise ConfigError("objects.manifest: give the path of a mesh manifest YAML when source=manifest")


def load_object_set(params: ObjectSetParams, base_dir: str | Path | None = None) -> list[ObjectSpec]:
    """The :class:`ObjectSpec` list selected by ``params`` (class id = position in the returned list)."""
    if params.source == "procedural":
        from .procedural import procedural_objects

        objs = procedural_objects(params.seed)
    else:
        p = Path(str(params.manifest))
        if not p.is_absolute() and base_dir is not None:
            p = Path(base_dir) / p
        objs = load_mesh_manifest(p)
    if params.include:
        by_name = {o.name: o for o in objs}
        missing = [n for n in params.include if n not in by_name]
        if missing:
            raise ConfigError(f"objects.include: unknown object name(s) {missing}; available: {sorted(by_name)}")
        objs = [by_name[n] for n in params.include]
    return objs
