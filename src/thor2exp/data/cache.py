"""Content-keyed, resumable, shardable on-disk cache of per-unit arrays (descriptors and their metadata).

``prepare`` computes, ``open_entry`` only loads (the LightningDataModule split: ``prepare_data`` / ``setup``).
A *stage* (anything with the :class:`CacheStage` shape) names its work units and computes one unit at a time;
this module owns keys, files, verification, parallelism, sharding and loading. No pickle is ever written or
read: arrays are ``.npy`` files (``np.load(allow_pickle=False)``, memory-mapped) and metadata is JSON.

Entry layout (``docs/cache.md``)::

    <cache_root>/<stage>/<key>/meta.json            key inputs + unit list; counts and skip report when complete
    <cache_root>/<stage>/<key>/units/<unit>/<a>.npy one file per array; all arrays of a unit share dim 0
    <cache_root>/<stage>/<key>/units/<unit>/extra.json  small JSON payload of the unit (e.g. excluded objects)
    <cache_root>/<stage>/<key>/units/<unit>/unit.json   sizes + CRC-32 of every file above, skip counts (last)
    <cache_root>/<stage>/<key>/COMPLETE             written last, when every unit exists and verified

Key = ``stable_hash`` of (cache format version, stage name, stage version, the stage's resolved config,
the upstream key (the colour network's), the input manifest, the unit list). Batch size, worker counts and
paths are not stage inputs, so they cannot enter it.

A unit is written into a temporary folder and ``os.replace``-d into place, so a unit folder is either absent
or whole. An interrupted run leaves whole units plus stale temporary folders (removed on the next run); the
next ``prepare`` computes only the missing units. A unit whose files do not match ``unit.json`` (truncated,
altered, missing) is deleted and recomputed with a :class:`CacheWarning`.

Parallelism: ``workers > 1`` starts that many worker processes (``multiprocessing``, start method ``spawn``
by default) which take unit names from a queue, compute and write the unit themselves and report a small
summary; the results do not depend on the worker count because units are independent and loaded in unit
order. Sharding: shard ``i`` of ``n`` computes the units whose position ``u`` in the unit list has
``u % n == i``; whichever process finds every unit present writes ``COMPLETE``.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import queue as queue_mod
import re
import shutil
import socket
import sys
import time
import traceback
import uuid
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from ..errors import CacheError, ConfigError, SkipCounter
from ..hashing import stable_hash
from ..runinfo import atomic_write_text

CACHE_FORMAT = "thor2exp.descriptor-cache"
#: Bump when the on-disk layout changes; it enters every key, so old entries are simply not found.
CACHE_FORMAT_VERSION = 1
VERIFY_LEVELS = ("exists", "size", "checksum", "full")

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")
_UNIT_JSON = "unit.json"
_EXTRA_JSON = "extra.json"
_COMPLETE = "COMPLETE"
_META = "meta.json"
_STAMPS = "verified.json"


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
        The stage's resolved config subtree (frozen parameter dataclasses or plain JSON values).
    upstream:
        Key of the upstream artefact (the colour network's ``.key``), or ``None``.
    manifest:
        JSON-able description of the inputs (e.g. ``[(relative path, size, mtime_ns), ...]``); paths must be
        relative to the dataset root so that moving the dataset does not change the key.
    """

    config: Any
    upstream: str | None = None
    manifest: Any = None


