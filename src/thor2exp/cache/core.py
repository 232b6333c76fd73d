"""What a stage provides, keys, input fingerprints and small file helpers of the cache engine.

Nothing here knows about descriptors, datasets or geometry: a *stage* is anything with the
:class:`CacheStage` shape (a name, a version, its key inputs, its unit names and a ``compute(unit)``).
"""

from __future__ import annotations

import dataclasses
import json
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from ..errors import CacheError, ConfigError, SkipCounter
from ..hashing import stable_hash
from ..runinfo import atomic_write_text

CACHE_FORMAT = "thor2exp.descriptor-cache"
#: Bump when the on-disk layout changes; it enters every key, so old entries are simply not found.
#: 2: input manifests per unit (``unit.json["inputs"]``) instead of one manifest in the entry key.
CACHE_FORMAT_VERSION = 2
VERIFY_LEVELS = ("exists", "size", "checksum", "full")

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")
UNIT_JSON = "unit.json"
EXTRA_JSON = "extra.json"
COMPLETE = "COMPLETE"
META = "meta.json"
STAMPS = "verified.json"


class CacheWarning(UserWarning):
    """A cache entry or unit was found corrupt or partial and is being recomputed."""


# ----------------------------------------------------------------------------------------------------------
# What a stage provides
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KeyInputs:
    """Everything a stage's output depends on, besides the stage name and version.

    Parameters
    ----------
    config:
        The stage's resolved, validated parameters (frozen parameter dataclasses or plain JSON values, defaults
        filled in: two spellings of one setting must give equal values). Enters the entry key.
    upstream:
        Key of the upstream artefact (e.g. a colour network's ``.key``), or ``None``. Enters the entry key.
    shared_inputs:
        JSON-able description of the input files that every unit reads (e.g. ``[(relative path, size,
        mtime_ns), ...]``): a change recomputes every unit. Does not enter the entry key.
    unit_inputs:
        unit name -> JSON-able description of the input files that unit reads (same form): a change recomputes
        only that unit. Missing units read only ``shared_inputs``. Does not enter the entry key.

    Paths in the manifests should be relative to the dataset root, so that moving the dataset (with ``cp -p``
    / ``rsync -t``) recomputes nothing.
    """

    config: Any
    upstream: str | None = None
    shared_inputs: Any = None
    unit_inputs: Mapping[str, Any] | None = None


@dataclass
class UnitResult:
    """What a stage returns for one work unit.

    ``arrays``: name -> array; every array has the same first dimension ``n`` (the unit's records, possibly 0);
    dtypes must be numeric or bool (no object arrays). ``skips``: objects of this unit that could not be
    computed, per reason. ``extra``: a small JSON-serialisable payload (e.g. the excluded objects with their
    reasons, per-record facts that are not arrays).
    """

    arrays: Mapping[str, np.ndarray]
    skips: SkipCounter = field(default_factory=SkipCounter)
    extra: Mapping[str, Any] = field(default_factory=dict)


@runtime_checkable
class CacheStage(Protocol):
    """The shape of a cacheable stage. It must be picklable (it is sent to worker processes) and cheap to
    send: hold parameters and paths, and build heavy resources lazily inside :meth:`compute`."""

    name: str
    version: int

    def key_inputs(self) -> KeyInputs: ...

    def units(self) -> Sequence[str]: ...

    def compute(self, unit: str) -> UnitResult: ...


# ----------------------------------------------------------------------------------------------------------
# Keys and small helpers
# ----------------------------------------------------------------------------------------------------------


def parse_shard(shard: str | tuple[int, int] | None) -> tuple[int, int] | None:
    """``"i/n"`` (or ``(i, n)``) -> ``(i, n)`` with ``0 <= i < n``; ``None``, ``""`` and ``"0/1"`` mean unsharded."""
    if shard is None or shard == "":
        return None
    if isinstance(shard, str):
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", shard)
        if not m:
            raise ConfigError(f"shard={shard!r}: expected 'i/n' with 0 <= i < n (e.g. shard=0/4), or null")
        i, n = int(m.group(1)), int(m.group(2))
    else:
        i, n = (int(v) for v in shard)
    if n < 1 or not 0 <= i < n:
        raise ConfigError(f"shard={shard!r}: expected 'i/n' with 0 <= i < n (e.g. shard=0/4), or null")
    return None if n == 1 else (i, n)


