"""Writing and verifying one unit: atomic unit folders, ``unit.json`` records, CRC-32 checks, stale temps.

A unit is written into a temporary folder whose *name* says who writes it (``.tmp-<unit>.<host>.<pid>.<start>.<r>``:
a hash of the host name, the writer's process id and start time, a random part), so the folder and its owner come
into existence in one ``mkdir``: another process cleaning stale folders (:func:`clean_stale_temps`) can never take
a live writer's folder for an orphan. Folders of an older layout (``.tmp-<unit>-<random>`` with an ``owner.json``)
are judged by that file, or, without one, kept for :data:`STALE_GRACE_S` after their last change.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
import time
import uuid
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import CacheError, ConfigError, disk_full_as_error
from . import core
from .core import EXTRA_JSON, UNIT_JSON, VERIFY_LEVELS, UnitInputs, UnitResult, check_name, jsonable, read_json, \
    write_json


def write_unit(units_dir: Path, unit: str, result: UnitResult, inputs: UnitInputs | None = None) -> dict[str, Any]:
    """Write one unit atomically (temp folder -> ``os.replace``); returns its ``unit.json`` record.

    Arrays are stored exactly as given (the stage picks float32 / float64). ``inputs``: the unit's input
    fingerprint (recorded, so a later run recomputes the unit only when its inputs changed). Raises
    :class:`CacheError` for object arrays or inconsistent first dimensions, and
    :class:`~thor2exp.errors.DiskFullError` naming the unit folder when the disk is full (the temporary folder is
    removed).
    """
    check_name("unit", unit)
    units_dir = Path(units_dir)
    units_dir.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.ascontiguousarray(v) for k, v in result.arrays.items()}
    if not arrays:
        raise CacheError(f"unit {unit}: a unit must return at least one array (use shape (0, ...) when empty)")
    lengths = {k: (v.shape[0] if v.ndim else None) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1 or None in lengths.values():
        raise CacheError(f"unit {unit}: arrays must share their first dimension, got {lengths}")
    for k, v in arrays.items():
        check_name("array", k)
        if v.dtype.hasobject or v.dtype.kind not in "biuf":
            raise CacheError(f"unit {unit}: array {k!r} has dtype {v.dtype}; only bool/int/float are cached")
    final = units_dir / unit
    tmp = units_dir / temp_name(unit)
    try:
        with disk_full_as_error(final):
            tmp.mkdir()  # the name carries the owner: at no moment can a cleaner take it for an orphan
            record: dict[str, Any] = {"unit": unit, "n": int(next(iter(lengths.values()))), "arrays": {}}
            for k, v in sorted(arrays.items()):
                p = tmp / f"{k}.npy"
                np.save(p, v, allow_pickle=False)
                record["arrays"][k] = {"file": p.name, "dtype": v.dtype.str, "shape": list(v.shape),
                                       "bytes": p.stat().st_size, "crc32": core.crc32_file(p)}
            extra_text = json.dumps(jsonable(dict(result.extra)), sort_keys=True)
            (tmp / EXTRA_JSON).write_text(extra_text)
            record["extra"] = {"bytes": len(extra_text.encode()), "crc32": core.crc32_file(tmp / EXTRA_JSON)}
            record["skips"] = result.skips.to_dict()
            if inputs is not None:
                record["inputs"] = inputs.to_dict()
            write_json(tmp / UNIT_JSON, record)  # last: a unit folder without it is partial
            try:
                os.replace(tmp, final)
            except OSError:
                # Another process wrote this unit meanwhile (units are deterministic: same content); prepare()
                # deletes corrupt and stale units before recomputing them, so an existing folder here is a
                # finished one.
                if not (final / UNIT_JSON).is_file():
                    raise
                shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return record


def verify_unit(unit_dir: Path, level: str = "checksum",
                stamp: Mapping[str, Sequence[int]] | None = None) -> tuple[dict[str, Any] | None, str | None]:
    """Check one unit folder against its ``unit.json``.

    ``level``: ``"exists"`` (unit.json parses), ``"size"`` (+ every file has its recorded size: one ``stat``
    per file; the ``.npy`` headers are checked when the arrays are opened), ``"checksum"`` (+ CRC-32 of every
    file and its ``.npy`` header's dtype and shape, except files whose (size, mtime_ns) equal ``stamp``, the
    state recorded by the last checksum pass), ``"full"`` (CRC-32 of every file, ignoring stamps).
    Returns ``(record, None)`` when valid, ``(None, why)`` otherwise. Input staleness is checked by the caller
    (:func:`is_stale`).
    """
    if level not in VERIFY_LEVELS:
        raise ConfigError(f"verify={level!r}: expected one of {VERIFY_LEVELS}")
    unit_dir = Path(unit_dir)
    if not unit_dir.is_dir():
        return None, "missing"
    try:
        record = read_json(unit_dir / UNIT_JSON)
        arrays = record["arrays"]
        extra = record["extra"]
        int(record["n"])
    except FileNotFoundError:
        return None, "no unit.json (partial unit)"
    except (OSError, ValueError, KeyError, TypeError) as e:
        return None, f"unreadable unit.json ({type(e).__name__}: {e})"
    if level == "exists":
        return record, None
    files = [(unit_dir / a["file"], a) for a in arrays.values()] + [(unit_dir / EXTRA_JSON, extra)]
    for p, a in files:
        try:
            st = p.stat()
        except FileNotFoundError:
            return None, f"{p.name} missing"
        size = st.st_size
        if size != a["bytes"]:
            return None, f"{p.name} has {size} bytes, expected {a['bytes']} (truncated or altered)"
        if level == "checksum" and stamp is not None and list(stamp.get(p.name, ())) == [size, st.st_mtime_ns]:
            continue  # unchanged since the last checksum pass
        if level in ("checksum", "full"):
            if core.crc32_file(p) != a["crc32"]:
                return None, f"{p.name}: CRC-32 mismatch (altered)"
            if p.suffix == ".npy":
                why = check_npy_header(p, a)
                if why:
                    return None, why
    return record, None


def is_stale(record: Mapping[str, Any], inputs: UnitInputs) -> bool:
    """True when the unit was computed from other inputs than ``inputs`` (or recorded none)."""
    rec = record.get("inputs")
    return not isinstance(rec, Mapping) or rec.get("hash") != inputs.hash


def unit_stamp(unit_dir: Path, record: Mapping[str, Any]) -> dict[str, list[int]]:
    """{file name: [size, mtime_ns]} of a unit's checksummed files (recorded after a checksum pass)."""
    names = [a["file"] for a in record["arrays"].values()] + [EXTRA_JSON]
    out = {}
    for n in names:
        st = (unit_dir / n).stat()
        out[n] = [int(st.st_size), int(st.st_mtime_ns)]
    return out