@dataclass
class UnitResult:
    """What a stage returns for one work unit.

    ``arrays``: name -> array; every array has the same first dimension ``n`` (the unit's records, possibly 0);
    dtypes must be numeric or bool (no object arrays). ``skips``: objects of this unit that could not be
    described, per reason. ``extra``: a small JSON-serialisable payload (e.g. the excluded objects with their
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


def _check_name(kind: str, name: str) -> None:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise CacheError(f"invalid {kind} name {name!r}: use letters, digits, '_' and '-' (it becomes a folder name)")


def _jsonable(obj: Any) -> Any:
    """Plain JSON view of a config (dataclasses -> dicts, tuples -> lists) for meta.json (not for the key)."""
    import dataclasses

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


@dataclass(frozen=True)
class EntryId:
    """A resolved cache entry: its key, folder and unit list (what :func:`prepare` and :func:`open_entry` use)."""

    stage: str
    version: int
    key: str
    path: Path
    units: tuple[str, ...]
    meta: Mapping[str, Any]


def resolve_entry(stage: CacheStage, cache_root: str | Path) -> EntryId:
    """Compute the stage's key and entry folder (computes the manifest once; creates nothing)."""
    _check_name("stage", stage.name)
    units = tuple(stage.units())
    for u in units:
        _check_name("unit", u)
    if len(set(units)) != len(units):
        raise CacheError(f"stage {stage.name}: duplicate unit names")
    ki = stage.key_inputs()
    key = stable_hash(CACHE_FORMAT_VERSION, stage.name, int(stage.version), ki.config, ki.upstream, ki.manifest,
                      list(units), length=20)
    meta = {
        "format": CACHE_FORMAT,
        "format_version": CACHE_FORMAT_VERSION,
        "stage": stage.name,
        "stage_version": int(stage.version),
        "key": key,
        "config": _jsonable(ki.config),
        "upstream": ki.upstream,
        "manifest_hash": stable_hash(ki.manifest, length=32),
        "manifest_entries": len(ki.manifest) if isinstance(ki.manifest, (list, tuple)) else None,
        "units": list(units),
    }
    return EntryId(stage.name, int(stage.version), key, Path(cache_root) / stage.name / key, units, meta)


def _crc32_file(path: Path, block: int = 1 << 23) -> str:
    crc = 0
    with open(path, "rb") as f:
        while True:
            b = f.read(block)
            if not b:
                break
            crc = zlib.crc32(b, crc)
    return f"{crc & 0xFFFFFFFF:08x}"


def _write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True))


def _read_json(path: Path) -> Any:
    with open(path) as f:
        return json.load(f)


# ----------------------------------------------------------------------------------------------------------
# Writing and verifying one unit
# ----------------------------------------------------------------------------------------------------------


