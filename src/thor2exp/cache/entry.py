"""Loading: complete entries opened read-only, arrays memory-mapped and concatenated lazily over units."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..errors import CacheError, SkipCounter
from .core import CACHE_FORMAT, CACHE_FORMAT_VERSION, COMPLETE, EXTRA_JSON, META, CacheStage, changed_inputs, \
    read_json, resolve_entry
from .units import is_stale, load_npy, verify_unit

__all__ = ["ChunkedArray", "CacheEntry", "open_entry", "load"]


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
            out.append(load_npy(self.path / "units" / u / a["file"], a, mmap))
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
        return [read_json(self.path / "units" / u / EXTRA_JSON) for u in self.units]


def open_entry(path: str | Path, *, verify: str = "size", mmap: bool = True) -> CacheEntry:
    """Open a complete entry folder for reading; never computes.

    Raises :class:`CacheError` (naming the folder and saying to run ``prepare_data`` / ``thor2-prepare``)
    when the entry is missing, incomplete or fails verification at the ``verify`` level.
    """
    path = Path(path)
    hint = "run prepare_data() (or thor2-prepare) to compute or repair it"
    if not (path / COMPLETE).is_file():
        raise CacheError(f"cache entry {path} is missing or incomplete (no COMPLETE marker); {hint}")
    try:
        meta = read_json(path / META)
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
    """Open the stage's complete entry under ``cache_root`` (see :func:`open_entry`), after checking that no
    unit's input files changed since it was computed (:class:`CacheError` naming the unit and the files
    otherwise: run ``prepare`` to recompute exactly those units)."""
    eid = resolve_entry(stage, cache_root)
    entry = open_entry(eid.path, verify=verify, mmap=mmap)
    stale = [(u, changed_inputs(entry._records[u].get("inputs"), eid.inputs[u])) for u in eid.units
             if is_stale(entry._records[u], eid.inputs[u])]
    if stale:
        shown = "; ".join(f"{u}: {w}" for u, w in stale[:3]) + (" ..." if len(stale) > 3 else "")
        raise CacheError(f"cache entry {eid.path}: {len(stale)} unit(s) were computed from inputs that have changed "
                         f"since ({shown}); run prepare_data() (or thor2-prepare) to recompute them")
    return entry