def check_npy_header(p: Path, a: Mapping[str, Any]) -> str | None:
    try:
        with open(p, "rb") as f:
            version = np.lib.format.read_magic(f)
            reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = reader(f)
    except (ValueError, OSError, SyntaxError) as e:
        return f"{p.name}: unreadable .npy header ({e})"
    if dtype.str != a["dtype"] or list(shape) != a["shape"]:
        return f"{p.name}: header says {dtype.str}{list(shape)}, expected {a['dtype']}{a['shape']}"
    return None


def load_npy(p: Path, a: Mapping[str, Any], mmap: bool) -> np.ndarray:
    """One unit array, checked against its unit.json record (CacheError naming the file otherwise)."""
    try:
        arr = np.load(p, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise CacheError(f"{p}: unreadable cached array ({e}); run prepare_data() to repair the entry") from e
    if arr.dtype.str != a["dtype"] or list(arr.shape) != a["shape"]:
        raise CacheError(f"{p}: holds {arr.dtype.str}{list(arr.shape)}, expected {a['dtype']}{a['shape']}; "
                         f"run prepare_data() to repair the entry")
    return arr


#: A temporary unit folder of the older layout without an ``owner.json`` counts as live this long after its last
#: change (its writer may be between ``mkdir`` and writing the file); folders of the current layout carry their
#: owner in their name and need no grace period.
STALE_GRACE_S = 3600.0

_TEMP_RE = re.compile(r"^\.tmp-(?P<unit>[A-Za-z0-9][A-Za-z0-9_\-]*)\.(?P<host>[0-9a-f]{8})\.(?P<pid>\d+)\."
                      r"(?P<start>\d+)\.(?P<rand>[0-9a-f]+)$")


def host_tag(host: str | None = None) -> str:
    """8 hex digits naming a host in temporary folder names (a hash: host names may hold any character)."""
    return hashlib.sha256((socket.gethostname() if host is None else host).encode()).hexdigest()[:8]


def process_start(pid: int) -> int:
    """The start time of process ``pid`` in clock ticks since boot (Linux ``/proc/<pid>/stat``, field 22), so a
    recycled pid is not taken for the writer; 0 where ``/proc`` is not available or the process is gone."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as f:
            stat = f.read().decode("ascii", "replace")
        return int(stat[stat.rindex(")") + 2:].split()[19])
    except (OSError, ValueError, IndexError):
        return 0


def temp_name(unit: str) -> str:
    """The name of this process's temporary folder for ``unit``: ``.tmp-<unit>.<host>.<pid>.<start>.<random>``."""
    pid = os.getpid()
    return f".tmp-{unit}.{host_tag()}.{pid}.{process_start(pid)}.{uuid.uuid4().hex[:8]}"


def temp_is_live(p: Path, now: float | None = None) -> bool:
    """Whether the temporary unit folder ``p`` may belong to a live writer: one of another host (not ours to
    judge), or of this host whose process (pid and start time) is alive; a folder of the older layout is judged
    by its ``owner.json``, or, without one, is live for :data:`STALE_GRACE_S` after its last change."""
    m = _TEMP_RE.match(p.name)
    if m is not None:
        if m["host"] != host_tag():
            return True
        pid, start = int(m["pid"]), int(m["start"])
        if not pid_alive(pid):
            return False
        return start == 0 or process_start(pid) in (0, start)
    try:
        owner = read_json(p / "owner.json")
    except FileNotFoundError:
        try:
            age = (time.time() if now is None else now) - p.stat().st_mtime
        except FileNotFoundError:
            return False  # gone meanwhile (renamed into place or removed)
        return age < STALE_GRACE_S
    except (OSError, ValueError):
        return True  # unreadable: leave it alone
    if not isinstance(owner, dict):
        return True
    return owner.get("host") != socket.gethostname() or pid_alive(int(owner.get("pid", -1)))


def live_writers(units_dir: Path) -> list[Path]:
    """Temporary unit folders of live writers on this host (or of another host: not ours to judge)."""
    if not units_dir.is_dir():
        return []
    return [p for p in units_dir.glob(".tmp-*") if temp_is_live(p)]


def clean_stale_temps(units_dir: Path) -> int:
    """Remove temporary unit folders left by dead processes of this host; returns how many."""
    if not units_dir.is_dir():
        return 0
    removed = 0
    for p in units_dir.glob(".tmp-*"):
        if temp_is_live(p):
            continue  # a live writer (another shard on this host) or another machine's
        shutil.rmtree(p, ignore_errors=True)
        removed += 1
    return removed


def pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