def write_unit(units_dir: Path, unit: str, result: UnitResult) -> dict[str, Any]:
    """Write one unit atomically (temp folder -> ``os.replace``); returns its ``unit.json`` record.

    Arrays are stored exactly as given (the stage picks float32 / float64). Raises :class:`CacheError` for
    object arrays or inconsistent first dimensions.
    """
    _check_name("unit", unit)
    units_dir = Path(units_dir)
    units_dir.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.ascontiguousarray(v) for k, v in result.arrays.items()}
    if not arrays:
        raise CacheError(f"unit {unit}: a unit must return at least one array (use shape (0, ...) when empty)")
    lengths = {k: (v.shape[0] if v.ndim else None) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1 or None in lengths.values():
        raise CacheError(f"unit {unit}: arrays must share their first dimension, got {lengths}")
    for k, v in arrays.items():
        _check_name("array", k)
        if v.dtype.hasobject or v.dtype.kind not in "biuf":
            raise CacheError(f"unit {unit}: array {k!r} has dtype {v.dtype}; only bool/int/float are cached")
    tmp = units_dir / f".tmp-{unit}-{uuid.uuid4().hex[:12]}"
    tmp.mkdir()
    try:
        _write_json(tmp / "owner.json", {"host": socket.gethostname(), "pid": os.getpid()})
        record: dict[str, Any] = {"unit": unit, "n": int(next(iter(lengths.values()))), "arrays": {}}
        for k, v in sorted(arrays.items()):
            p = tmp / f"{k}.npy"
            np.save(p, v, allow_pickle=False)
            record["arrays"][k] = {"file": p.name, "dtype": v.dtype.str, "shape": list(v.shape),
                                   "bytes": p.stat().st_size, "crc32": _crc32_file(p)}
        extra_text = json.dumps(_jsonable(dict(result.extra)), sort_keys=True)
        (tmp / _EXTRA_JSON).write_text(extra_text)
        record["extra"] = {"bytes": len(extra_text.encode()), "crc32": _crc32_file(tmp / _EXTRA_JSON)}
        record["skips"] = result.skips.to_dict()
        _write_json(tmp / _UNIT_JSON, record)  # last: a unit folder without it is partial
        (tmp / "owner.json").unlink()
        final = units_dir / unit
        try:
            os.replace(tmp, final)
        except OSError:
            # Another process wrote this unit meanwhile (units are deterministic: same content); prepare()
            # deletes corrupt units before recomputing them, so an existing folder here is a finished one.
            if not (final / _UNIT_JSON).is_file():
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
    Returns ``(record, None)`` when valid, ``(None, why)`` otherwise.
    """
    if level not in VERIFY_LEVELS:
        raise ConfigError(f"verify={level!r}: expected one of {VERIFY_LEVELS}")
    unit_dir = Path(unit_dir)
    if not unit_dir.is_dir():
        return None, "missing"
    try:
        record = _read_json(unit_dir / _UNIT_JSON)
        arrays = record["arrays"]
        extra = record["extra"]
        int(record["n"])
    except FileNotFoundError:
        return None, "no unit.json (partial unit)"
    except (OSError, ValueError, KeyError, TypeError) as e:
        return None, f"unreadable unit.json ({type(e).__name__}: {e})"
    if level == "exists":
        return record, None
    files = [(unit_dir / a["file"], a) for a in arrays.values()] + [(unit_dir / _EXTRA_JSON, extra)]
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
            if _crc32_file(p) != a["crc32"]:
                return None, f"{p.name}: CRC-32 mismatch (altered)"
            if p.suffix == ".npy":
                why = _check_npy_header(p, a)
                if why:
                    return None, why
    return record, None


def _unit_stamp(unit_dir: Path, record: Mapping[str, Any]) -> dict[str, list[int]]:
    """{file name: [size, mtime_ns]} of a unit's checksummed files (recorded after a checksum pass)."""
    names = [a["file"] for a in record["arrays"].values()] + [_EXTRA_JSON]
    out = {}
    for n in names:
        st = (unit_dir / n).stat()
        out[n] = [int(st.st_size), int(st.st_mtime_ns)]
    return out


def _check_npy_header(p: Path, a: Mapping[str, Any]) -> str | None:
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


def _load_npy(p: Path, a: Mapping[str, Any], mmap: bool) -> np.ndarray:
    """One unit array, checked against its unit.json record (CacheError naming the file otherwise)."""
    try:
        arr = np.load(p, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise CacheError(f"{p}: unreadable cached array ({e}); run prepare_data() to repair the entry") from e
    if arr.dtype.str != a["dtype"] or list(arr.shape) != a["shape"]:
        raise CacheError(f"{p}: holds {arr.dtype.str}{list(arr.shape)}, expected {a['dtype']}{a['shape']}; "
                         f"run prepare_data() to repair the entry")
    return arr


def _compute_and_write(stage: CacheStage, unit: str, units_dir: Path) -> dict[str, Any]:
    t0 = time.perf_counter()
    result = stage.compute(unit)
    if not isinstance(result, UnitResult):
        raise CacheError(f"stage {stage.name}: compute({unit!r}) returned {type(result).__name__}, not UnitResult")
    rec = write_unit(units_dir, unit, result)
    return {"unit": unit, "n": rec["n"], "skips": rec["skips"], "seconds": time.perf_counter() - t0}


def _worker_main(stage: CacheStage, units_dir: str, tasks: Any, results: Any) -> None:
    """Worker process: take unit names until the ``None`` sentinel; report each result or the first error."""
    while True:
        unit = tasks.get()
        if unit is None:
            return
        try:
            results.put(("ok", unit, _compute_and_write(stage, unit, Path(units_dir))))
        except BaseException as e:  # reported to the parent, which re-raises it
            tb = traceback.format_exc()
            try:
                results.put(("error", unit, e, tb))
            except Exception:  # an exception that cannot cross the process boundary
                results.put(("error", unit, CacheError(f"{type(e).__name__}: {e}"), tb))
            return


def _clean_stale_temps(units_dir: Path) -> int:
    """Remove temporary unit folders left by dead processes of this host; returns how many."""
    if not units_dir.is_dir():
        return 0
    host = socket.gethostname()
    removed = 0
    for p in units_dir.glob(".tmp-*"):
        try:
            owner = _read_json(p / "owner.json")
        except (OSError, ValueError):
            owner = None
        if owner is not None and owner.get("host") == host and _pid_alive(int(owner.get("pid", -1))):
            continue  # a live writer (another shard on this host)
        if owner is not None and owner.get("host") != host:
            continue  # another machine's writer: not ours to judge
        shutil.rmtree(p, ignore_errors=True)
        removed += 1
    return removed


def _pid_alive(pid: int) -> bool:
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


# ----------------------------------------------------------------------------------------------------------
# prepare: compute what is missing, verify, complete
# ----------------------------------------------------------------------------------------------------------


@dataclass
class PrepareReport:
    """What :func:`prepare` did. ``complete`` is False only for a shard that finished before the others."""

    stage: str
    key: str
    path: Path
    complete: bool
    units_total: int
    units_computed: int
    units_reused: int
    units_rebuilt: int
    units_missing: int
    n_records: int
    skips: SkipCounter
    seconds: float
    shard: tuple[int, int] | None = None

    @property
    def hit(self) -> bool:
        """True when nothing had to be computed."""
        return self.units_computed == 0

    def summary(self) -> str:
        state = "complete" if self.complete else f"INCOMPLETE ({self.units_missing} units left for other shards)"
        shard = f", shard {self.shard[0]}/{self.shard[1]}" if self.shard else ""
        return (f"{self.stage}/{self.key}: {state}{shard}; units {self.units_total} "
                f"(computed {self.units_computed}, reused {self.units_reused}, rebuilt {self.units_rebuilt}); "
                f"records {self.n_records}; {self.skips.summary()}; {self.seconds:.1f} s")

    def to_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "key": self.key, "path": str(self.path), "complete": self.complete,
                "units_total": self.units_total, "units_computed": self.units_computed,
                "units_reused": self.units_reused, "units_rebuilt": self.units_rebuilt,
                "units_missing": self.units_missing, "n_records": self.n_records, "skips": self.skips.to_dict(),
                "seconds": self.seconds, "shard": list(self.shard) if self.shard else None}


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="unit", disable=not enabled or total == 0, file=sys.stderr,
                dynamic_ncols=True, leave=False)


