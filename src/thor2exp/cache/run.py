"""prepare: compute what is missing (in this process or a pool of worker processes), verify, complete.

A unit is written into a temporary folder and ``os.replace``-d into place, so a unit folder is either absent
or whole. An interrupted run leaves whole units plus stale temporary folders (removed on the next run); the
next ``prepare`` computes only the missing units. A unit whose files do not match ``unit.json`` (truncated,
altered, missing) is deleted and recomputed with a :class:`CacheWarning`; a unit whose recorded input
fingerprint differs from the stage's current one (an input file it reads changed) is deleted and recomputed
(``PrepareReport.units_stale``, with the changed files in ``PrepareReport.stale``).

Parallelism: ``workers > 1`` starts that many worker processes (``multiprocessing``, start method ``spawn``
by default) which take unit names from a queue, compute and write the unit themselves and report a small
summary; the results do not depend on the worker count because units are independent and loaded in unit
order. Sharding: shard ``i`` of ``n`` computes the units whose position ``u`` in the unit list has
``u % n == i``; whichever process finds every unit present writes ``COMPLETE``.
"""

from __future__ import annotations

import multiprocessing
import queue as queue_mod
import shutil
import sys
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import CacheError, ConfigError, SkipCounter, Thor2Error
from . import core
from .core import (COMPLETE, META, STAMPS, UNIT_JSON, VERIFY_LEVELS, CacheStage, CacheWarning, UnitInputs,
                   UnitResult, changed_inputs, parse_shard, read_json, resolve_entry, write_json)
from .units import clean_stale_temps, is_stale, unit_stamp, verify_unit, write_unit

__all__ = ["PrepareReport", "prepare"]


class WorkerTraceback(Exception):
    """The traceback of an error raised in a worker process, chained to it as its cause (shown in the log)."""


def _compute_and_write(stage: CacheStage, unit: str, units_dir: Path, inputs: UnitInputs | None) -> dict[str, Any]:
    t0 = time.perf_counter()
    result = stage.compute(unit)
    if not isinstance(result, UnitResult):
        raise CacheError(f"stage {stage.name}: compute({unit!r}) returned {type(result).__name__}, not UnitResult")
    rec = write_unit(units_dir, unit, result, inputs)
    return {"unit": unit, "n": rec["n"], "skips": rec["skips"], "seconds": time.perf_counter() - t0}


def _worker_main(stage: CacheStage, units_dir: str, tasks: Any, results: Any) -> None:
    """Worker process: take unit names until the ``None`` sentinel; report each result or the first error."""
    while True:
        task = tasks.get()
        if task is None:
            return
        unit, inputs = task
        try:
            results.put(("ok", unit, _compute_and_write(stage, unit, Path(units_dir), inputs)))
        except BaseException as e:  # reported to the parent, which re-raises it
            tb = traceback.format_exc()
            try:
                results.put(("error", unit, e, tb))
            except Exception:  # an exception that cannot cross the process boundary
                results.put(("error", unit, CacheError(f"{type(e).__name__}: {e}"), tb))
            return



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
    #: units recomputed because an input file they read changed, and what changed (unit -> description)
    units_stale: int = 0
    stale: dict[str, str] = field(default_factory=dict)

    @property
    def hit(self) -> bool:
        """True when nothing had to be computed."""
        return self.units_computed == 0

    def summary(self) -> str:
        state = "complete" if self.complete else f"INCOMPLETE ({self.units_missing} units left for other shards)"
        shard = f", shard {self.shard[0]}/{self.shard[1]}" if self.shard else ""
        return (f"{self.stage}/{self.key}: {state}{shard}; units {self.units_total} "
                f"(computed {self.units_computed}, reused {self.units_reused}, rebuilt {self.units_rebuilt}, "
                f"inputs changed {self.units_stale}); "
                f"records {self.n_records}; {self.skips.summary()}; {self.seconds:.1f} s")

    def to_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "key": self.key, "path": str(self.path), "complete": self.complete,
                "units_total": self.units_total, "units_computed": self.units_computed,
                "units_reused": self.units_reused, "units_rebuilt": self.units_rebuilt,
                "units_missing": self.units_missing, "n_records": self.n_records, "skips": self.skips.to_dict(),
                "seconds": self.seconds, "shard": list(self.shard) if self.shard else None,
                "units_stale": self.units_stale, "stale": dict(self.stale)}


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="unit", disable=not enabled or total == 0, file=sys.stderr,
                dynamic_ncols=True, leave=False)


