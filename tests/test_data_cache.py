"""The generic descriptor cache (thor2exp.data.cache) with a toy stage: keys, hits, resume, corruption,
workers, shards, memory-mapped loading."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from thor2exp.data.cache import (
    CacheWarning, ChunkedArray, KeyInputs, UnitResult, load, open_entry, parse_shard, prepare, resolve_entry,
    verify_unit, write_unit,
)
from thor2exp.errors import CacheError, ConfigError, SkipCounter, TooFewPoints


@dataclass(frozen=True)
class ToyParams:
    scale: float = 1.0
    dim: int = 4


@dataclass(frozen=True)
class ToyStage:
    """Unit i -> (i % 3) records (unit 3, 7, ... also skip one object), deterministic in i and params."""

    params: ToyParams = ToyParams()
    n_units: int = 7
    calls_dir: str | None = None  # every compute() call drops a file here (counts across processes)
    fail_at: str | None = None
    sleep: float = 0.0
    root: str = "/data/a"  # a path: must not enter the key
    name: str = "toy"
    version: int = 1

    def key_inputs(self) -> KeyInputs:
        return KeyInputs(config=self.params, upstream="colornet-abc", shared_inputs=[["in/a.txt", 10, 123]])

    def units(self) -> list[str]:
        return [f"u{i:03d}" for i in range(self.n_units)]

    def compute(self, unit: str) -> UnitResult:
        if self.calls_dir:
            Path(self.calls_dir, f"{unit}-{uuid.uuid4().hex}").touch()
        if unit == self.fail_at:
            raise RuntimeError(f"simulated crash in {unit}")
        if self.sleep:
            time.sleep(self.sleep)
        i = int(unit[1:])
        n = i % 3
        rng = np.random.default_rng(i)
        skips = SkipCounter()
        if i % 4 == 3:
            skips.add(TooFewPoints("toy object", unit=unit), cls=i % 2)
        return UnitResult(
            arrays={"x": (rng.random((n, self.params.dim)) * self.params.scale).astype(np.float32),
                    "label": np.full(n, i, dtype=np.int64)},
            skips=skips, extra={"unit": unit, "excluded": [{"id": i, "reason": "too_few_points"}] if i % 4 == 3 else []})


def calls(d: Path) -> list[str]:
    return sorted(p.name.split("-")[0] for p in d.iterdir())


@pytest.fixture
def calls_dir(tmp_path) -> Path:
    d = tmp_path / "calls"
    d.mkdir()
    return d


def all_rows(entry):
    return entry.small("x"), entry.small("label")


def test_key_depends_on_params_not_on_paths_or_workers(tmp_path):
    a = resolve_entry(ToyStage(), tmp_path / "c1")
    assert a.key == resolve_entry(ToyStage(root="/elsewhere"), tmp_path / "c2").key  # paths do not enter
    assert a.key != resolve_entry(ToyStage(params=ToyParams(scale=2.0)), tmp_path / "c1").key
    assert a.key != resolve_entry(replace(ToyStage(), version=2), tmp_path / "c1").key
    assert a.key != resolve_entry(ToyStage(n_units=8), tmp_path / "c1").key
    r1 = prepare(ToyStage(), tmp_path / "w1", workers=1, progress=False)
    assert r1.key == a.key and r1.path == tmp_path / "w1" / "toy" / a.key


def test_second_prepare_is_a_pure_hit(tmp_path, calls_dir):
    stage = ToyStage(calls_dir=str(calls_dir))
    r1 = prepare(stage, tmp_path, progress=False)
    assert r1.complete and r1.units_computed == 7 and len(calls(calls_dir)) == 7
    assert r1.n_records == sum(i % 3 for i in range(7))
    assert r1.skips.by_reason == {"too_few_points": 1}
    r2 = prepare(stage, tmp_path, progress=False)
    assert r2.hit and r2.units_reused == 7 and len(calls(calls_dir)) == 7
    meta = json.loads((r1.path / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["skips"]["by_reason"] == {"too_few_points": 1}
    assert meta["n_records"] == r1.n_records and meta["upstream"] == "colornet-abc"


def test_interrupted_prepare_resumes_with_only_missing_units(tmp_path, calls_dir):
    with pytest.raises(RuntimeError, match="simulated crash in u004"):
        prepare(ToyStage(calls_dir=str(calls_dir), fail_at="u004"), tmp_path, progress=False)
    assert calls(calls_dir) == ["u000", "u001", "u002", "u003", "u004"]
    with pytest.raises(CacheError, match="incomplete"):
        load(ToyStage(), tmp_path)
    for p in calls_dir.iterdir():
        p.unlink()
    r = prepare(ToyStage(calls_dir=str(calls_dir)), tmp_path, progress=False)
    assert calls(calls_dir) == ["u004", "u005", "u006"]
    assert r.complete and r.units_reused == 4 and r.units_computed == 3
    ref = prepare(ToyStage(), tmp_path / "ref", progress=False)
    for a, b in zip(all_rows(load(ToyStage(), tmp_path)), all_rows(open_entry(ref.path))):
        np.testing.assert_array_equal(a, b)


_KILL_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from test_data_cache import ToyStage
from thor2exp.data.cache import prepare
prepare(ToyStage(n_units=40, sleep=0.05, calls_dir={calls!r}), {root!r}, progress=False)
"""