def _run_units(stage: CacheStage, todo: list[str], units_dir: Path, workers: int, start_method: str,
               progress: bool) -> list[dict[str, Any]]:
    done: list[dict[str, Any]] = []
    n_records = 0
    bar = _progress(len(todo), f"{stage.name}", progress)
    try:
        if workers <= 1 or len(todo) <= 1:
            for unit in todo:
                s = _compute_and_write(stage, unit, units_dir)
                done.append(s)
                n_records += s["n"]
                bar.update(1)
                bar.set_postfix(records=n_records)
            return done
        ctx = multiprocessing.get_context(start_method)
        tasks, results = ctx.Queue(), ctx.Queue()
        nproc = min(workers, len(todo))
        for unit in todo:
            tasks.put(unit)
        for _ in range(nproc):
            tasks.put(None)
        procs = [ctx.Process(target=_worker_main, args=(stage, str(units_dir), tasks, results), daemon=True)
                 for _ in range(nproc)]
        for p in procs:
            p.start()
        pending = set(todo)
        try:
            while pending:
                try:
                    msg = results.get(timeout=0.5)
                except queue_mod.Empty:
                    dead = [p for p in procs if p.exitcode not in (None, 0)]
                    if dead or all(p.exitcode is not None for p in procs):
                        try:  # a last message may still be in flight
                            msg = results.get(timeout=2.0)
                        except queue_mod.Empty:
                            codes = [p.exitcode for p in procs]
                            raise CacheError(
                                f"stage {stage.name}: a worker process exited early (exit codes {codes}) with "
                                f"{len(pending)} units left; see its traceback above. Causes: killed / out of "
                                f"memory, or a script that calls prepare(workers > 1) without an "
                                f"`if __name__ == '__main__':` guard (start method 'spawn'). Rerun to resume."
                            ) from None
                    else:
                        continue
                if msg[0] == "error":
                    _, unit, exc, tb = msg
                    sys.stderr.write(f"stage {stage.name}: unit {unit} failed in a worker:\n{tb}")
                    raise exc
                _, unit, s = msg
                pending.discard(unit)
                done.append(s)
                n_records += s["n"]
                bar.update(1)
                bar.set_postfix(records=n_records)
        finally:
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=10)
            tasks.cancel_join_thread()  # unconsumed unit names (after an error) must not block our exit
            tasks.close()
            results.close()
        return done
    finally:
        bar.close()


