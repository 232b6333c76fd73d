"""Stable content hashes for parameters, configs and file manifests (cache keys, artifact keys)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np


#: Name of the optional class attribute of a parameter dataclass listing fields that were added after cache keys
#: built from it existed: such a field is left out of the canonical form while it holds its declared default, so
#: every key made before the field existed stays valid; any other value enters the key as usual.
KEY_OPTIONAL_FIELDS = "KEY_OPTIONAL_FIELDS"


def _omitted(obj: Any, f: dataclasses.Field) -> bool:
    if f.name not in getattr(type(obj), KEY_OPTIONAL_FIELDS, ()):
        return False
    if f.default is dataclasses.MISSING:
        raise TypeError(f"{type(obj).__name__}.{f.name} is listed in {KEY_OPTIONAL_FIELDS} but has no plain default")
    v = getattr(obj, f.name)
    return type(v) is type(f.default) and v == f.default


def _canonical(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _canonical(getattr(obj, f.name)) for f in dataclasses.fields(obj) if not _omitted(obj, f)}
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": hashlib.sha256(np.ascontiguousarray(obj).tobytes()).hexdigest(),
                "dtype": str(obj.dtype), "shape": list(obj.shape)}
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, float):
        # repr round-trips exactly; json would too, but be explicit about -0.0 / nan.
        return {"__float__": repr(obj)}
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    try:  # OmegaConf containers
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(obj, (DictConfig, ListConfig)):
            return _canonical(OmegaConf.to_container(obj, resolve=True))
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"cannot hash value of type {type(obj).__name__}: {obj!r}")


def canonical_json(obj: Any) -> str:
    """JSON text that is identical for equal values (sorted keys, exact floats)."""
    return json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":"))


def stable_hash(*parts: Any, length: int = 16) -> str:
    """Hex digest (``length`` chars) of the canonical JSON of ``parts``."""
    h = hashlib.sha256(canonical_json(list(parts)).encode()).hexdigest()
    return h[:length]


def file_manifest(paths: Iterable[Path], root: Path | None = None) -> list[tuple[str, int, int]]:
    """(relative path, size, mtime_ns) per file, sorted: a cheap manifest of the inputs of a stage.

    A file outside ``root`` (a side file such as an OCID ``class_map`` kept next to, not inside, the dataset) is
    named by its absolute path."""
    out = []
    for p in paths:
        p = Path(p)
        st = p.stat()
        if root is None:
            rel = str(p)
        else:
            try:
                rel = str(p.relative_to(root))
            except ValueError:
                rel = str(p.resolve())
        out.append((rel, int(st.st_size), int(st.st_mtime_ns)))
    return sorted(out)