def test_killed_subprocess_resumes(tmp_path, calls_dir):
    root = tmp_path / "cache"
    code = _KILL_SCRIPT.format(tests=str(Path(__file__).parent), calls=str(calls_dir), root=str(root))
    proc = subprocess.Popen([sys.executable, "-c", code])
    units_dir = resolve_entry(ToyStage(n_units=40), root).path / "units"
    deadline = time.time() + 60
    while time.time() < deadline:
        if units_dir.is_dir() and len([p for p in units_dir.iterdir() if not p.name.startswith(".")]) >= 3:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in units_dir.iterdir() if not p.name.startswith("."))
    assert 3 <= len(done) < 40
    for p in calls_dir.iterdir():
        p.unlink()
    r = prepare(ToyStage(n_units=40, calls_dir=str(calls_dir)), root, progress=False)
    assert r.complete
    assert set(calls(calls_dir)) == set(ToyStage(n_units=40).units()) - set(done)
    assert not list(units_dir.glob(".tmp-*"))  # the killed writer's temp folder was cleaned


@pytest.mark.parametrize("damage", ["truncate", "alter", "delete_unit_json"])
def test_corrupt_unit_is_rebuilt_with_a_warning(tmp_path, calls_dir, damage):
    stage = ToyStage(calls_dir=str(calls_dir))
    r = prepare(stage, tmp_path, progress=False)
    before = all_rows(open_entry(r.path))
    target = r.path / "units" / "u002" / "x.npy"
    if damage == "truncate":
        target.write_bytes(target.read_bytes()[:-5])
    elif damage == "alter":
        b = bytearray(target.read_bytes())
        b[-1] ^= 0xFF
        target.write_bytes(bytes(b))
    else:
        (r.path / "units" / "u002" / "unit.json").unlink()
    if damage != "alter":  # a cheap open (size check) sees truncation / partial units ...
        with pytest.raises(CacheError, match="u002"):
            open_entry(r.path)
    with pytest.raises(CacheError, match="u002"):  # ... a checksum open sees everything
        open_entry(r.path, verify="checksum")
    for p in calls_dir.iterdir():
        p.unlink()
    with pytest.warns(CacheWarning, match="u002"):
        r2 = prepare(stage, tmp_path, progress=False)
    assert calls(calls_dir) == ["u002"] and r2.units_rebuilt == 1 and r2.complete
    for a, b in zip(before, all_rows(open_entry(r.path, verify="checksum"))):
        np.testing.assert_array_equal(a, b)