def check_name(kind: str, name: str) -> None:
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise CacheError(f"invalid {kind} name {name!r}: use letters, digits, '_' and '-' (it becomes a folder name)")


def jsonable(obj: Any) -> Any:
    """Plain JSON view of a config (dataclasses -> dicts, tuples -> lists) for meta.json (not for the key)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


@dataclass(frozen=True)
class UnitInputs:
    """The input fingerprint of one unit: ``hash`` of (shared inputs, the unit's inputs) and the file list
    (``files``: the JSON view of both manifests, for naming what changed)."""

    hash: str
    files: Any

    def to_dict(self) -> dict[str, Any]:
        return {"hash": self.hash, "files": self.files}


def unit_inputs(shared: Any, own: Any) -> UnitInputs:
    files = {"shared": jsonable(shared), "unit": jsonable(own)}
    return UnitInputs(stable_hash(files, length=32), files)


def changed_inputs(old: Mapping[str, Any] | None, new: UnitInputs, limit: int = 3) -> str:
    """A short description of what changed between two input fingerprints (names the first few files)."""
    if not old or "files" not in old:
        return "no input record (written by an older version)"

    def rows(files: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for part in ("shared", "unit"):
            v = (files or {}).get(part)
            if isinstance(v, list):
                for r in v:
                    if isinstance(r, (list, tuple)) and r:
                        out[str(r[0])] = list(r[1:])
                    else:
                        out[json.dumps(r, sort_keys=True)] = None
            elif v is not None:
                out[f"<{part}>"] = v
        return out

    a, b = rows(old["files"]), rows(new.files)
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if not diff:
        return "inputs changed"
    shown = ", ".join(diff[:limit]) + (f" (+{len(diff) - limit} more)" if len(diff) > limit else "")
    return f"input changed: {shown}"


@dataclass(frozen=True)
class EntryId:
    """A resolved cache entry: its key, folder, unit list and the input fingerprint of every unit."""

    stage: str
    version: int
    key: str
    path: Path
    units: tuple[str, ...]
    meta: Mapping[str, Any]
    inputs: Mapping[str, UnitInputs]


def resolve_entry(stage: CacheStage, cache_root: str | Path) -> EntryId:
    """Compute the stage's key, entry folder and per-unit input fingerprints (reads manifests; creates nothing).

    Key = ``stable_hash`` of (cache format version, stage name, stage version, the stage's resolved config,
    the upstream key, the unit list). The input manifests do not enter the key: each unit records its own
    fingerprint, so a changed input file recomputes only the units that read it.
    """
    check_name("stage", stage.name)
    units = tuple(stage.units())
    for u in units:
        check_name("unit", u)
    if len(set(units)) != len(units):
        raise CacheError(f"stage {stage.name}: duplicate unit names")
    ki = stage.key_inputs()
    if not isinstance(ki, KeyInputs):
        raise CacheError(f"stage {stage.name}: key_inputs() returned {type(ki).__name__}, not KeyInputs")
    per_unit = dict(ki.unit_inputs or {})
    unknown = sorted(set(per_unit) - set(units))
    if unknown:
        raise CacheError(f"stage {stage.name}: unit_inputs names unknown unit(s) {unknown[:5]}")
    key = stable_hash(CACHE_FORMAT_VERSION, stage.name, int(stage.version), ki.config, ki.upstream, list(units),
                      length=20)
    meta = {
        "format": CACHE_FORMAT,
        "format_version": CACHE_FORMAT_VERSION,
        "stage": stage.name,
        "stage_version": int(stage.version),
        "key": key,
        "config": jsonable(ki.config),
        "upstream": ki.upstream,
        "units": list(units),
    }
    inputs = {u: unit_inputs(ki.shared_inputs, per_unit.get(u)) for u in units}
    return EntryId(stage.name, int(stage.version), key, Path(cache_root) / stage.name / key, units, meta, inputs)


def crc32_file(path: Path, block: int = 1 << 23) -> str:
    crc = 0
    with open(path, "rb") as f:
        while True:
            b = f.read(block)
            if not b:
                break
            crc = zlib.crc32(b, crc)
    return f"{crc & 0xFFFFFFFF:08x}"


def write_json(path: Path, obj: Any) -> None:
    """Atomic JSON write (temporary file + ``os.replace``)."""
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True))


def read_json(path: Path) -> Any:
    with open(path) as f:
        return json.load(f)