def prepare(stage: CacheStage, cache_root: str | Path, *, workers: int = 1, shard: str | tuple[int, int] | None = None,
            verify: str = "checksum", progress: bool = True, start_method: str = "spawn",
            compute: bool = True) -> PrepareReport:
    """Make the stage's cache entry complete (or this shard's part of it); the ``prepare_data`` half.

    Parameters
    ----------
    stage: the :class:`CacheStage` to run.
    cache_root: cache folder; the entry is ``<cache_root>/<stage.name>/<key>/``.
    workers: worker processes (1 = compute in this process). Does not enter the key.
    shard: ``"i/n"``: compute only units ``u`` with ``u % n == i`` (``None`` = all).
    verify: how existing units are checked before being trusted (:func:`verify_unit` levels; ``checksum``
        re-reads only files changed since the last checksum pass, recorded in ``verified.json``; ``full``
        re-reads everything).
    progress: show a tqdm progress bar on stderr.
    start_method: ``multiprocessing`` start method for ``workers > 1`` ("spawn" is safe with threaded
        libraries; "fork" starts faster on Linux).
    compute: False = only verify and (if every unit exists) write ``COMPLETE`` (the assembly step of a
        sharded array job).

    A second call on a complete, valid entry computes nothing (``report.hit``). Corrupt or partial units are
    recomputed with a :class:`CacheWarning`.
    """
    t0 = time.perf_counter()
    if int(workers) < 1:
        raise ConfigError(f"workers={workers}: must be >= 1")
    if verify not in VERIFY_LEVELS:
        raise ConfigError(f"verify={verify!r}: expected one of {VERIFY_LEVELS}")
    shard_t = parse_shard(shard)
    eid = resolve_entry(stage, cache_root)
    units_dir = eid.path / "units"
    units_dir.mkdir(parents=True, exist_ok=True)
    complete_marker = eid.path / _COMPLETE
    was_complete = complete_marker.is_file()
    meta_path = eid.path / _META
    if not meta_path.is_file():
        _write_json(meta_path, {**eid.meta, "status": "incomplete"})
    _clean_stale_temps(units_dir)

    stamps: dict[str, Any] = {}
    if verify == "checksum" and (eid.path / _STAMPS).is_file():
        try:
            stamps = dict(_read_json(eid.path / _STAMPS))
        except (OSError, ValueError, TypeError):
            stamps = {}
    records: dict[str, dict[str, Any]] = {}
    corrupt: list[tuple[str, str]] = []
    for unit in eid.units:
        rec, why = verify_unit(units_dir / unit, verify, stamps.get(unit))
        if rec is not None:
            records[unit] = rec
        elif why != "missing":
            corrupt.append((unit, why))
    if corrupt:
        if was_complete:
            complete_marker.unlink(missing_ok=True)
        shown = "; ".join(f"{u}: {w}" for u, w in corrupt[:5]) + (" ..." if len(corrupt) > 5 else "")
        warnings.warn(f"cache entry {eid.path}: {len(corrupt)} corrupt or partial unit(s), recomputing them ({shown})",
                      CacheWarning, stacklevel=2)
        for unit, _ in corrupt:
            shutil.rmtree(units_dir / unit, ignore_errors=True)
    elif was_complete and len(records) != len(eid.units):
        complete_marker.unlink(missing_ok=True)
        warnings.warn(f"cache entry {eid.path}: marked complete but {len(eid.units) - len(records)} unit(s) are "
                      f"missing; recomputing them", CacheWarning, stacklevel=2)

    reused = len(records)
    mine = [u for i, u in enumerate(eid.units) if shard_t is None or i % shard_t[1] == shard_t[0]]
    todo = [u for u in mine if u not in records] if compute else []
    computed = _run_units(stage, todo, units_dir, int(workers), start_method, progress) if todo else []
    for s in computed:
        records[s["unit"]] = {"n": s["n"], "skips": s["skips"]}
    computed_names = {s["unit"] for s in computed}

    missing = [u for u in eid.units if u not in records]
    if missing:  # units of other shards: they may have finished meanwhile
        for unit in missing:
            rec, _ = verify_unit(units_dir / unit, verify)
            if rec is not None:
                records[unit] = rec
        missing = [u for u in eid.units if u not in records]
    skips = SkipCounter()
    for unit in eid.units:
        if unit in records:
            skips.merge(SkipCounter.from_dict(records[unit]["skips"]))
    n_records = int(sum(int(rec["n"]) for rec in records.values()))
    complete = not missing
    if complete and verify in ("checksum", "full"):
        # Remember what was just verified (or written): the next checksum pass re-reads only changed files.
        new_stamps = {u: _unit_stamp(units_dir / u, records[u]) if "arrays" in records[u]
                      else _unit_stamp(units_dir / u, _read_json(units_dir / u / _UNIT_JSON)) for u in eid.units}
        if new_stamps != stamps:
            _write_json(eid.path / _STAMPS, new_stamps)
    if complete and (not complete_marker.is_file() or computed or corrupt):
        counts = {u: int(records[u]["n"]) for u in eid.units}
        _write_json(meta_path, {**eid.meta, "status": "complete", "n_records": n_records, "unit_counts": counts,
                                "skips": skips.to_dict()})
        _write_json(complete_marker, {"key": eid.key, "units": len(eid.units), "n_records": n_records,
                                      "meta_crc32": _crc32_file(meta_path)})
    return PrepareReport(stage=eid.stage, key=eid.key, path=eid.path, complete=complete,
                         units_total=len(eid.units), units_computed=len(computed), units_reused=reused,
                         units_rebuilt=sum(1 for u, _ in corrupt if u in computed_names),
                         units_missing=len(missing), n_records=n_records, skips=skips,
                         seconds=time.perf_counter() - t0, shard=shard_t)