def test_one_and_two_workers_give_identical_entries(tmp_path, calls_dir):
    r1 = prepare(ToyStage(), tmp_path / "one", workers=1, progress=False)
    r2 = prepare(ToyStage(calls_dir=str(calls_dir)), tmp_path / "two", workers=2, progress=False)
    assert r1.key == r2.key and r2.units_computed == 7 and len(calls(calls_dir)) == 7
    e1, e2 = open_entry(r1.path), open_entry(r2.path)
    for a, b in zip(all_rows(e1), all_rows(e2)):
        np.testing.assert_array_equal(a, b)
    assert e1.extras() == e2.extras()
    assert e1.skips.to_dict() == e2.skips.to_dict()


def test_worker_error_propagates_and_keeps_finished_units(tmp_path):
    with pytest.raises(RuntimeError, match="simulated crash in u001"):
        prepare(ToyStage(fail_at="u001"), tmp_path, workers=2, progress=False, start_method="fork")
    units_dir = resolve_entry(ToyStage(), tmp_path).path / "units"
    finished = [p.name for p in units_dir.iterdir() if not p.name.startswith(".")]
    assert "u001" not in finished and all(verify_unit(units_dir / u)[1] is None for u in finished)
    r = prepare(ToyStage(), tmp_path, progress=False)
    assert r.complete and r.units_computed == 7 - len(finished) and r.units_reused == len(finished)


def test_shards_add_up_to_the_unsharded_result(tmp_path, calls_dir):
    root = tmp_path / "sharded"
    r0 = prepare(ToyStage(calls_dir=str(calls_dir)), root, shard="0/2", progress=False)
    assert not r0.complete and r0.units_missing == 3
    assert calls(calls_dir) == ["u000", "u002", "u004", "u006"]
    with pytest.raises(CacheError, match="incomplete"):
        open_entry(r0.path)
    r1 = prepare(ToyStage(calls_dir=str(calls_dir)), root, shard=(1, 2), progress=False)
    assert r1.complete and r1.units_computed == 3 and len(calls(calls_dir)) == 7
    full = prepare(ToyStage(), tmp_path / "full", progress=False)
    for a, b in zip(all_rows(open_entry(r1.path)), all_rows(open_entry(full.path))):
        np.testing.assert_array_equal(a, b)
    assert prepare(ToyStage(calls_dir=str(calls_dir)), root, progress=False).hit


def test_assemble_only_completes_nothing_until_all_units_exist(tmp_path):
    prepare(ToyStage(), tmp_path, shard="0/3", progress=False)
    assert not prepare(ToyStage(), tmp_path, compute=False, progress=False).complete
    prepare(ToyStage(), tmp_path, shard="1/3", progress=False)
    prepare(ToyStage(), tmp_path, shard="2/3", progress=False)
    assert prepare(ToyStage(), tmp_path, compute=False, progress=False).complete


def test_loaded_arrays_are_memory_mapped_and_ordered(tmp_path):
    r = prepare(ToyStage(), tmp_path, progress=False)
    e = open_entry(r.path)
    x = e.array("x")
    assert isinstance(x.chunks[1], np.memmap)
    assert x.shape == (r.n_records, 4) and x.dtype == np.float32
    labels = e.small("label")
    assert labels.tolist() == [i for i in range(7) for _ in range(i % 3)]
    assert e.unit_counts.tolist() == [i % 3 for i in range(7)]
    np.testing.assert_array_equal(e.unit_of_row(), labels)
    assert e.extras()[3]["excluded"] == [{"id": 3, "reason": "too_few_points"}]
    with pytest.raises(CacheError, match="no array"):
        e.array("nope")


@settings(max_examples=25, deadline=None)
@given(sizes=st.lists(st.integers(0, 5), min_size=1, max_size=6),
       picks=st.lists(st.integers(-30, 30), max_size=20))
def test_chunked_array_matches_concatenation(sizes, picks):
    rng = np.random.default_rng(len(sizes))
    chunks = [rng.random((n, 2, 3)) for n in sizes]
    full = np.concatenate(chunks)
    ca = ChunkedArray(chunks)
    assert ca.shape == full.shape and len(ca) == len(full)
    idx = np.array([p for p in picks if -len(full) <= p < len(full)], dtype=np.int64)
    np.testing.assert_array_equal(ca.take(idx), full[idx])
    np.testing.assert_array_equal(ca[1:4], full[1:4])
    if len(full):
        np.testing.assert_array_equal(ca[len(full) - 1], full[-1])
        with pytest.raises(IndexError):
            ca.take(np.array([len(full)]))