def _run_units(stage: CacheStage, todo: list[str], units_dir: Path, workers: int, start_method: str,
               progress: bool, inputs: dict[str, UnitInputs]) -> list[dict[str, Any]]:
    done: list[dict[str, Any]] = []
    n_records = 0
    bar = _progress(len(todo), f"{stage.name}", progress)
    try:
        if workers <= 1 or len(todo) <= 1:
            for unit in todo:
                s = _compute_and_write(stage, unit, units_dir, inputs.get(unit))
                done.append(s)
                n_records += s["n"]
                bar.update(1)
                bar.set_postfix(records=n_records)
            return done
        ctx = multiprocessing.get_context(start_method)
        tasks, results = ctx.Queue(), ctx.Queue()
        nproc = min(workers, len(todo))
        for unit in todo:
            tasks.put((unit, inputs.get(unit)))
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
                    if isinstance(exc, Thor2Error):  # a typed error is one line; its worker traceback goes along
                        exc.__cause__ = WorkerTraceback(f"unit {unit} failed in a worker:\n{tb}")  # (to the log)
                    else:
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
            if not any(p.is_alive() for p in procs):
                clean_stale_temps(units_dir)  # the temporary folders of workers stopped mid-unit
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
    complete_marker = eid.path / COMPLETE
    was_complete = complete_marker.is_file()
    meta_path = eid.path / META
    if not meta_path.is_file():
        write_json(meta_path, {**eid.meta, "status": "incomplete"})
    clean_stale_temps(units_dir)

    stamps: dict[str, Any] = {}
    if verify == "checksum" and (eid.path / STAMPS).is_file():
        try:
            stamps = dict(read_json(eid.path / STAMPS))
        except (OSError, ValueError, TypeError):
            stamps = {}
    records: dict[str, dict[str, Any]] = {}
    corrupt: list[tuple[str, str]] = []
    stale: dict[str, str] = {}
    mine = [u for i, u in enumerate(eid.units) if shard_t is None or i % shard_t[1] == shard_t[0]]
    my_units = set(mine) if compute else set()
    for unit in eid.units:
        rec, why = verify_unit(units_dir / unit, verify, stamps.get(unit))
        if rec is not None and is_stale(rec, eid.inputs[unit]):
            # an input file of this unit changed: only this unit is recomputed (its old copy goes first, so an
            # interruption leaves it missing, never stale-but-trusted); another shard's stale unit is left to
            # that shard, and not trusted here
            stale[unit] = changed_inputs(rec.get("inputs"), eid.inputs[unit])
            if unit in my_units:
                shutil.rmtree(units_dir / unit, ignore_errors=True)
        elif rec is not None:
            records[unit] = rec
        elif why != "missing":
            corrupt.append((unit, why))
    if stale and was_complete:
        complete_marker.unlink(missing_ok=True)
    if corrupt:
        if was_complete:
            complete_marker.unlink(missing_ok=True)
        shown = "; ".join(f"{u}: {w}" for u, w in corrupt[:5]) + (" ..." if len(corrupt) > 5 else "")
        warnings.warn(f"cache entry {eid.path}: {len(corrupt)} corrupt or partial unit(s), recomputing them ({shown})",
                      CacheWarning, stacklevel=2)
        for unit, _ in corrupt:
            shutil.rmtree(units_dir / unit, ignore_errors=True)
    elif was_complete and len(records) + len(stale) != len(eid.units):
        complete_marker.unlink(missing_ok=True)
        warnings.warn(f"cache entry {eid.path}: marked complete but {len(eid.units) - len(records)} unit(s) are "
                      f"missing; recomputing them", CacheWarning, stacklevel=2)

    reused = len(records)
    todo = [u for u in mine if u not in records] if compute else []
    computed = _run_units(stage, todo, units_dir, int(workers), start_method, progress, dict(eid.inputs)) \
        if todo else []
    for s in computed:
        records[s["unit"]] = {"n": s["n"], "skips": s["skips"]}
    computed_names = {s["unit"] for s in computed}

    missing = [u for u in eid.units if u not in records]
    if missing:  # units of other shards: they may have finished meanwhile
        for unit in missing:
            rec, _ = verify_unit(units_dir / unit, verify)
            if rec is not None and not is_stale(rec, eid.inputs[unit]):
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
        new_stamps = {u: unit_stamp(units_dir / u, records[u]) if "arrays" in records[u]
                      else unit_stamp(units_dir / u, read_json(units_dir / u / UNIT_JSON)) for u in eid.units}
        if new_stamps != stamps:
            write_json(eid.path / STAMPS, new_stamps)
    if complete and (not complete_marker.is_file() or computed or corrupt or stale):
        counts = {u: int(records[u]["n"]) for u in eid.units}
        write_json(meta_path, {**eid.meta, "status": "complete", "n_records": n_records, "unit_counts": counts,
                                "skips": skips.to_dict()})
        write_json(complete_marker, {"key": eid.key, "units": len(eid.units), "n_records": n_records,
                                      "meta_crc32": core.crc32_file(meta_path)})
    return PrepareReport(stage=eid.stage, key=eid.key, path=eid.path, complete=complete,
                         units_total=len(eid.units), units_computed=len(computed), units_reused=reused,
                         units_rebuilt=sum(1 for u, _ in corrupt if u in computed_names),
                         units_missing=len(missing), n_records=n_records, skips=skips,
                         seconds=time.perf_counter() - t0, shard=shard_t,
                         units_stale=sum(1 for u in stale if u in computed_names), stale=stale)