# ----------------------------------------------------------------------------------------------------------
# Loading: memory-mapped, concatenated lazily over units
# ----------------------------------------------------------------------------------------------------------


class ChunkedArray:
    """Read-only concatenation (along axis 0) of same-shaped arrays, typically memory maps of unit files.

    ``len``, ``shape``, ``dtype`` as for the concatenated array; ``a[i]`` (a row view), ``a[slice]`` /
    ``a[int_array]`` / :meth:`take` (a gathered in-memory copy, in the requested order); :meth:`to_numpy`
    (full copy). Nothing is read from disk until rows are requested.
    """

    def __init__(self, chunks: Sequence[np.ndarray], name: str = "array"):
        if not chunks:
            raise CacheError(f"{name}: no chunks")
        if any(c.ndim == 0 for c in chunks):
            raise CacheError(f"{name}: a unit holds a 0-d array; cached arrays need a record dimension")
        # Empty units may not know their trailing shape (a unit whose every object was skipped): only
        # non-empty chunks must agree.
        full = [c for c in chunks if len(c)] or [chunks[0]]
        trail = {(c.shape[1:], c.dtype.str) for c in full}
        if len(trail) != 1:
            raise CacheError(f"{name}: units disagree on trailing shape/dtype: {sorted(trail)}")
        self.name = name
        self.chunks = full
        self.offsets = np.concatenate([[0], np.cumsum([len(c) for c in self.chunks])]).astype(np.int64)
        self.dtype = self.chunks[0].dtype
        self.shape = (int(self.offsets[-1]),) + tuple(self.chunks[0].shape[1:])

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __getitem__(self, idx: Any) -> np.ndarray:
        if isinstance(idx, (int, np.integer)):
            i = int(idx)
            if i < 0:
                i += len(self)
            if not 0 <= i < len(self):
                raise IndexError(f"{self.name}: index {idx} out of range for {len(self)} rows")
            c = int(np.searchsorted(self.offsets, i, side="right") - 1)
            return self.chunks[c][i - self.offsets[c]]
        if isinstance(idx, slice):
            return self.take(np.arange(len(self))[idx])
        return self.take(np.asarray(idx))

    def take(self, indices: np.ndarray) -> np.ndarray:
        """Rows ``indices`` (int array, any order, negatives allowed) -> ``(len(indices), *shape[1:])`` copy."""
        idx = np.asarray(indices)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        idx = idx.astype(np.int64, copy=False).reshape(-1)
        n = len(self)
        idx = np.where(idx < 0, idx + n, idx)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"{self.name}: indices out of range for {n} rows")
        out = np.empty((idx.size,) + self.shape[1:], dtype=self.dtype)
        if idx.size == 0:
            return out
        cid = np.searchsorted(self.offsets, idx, side="right") - 1
        order = np.argsort(cid, kind="stable")
        cs = cid[order]
        bounds = np.flatnonzero(np.diff(cs)) + 1
        for grp in np.split(order, bounds):
            c = int(cid[grp[0]])
            local = idx[grp] - self.offsets[c]
            out[grp] = self.chunks[c][local]
        return out

    def to_numpy(self) -> np.ndarray:
        """The whole array in memory."""
        if len(self.chunks) == 1:
            return np.array(self.chunks[0])
        return np.concatenate(self.chunks, axis=0)