def test_bad_unit_output_and_bad_arguments_fail_clearly(tmp_path):
    with pytest.raises(CacheError, match="dtype"):
        write_unit(tmp_path, "u", UnitResult({"a": np.array([object()])}))
    with pytest.raises(CacheError, match="first dimension"):
        write_unit(tmp_path, "u", UnitResult({"a": np.zeros(2), "b": np.zeros(3)}))
    with pytest.raises(CacheError, match="unit name"):
        write_unit(tmp_path, "../x", UnitResult({"a": np.zeros(2)}))
    assert not list(tmp_path.glob(".tmp-*"))
    with pytest.raises(ConfigError, match="shard"):
        parse_shard("2/2")
    with pytest.raises(ConfigError, match="shard"):
        parse_shard("half")
    assert parse_shard("0/1") is None and parse_shard("1/4") == (1, 4)
    with pytest.raises(ConfigError, match="workers"):
        prepare(ToyStage(), tmp_path, workers=0)
    assert verify_unit(tmp_path / "absent")[1] == "missing"


def test_stale_temp_folders_of_dead_writers_are_removed(tmp_path):
    r = prepare(ToyStage(), tmp_path, progress=False)
    stale = r.path / "units" / ".tmp-u000-dead"
    stale.mkdir()
    (stale / "owner.json").write_text(json.dumps({"host": os.uname().nodename, "pid": 2 ** 22 + 12345}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert prepare(ToyStage(), tmp_path, progress=False).hit
    assert not stale.exists()


def test_empty_units_need_not_know_their_trailing_shape():
    ca = ChunkedArray([np.zeros((0,), np.float32), np.ones((2, 3), np.float32), np.zeros((0, 5), np.float32)])
    assert ca.shape == (2, 3)
    np.testing.assert_array_equal(ca.to_numpy(), np.ones((2, 3)))
    with pytest.raises(CacheError, match="disagree"):
        ChunkedArray([np.ones((1, 3)), np.ones((1, 4))])


def test_a_unit_written_twice_keeps_the_first_copy(tmp_path):
    res = ToyStage().compute("u002")
    write_unit(tmp_path, "u002", res)
    before = (tmp_path / "u002" / "unit.json").read_text()
    write_unit(tmp_path, "u002", res)  # e.g. two unsharded processes racing on the same entry
    assert (tmp_path / "u002" / "unit.json").read_text() == before
    assert verify_unit(tmp_path / "u002")[1] is None and not list(tmp_path.glob(".tmp-*"))


def test_checksum_pass_rereads_only_changed_files(tmp_path, monkeypatch):
    import thor2exp.cache.core as cache_mod

    r = prepare(ToyStage(), tmp_path, progress=False)
    assert (r.path / "verified.json").is_file()
    n = {"crc": 0}
    real = cache_mod.crc32_file

    def counting(p, *a, **k):
        n["crc"] += 1
        return real(p, *a, **k)

    monkeypatch.setattr(cache_mod, "crc32_file", counting)
    assert prepare(ToyStage(), tmp_path, progress=False).hit and n["crc"] == 0
    assert prepare(ToyStage(), tmp_path, verify="full", progress=False).hit and n["crc"] == 7 * 3
    # an in-place alteration changes the mtime: only that unit is re-read, found corrupt, rebuilt
    target = r.path / "units" / "u004" / "label.npy"
    b = bytearray(target.read_bytes())
    b[-1] ^= 0x01
    target.write_bytes(bytes(b))
    n["crc"] = 0
    with pytest.warns(CacheWarning, match="u004"):
        r2 = prepare(ToyStage(), tmp_path, progress=False)
    # the altered file, then the rebuilt unit's 3 files, then meta.json for the COMPLETE marker
    assert r2.units_rebuilt == 1 and n["crc"] == 1 + 3 + 1
