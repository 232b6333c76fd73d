"""Content-keyed, resumable, shardable on-disk cache of per-unit arrays: a domain-free engine.

``prepare`` computes, ``open_entry`` / ``load`` only load (the LightningDataModule split: ``prepare_data`` /
``setup``). A *stage* (anything with the :class:`CacheStage` shape) names its work units and computes one unit
at a time; this package owns keys, input fingerprints, files, verification, parallelism, sharding, loading,
listing and garbage collection. It imports nothing from ``thor2exp.data``, ``geometry`` or ``descriptors``
(the descriptor stages in :mod:`thor2exp.data.stages` are its clients; a model library can be one too). No
pickle is ever written or read: arrays are ``.npy`` files (``np.load(allow_pickle=False)``, memory-mapped)
and metadata is JSON.

Modules: :mod:`~thor2exp.cache.core` (stage protocol, keys, input fingerprints), :mod:`~thor2exp.cache.units`
(atomic unit writes, verification), :mod:`~thor2exp.cache.run` (``prepare`` with a worker pool),
:mod:`~thor2exp.cache.entry` (memory-mapped loading), :mod:`~thor2exp.cache.manage` (list, gc),
:mod:`~thor2exp.cache.app` (``thor2-cache``).

Entry layout (``docs/cache.md``)::

    <cache_root>/<stage>/<key>/meta.json            key inputs + unit list; counts and skip report when complete
    <cache_root>/<stage>/<key>/units/<unit>/<a>.npy one file per array; all arrays of a unit share dim 0
    <cache_root>/<stage>/<key>/units/<unit>/extra.json  small JSON payload of the unit (e.g. excluded objects)
    <cache_root>/<stage>/<key>/units/<unit>/unit.json   sizes + CRC-32 of every file above, skips, the unit's
                                                        input fingerprint (last)
    <cache_root>/<stage>/<key>/COMPLETE             written last, when every unit exists and verified

Key = ``stable_hash`` of (cache format version, stage name, stage version, the stage's resolved config, the
upstream key, the unit list). Input manifests are per unit (``KeyInputs.shared_inputs`` /
``KeyInputs.unit_inputs``) and recorded in each ``unit.json``: a changed input file recomputes only the units
that read it. Batch size, worker counts and paths are not stage inputs, so they cannot enter the key.
"""

from .core import (CACHE_FORMAT, CACHE_FORMAT_VERSION, VERIFY_LEVELS, CacheStage, CacheWarning, EntryId, KeyInputs,
                   UnitInputs, UnitResult, parse_shard, resolve_entry)
from .entry import CacheEntry, ChunkedArray, load, open_entry
from .manage import EntryInfo, GcReport, gc, list_entries, referenced_entries
from .run import PrepareReport, prepare
from .units import verify_unit, write_unit

__all__ = [
    "CACHE_FORMAT", "CACHE_FORMAT_VERSION", "VERIFY_LEVELS", "CacheStage", "CacheWarning", "EntryId", "KeyInputs",
    "UnitInputs", "UnitResult", "parse_shard", "resolve_entry", "CacheEntry", "ChunkedArray", "load", "open_entry",
    "EntryInfo", "GcReport", "gc", "list_entries", "referenced_entries", "PrepareReport", "prepare", "verify_unit",
    "write_unit",
]