class CacheEntry:
    """A complete cache entry opened for reading (the ``setup`` half). See :func:`open_entry`."""

    def __init__(self, path: Path, meta: Mapping[str, Any], records: Mapping[str, Mapping[str, Any]],
                 mmap: bool = True):
        self.path = Path(path)
        self.meta = dict(meta)
        self.key = str(meta["key"])
        self.units: tuple[str, ...] = tuple(meta["units"])
        self._records = dict(records)
        self._mmap = mmap
        self._arrays: dict[str, ChunkedArray] = {}
        self.unit_counts = np.array([int(self._records[u]["n"]) for u in self.units], dtype=np.int64)
        #: row offset of each unit in the concatenated arrays (len(units) + 1)
        self.unit_offsets = np.concatenate([[0], np.cumsum(self.unit_counts)]).astype(np.int64)
        self.skips = SkipCounter()
        for u in self.units:
            self.skips.merge(SkipCounter.from_dict(self._records[u].get("skips", {})))

    def __len__(self) -> int:
        return int(self.unit_offsets[-1])

    @property
    def array_names(self) -> list[str]:
        return sorted(self._records[self.units[0]]["arrays"]) if self.units else []

    def _chunks(self, name: str, mmap: bool) -> list[np.ndarray]:
        if name not in self.array_names:
            raise CacheError(f"{self.path}: no array {name!r}; available: {self.array_names}")
        out = []
        for u in self.units:
            a = self._records[u]["arrays"][name]
            out.append(_load_npy(self.path / "units" / u / a["file"], a, mmap))
        return out

    def array(self, name: str) -> ChunkedArray:
        """The named array over all units (memory-mapped unless opened with ``mmap=False``)."""
        if name not in self._arrays:
            self._arrays[name] = ChunkedArray(self._chunks(name, self._mmap), name)
        return self._arrays[name]

    def small(self, name: str) -> np.ndarray:
        """The named array fully in memory (for labels, angles and other small per-record metadata)."""
        if name in self._arrays:
            return self._arrays[name].to_numpy()
        chunks = self._chunks(name, mmap=False)
        return np.concatenate(chunks, axis=0) if len(chunks) > 1 else chunks[0]

    def unit_of_row(self) -> np.ndarray:
        """Unit index of every row, (len(self),) int64."""
        return np.repeat(np.arange(len(self.units), dtype=np.int64), self.unit_counts)

    def extras(self) -> list[dict[str, Any]]:
        """The per-unit JSON payloads, in unit order."""
        return [_read_json(self.path / "units" / u / _EXTRA_JSON) for u in self.units]


