"""Listing and garbage-collecting cache entries (``thor2-cache list`` / ``thor2-cache gc``).

An *entry* is any folder ``<cache_root>/<stage>/<key>/`` (the engine's entries, and artefacts laid out the same
way such as ``<cache_root>/colornet/<key>/``).

An entry is *referenced* when a run record names it: any JSON object ``{"stage": <stage>, "key": <key>, ...}``
found in a ``run_info.json`` or ``*_summary.json`` anywhere under the run folders (``runs``; default the
outputs folder), at any depth of the JSON. ``thor2-prepare`` writes such records for every entry it prepared
(the descriptor entry and the colour network), so every entry that one of your kept runs was made from is
kept; deleting a run folder releases its entries. ``keep`` adds ``stage/key`` (or bare ``key``) names.

:func:`gc` deletes only entries that are unreferenced, have no live writer (a temporary unit folder of a
running process) and were not modified within ``min_age_s``; it is a dry run unless ``dry_run=False``.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

from .core import CACHE_FORMAT, COMPLETE, META, read_json
from .units import live_writers

__all__ = ["EntryInfo", "GcReport", "list_entries", "referenced_entries", "gc", "format_bytes"]

RUN_RECORDS = ("run_info.json",)
RUN_RECORD_SUFFIX = "_summary.json"


@dataclass(frozen=True)
class EntryInfo:
    """One entry folder: where, how big, how old, whether complete and referenced (and by which records)."""

    stage: str
    key: str
    path: Path
    bytes: int
    files: int
    modified: float  # newest mtime in the entry (seconds since the epoch)
    complete: bool
    engine: bool  # written by this cache engine (meta.json format), else another artefact of the same layout
    n_records: int | None
    referenced_by: tuple[str, ...] = ()
    in_use: bool = False  # a live process is writing a unit of it

    @property
    def referenced(self) -> bool:
        return bool(self.referenced_by)

    def age_s(self, now: float | None = None) -> float:
        return max(0.0, (time.time() if now is None else now) - self.modified)

    def to_dict(self, now: float | None = None) -> dict[str, Any]:
        return {"stage": self.stage, "key": self.key, "path": str(self.path), "bytes": self.bytes,
                "files": self.files, "modified": self.modified, "age_s": round(self.age_s(now), 1),
                "complete": self.complete, "engine": self.engine, "n_records": self.n_records,
                "referenced": self.referenced, "referenced_by": list(self.referenced_by), "in_use": self.in_use}


def _walk_size(path: Path) -> tuple[int, int, float]:
    total = files = 0
    newest = path.stat().st_mtime
    for dirpath, _, names in os.walk(path):
        for n in names:
            try:
                st = os.stat(os.path.join(dirpath, n))
            except OSError:
                continue
            total += st.st_size
            files += 1
            newest = max(newest, st.st_mtime)
    return total, files, newest


def _iter_entry_dirs(cache_root: Path) -> Iterator[tuple[str, str, Path]]:
    if not cache_root.is_dir():
        return
    for sdir in sorted(p for p in cache_root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        for e in sorted(p for p in sdir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            yield sdir.name, e.name, e


def _records_in(obj: Any) -> Iterator[tuple[str, str]]:
    if isinstance(obj, dict):
        if isinstance(obj.get("stage"), str) and isinstance(obj.get("key"), str):
            yield obj["stage"], obj["key"]
        for v in obj.values():
            yield from _records_in(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _records_in(v)


def referenced_entries(runs: Iterable[str | Path], exclude: Iterable[str | Path] = ()) -> dict[tuple[str, str], list[str]]:
    """(stage, key) -> the run records (paths) that name it, from every ``run_info.json`` / ``*_summary.json``
    under the ``runs`` folders (``exclude``: folders not to descend into, e.g. the cache itself)."""
    skip = {os.path.realpath(p) for p in exclude}
    out: dict[tuple[str, str], list[str]] = {}
    for root in runs:
        root = Path(root)
        if not root.is_dir():
            continue
        for dirpath, dirnames, names in os.walk(root):
            dirnames[:] = sorted(d for d in dirnames if os.path.realpath(os.path.join(dirpath, d)) not in skip)
            for n in sorted(names):
                if n in RUN_RECORDS or n.endswith(RUN_RECORD_SUFFIX):
                    p = os.path.join(dirpath, n)
                    try:
                        with open(p) as f:
                            doc = json.load(f)
                    except (OSError, ValueError):
                        continue
                    for sk in set(_records_in(doc)):
                        out.setdefault(sk, []).append(p)
    return out


def list_entries(cache_root: str | Path, stage: str | None = None, runs: Iterable[str | Path] | None = None,
                 keep: Sequence[str] = ()) -> list[EntryInfo]:
    """Every entry under ``cache_root`` (of ``stage`` only, if given), sorted by stage and key, with its size,
    age, completeness and the run records that reference it (``runs``: folders to search; None = none)."""
    root = Path(cache_root)
    refs = referenced_entries(runs or (), exclude=[root])
    kept = set(keep)
    out = []
    for sname, key, path in _iter_entry_dirs(root):
        if stage is not None and sname != stage:
            continue
        try:
            meta = read_json(path / META)
        except (OSError, ValueError):
            meta = {}
        engine = isinstance(meta, dict) and meta.get("format") == CACHE_FORMAT
        size, files, newest = _walk_size(path)
        by = list(refs.get((sname, key), []))
        if f"{sname}/{key}" in kept or key in kept:
            by.append("--keep")
        complete = (path / COMPLETE).is_file() if engine else bool(meta)
        n = meta.get("n_records") if isinstance(meta, dict) else None
        out.append(EntryInfo(stage=sname, key=key, path=path, bytes=size, files=files, modified=newest,
                             complete=complete, engine=engine, n_records=n if isinstance(n, int) else None,
                             referenced_by=tuple(by), in_use=bool(live_writers(path / "units"))))
    return out


@dataclass
class GcReport:
    """What :func:`gc` deleted (or, in a dry run, would delete) and what it kept, with the bytes."""

    dry_run: bool
    deleted: list[EntryInfo] = field(default_factory=list)
    kept: list[EntryInfo] = field(default_factory=list)
    reasons: dict[str, str] = field(default_factory=dict)  # path -> why kept

    @property
    def bytes_freed(self) -> int:
        return sum(e.bytes for e in self.deleted)

    def to_dict(self) -> dict[str, Any]:
        return {"dry_run": self.dry_run, "bytes_freed": self.bytes_freed,
                "deleted": [e.to_dict() for e in self.deleted],
                "kept": [{**e.to_dict(), "why": self.reasons.get(str(e.path), "")} for e in self.kept]}


def gc(cache_root: str | Path, runs: Iterable[str | Path], *, dry_run: bool = True, min_age_s: float = 3600.0,
       keep: Sequence[str] = ()) -> GcReport:
    """Delete the unreferenced entries under ``cache_root`` (see the module docstring for "referenced").

    Never deleted: referenced entries, entries with a live writer, entries modified less than ``min_age_s``
    seconds ago (a job that is still filling one). ``dry_run`` (default) deletes nothing and reports what
    would go.
    """
    rep = GcReport(dry_run=bool(dry_run))
    now = time.time()
    for e in list_entries(cache_root, runs=runs, keep=keep):
        why = ""
        if e.referenced:
            why = "referenced by " + ", ".join(e.referenced_by[:2]) + (" ..." if len(e.referenced_by) > 2 else "")
        elif e.in_use:
            why = "a live process is writing it"
        elif e.age_s(now) < min_age_s:
            why = f"modified {e.age_s(now):.0f} s ago (< min age {min_age_s:.0f} s)"
        if why:
            rep.kept.append(e)
            rep.reasons[str(e.path)] = why
            continue
        if not dry_run:
            _delete(e.path)
        rep.deleted.append(e)
    if not dry_run:
        root = Path(cache_root)
        for leftover in (root.glob("*/.gc-*") if root.is_dir() else ()):  # an earlier gc that was interrupted
            if leftover.is_symlink():
                target = leftover.parent / os.readlink(leftover)
                leftover.unlink()
                shutil.rmtree(target, ignore_errors=True)
            else:
                shutil.rmtree(leftover, ignore_errors=True)
    return rep


def _delete(path: Path) -> None:
    """Rename the entry out of sight first (atomic: no reader ever sees half an entry), then remove it. An entry
    that is a link to a version folder (a colour network, :meth:`thor2exp.color.ColorNetwork.save`) loses its link
    first, then the folder."""
    target = path.parent / os.readlink(path) if path.is_symlink() else None
    trash = path.parent / f".gc-{path.name}-{uuid.uuid4().hex[:8]}"
    os.replace(path, trash)
    if target is not None:
        trash.unlink()
        shutil.rmtree(target, ignore_errors=True)
        return
    shutil.rmtree(trash)


def format_bytes(n: int) -> str:
    v = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if v < 1024 or unit == "GiB":
            return f"{v:.0f} {unit}" if unit == "B" else f"{v:.1f} {unit}"
        v /= 1024
    return f"{v:.1f} TiB"  # pragma: no cover


def format_age(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 172800:
        return f"{seconds / 3600:.0f} h"
    return f"{seconds / 86400:.0f} d"