def open_entry(path: str | Path, *, verify: str = "size", mmap: bool = True) -> CacheEntry:
    """Open a complete entry folder for reading; never computes.

    Raises :class:`CacheError` (naming the folder and saying to run ``prepare_data`` / ``thor2-prepare``)
    when the entry is missing, incomplete or fails verification at the ``verify`` level.
    """
    path = Path(path)
    hint = "run prepare_data() (or thor2-prepare) to compute or repair it"
    if not (path / _COMPLETE).is_file():
        raise CacheError(f"cache entry {path} is missing or incomplete (no COMPLETE marker); {hint}")
    try:
        meta = _read_json(path / _META)
        units = list(meta["units"])
    except (OSError, ValueError, KeyError) as e:
        raise CacheError(f"cache entry {path}: unreadable meta.json ({e}); {hint}") from e
    if meta.get("format") != CACHE_FORMAT or meta.get("format_version") != CACHE_FORMAT_VERSION:
        raise CacheError(f"cache entry {path}: format {meta.get('format')} v{meta.get('format_version')}, "
                         f"expected {CACHE_FORMAT} v{CACHE_FORMAT_VERSION}; {hint}")
    records = {}
    for u in units:
        rec, why = verify_unit(path / "units" / u, verify)
        if rec is None:
            raise CacheError(f"cache entry {path}: unit {u} is {why}; {hint}")
        records[u] = rec
    return CacheEntry(path, meta, records, mmap=mmap)


def load(stage: CacheStage, cache_root: str | Path, *, verify: str = "size", mmap: bool = True) -> CacheEntry:
    """Open the stage's complete entry under ``cache_root`` (see :func:`open_entry`)."""
    return open_entry(resolve_entry(stage, cache_root).path, verify=verify, mmap=mmap)


def list_entries(cache_root: str | Path, stage: str | None = None) -> list[dict[str, Any]]:
    """Summaries (stage, key, complete, n_records) of the entries under ``cache_root``."""
    root = Path(cache_root)
    out = []
    stages: Iterable[Path] = [root / stage] if stage else sorted(p for p in root.iterdir() if p.is_dir()) \
        if root.is_dir() else []
    for sdir in stages:
        if not sdir.is_dir():
            continue
        for e in sorted(p for p in sdir.iterdir() if p.is_dir()):
            try:
                meta = _read_json(e / _META)
            except (OSError, ValueError):
                continue
            out.append({"stage": sdir.name, "key": e.name, "complete": (e / _COMPLETE).is_file(),
                        "n_records": meta.get("n_records")})
    return out
