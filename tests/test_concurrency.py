"""Two processes at once against one descriptor cache and one colour network (issue 21's races).

* ``clean_stale_temps`` (run by every ``prepare``) must never delete a live writer's temporary unit folder. The old
  layout created the folder first and its ``owner.json`` a moment later, so a cleaner in between took the folder for
  an orphan (and again after ``owner.json`` was removed, before the rename).
* ``ColorNetwork.save`` replacing a network must never leave a moment at which another process finds no network
  (the old code moved the old folder aside, then renamed the new one in).

Each race has a deterministic test (the other process acts at every step of the writer, through a hook on the
writer's own calls) and a free-running one (both processes loop at full speed). Run once on the code before the fix
(2026-12-25), the deterministic tests failed at their first step (the cleaner removed the folder before its
owner.json existed: FileNotFoundError in the writer; the reader found ``meta.json: missing`` twice during one save)
and the free-running unit test lost 32 of its 150 units.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
import pytest

import thor2exp.cache.units as units_mod
from thor2exp.cache.core import UnitResult
from thor2exp.cache.units import clean_stale_temps, host_tag, live_writers, temp_is_live, verify_unit, write_unit
from thor2exp.color.network import ColorNetwork

CTX = mp.get_context("spawn")
DEAD_PID = 2 ** 22 + 12345  # above Linux's largest pid: never a live process


def _result(i: int) -> UnitResult:
    return UnitResult({"a": np.full((3, 5), float(i), np.float32), "b": np.arange(3, dtype=np.int64)},
                      extra={"i": i})


# ---- the cache's temporary unit folders -------------------------------------------------------------------------


def _cleaner_on_request(units_dir: str, conn) -> None:
    while conn.recv():
        conn.send(clean_stale_temps(Path(units_dir)))


def test_a_cleaner_in_another_process_at_every_step_never_takes_a_live_writers_folder(tmp_path, monkeypatch):
    units = tmp_path / "units"
    units.mkdir()
    dead = units / f".tmp-u9.{host_tag()}.{DEAD_PID}.1.0bad"  # a writer that died: this one must go
    dead.mkdir()
    parent, child = CTX.Pipe()
    proc = CTX.Process(target=_cleaner_on_request, args=(str(units), child), daemon=True)
    proc.start()
    removed: list[int] = []

    def clean_now() -> None:
        parent.send(True)
        removed.append(parent.recv())

    real_save, real_json, real_replace = np.save, units_mod.write_json, os.replace

    def save(*a, **k):
        clean_now()
        return real_save(*a, **k)

    def write_json(*a, **k):
        clean_now()
        return real_json(*a, **k)

    def replace(src, dst):
        if ".tmp-" in str(src):
            clean_now()
        return real_replace(src, dst)

    monkeypatch.setattr(np, "save", save)
    monkeypatch.setattr(units_mod, "write_json", write_json)
    monkeypatch.setattr(os, "replace", replace)
    try:
        for i in range(3):
            write_unit(units, f"u{i}", _result(i))
    finally:
        parent.send(False)
        proc.join(timeout=30)
    assert removed[0] == 1 and not dead.exists()  # the dead writer's folder, at the first request
    assert len(removed) >= 3 * 4 and set(removed[1:]) == {0}  # never one of ours
    for i in range(3):
        assert verify_unit(units / f"u{i}")[1] is None
    assert not list(units.glob(".tmp-*"))


def _write_many(units_dir: str, n: int, errors) -> None:
    for i in range(n):
        try:
            write_unit(Path(units_dir), f"u{i:04d}", _result(i))
        except Exception as e:  # reported to the test
            errors.put(f"u{i:04d}: {type(e).__name__}: {e}")


def _clean_until(units_dir: str, stop) -> None:
    while not stop.is_set():
        clean_stale_temps(Path(units_dir))


def test_a_writer_and_a_cleaner_running_at_once_lose_nothing(tmp_path):
    units = tmp_path / "units"
    units.mkdir()
    errors, stop = CTX.Queue(), CTX.Event()
    cleaner = CTX.Process(target=_clean_until, args=(str(units), stop), daemon=True)
    cleaner.start()
    time.sleep(0.5)  # let the cleaner loop first
    writer = CTX.Process(target=_write_many, args=(str(units), 150, errors))
    writer.start()
    writer.join(timeout=240)
    stop.set()
    cleaner.join(timeout=30)
    got = []
    while not errors.empty():
        got.append(errors.get())
    assert writer.exitcode == 0 and not got, got[:5]
    bad = [u for u in range(150) if verify_unit(units / f"u{u:04d}")[1] is not None]
    assert not bad and not list(units.glob(".tmp-*"))


def test_the_owner_of_a_temporary_folder(tmp_path):
    me = units_mod.temp_name("u1")
    assert me.startswith(f".tmp-u1.{host_tag()}.{os.getpid()}.")
    (tmp_path / me).mkdir()
    assert temp_is_live(tmp_path / me) and live_writers(tmp_path) == [tmp_path / me]
    other_host = tmp_path / f".tmp-u2.{host_tag('elsewhere')}.{DEAD_PID}.5.ab"
    recycled = tmp_path / f".tmp-u3.{host_tag()}.{os.getpid()}.{units_mod.process_start(os.getpid()) + 1}.ab"
    other_host.mkdir()
    recycled.mkdir()  # our pid, but another start time: a dead writer whose pid was reused
    assert temp_is_live(other_host) and not temp_is_live(recycled)
    old = tmp_path / ".tmp-u4-0123456789ab"  # the older layout, before its owner.json exists: live for a while
    old.mkdir()
    assert temp_is_live(old) and not temp_is_live(old, now=time.time() + units_mod.STALE_GRACE_S + 1)
    assert clean_stale_temps(tmp_path) == 1 and not recycled.exists() and other_host.exists() and old.exists()


# ---- the colour network -----------------------------------------------------------------------------------------


def _reader_on_request(path: str, conn) -> None:
    while conn.recv():
        try:
            conn.send(f"ok {ColorNetwork.load(path).key}")
        except Exception as e:
            conn.send(f"{type(e).__name__}: {e}")


@pytest.fixture
def net(small_colornet) -> ColorNetwork:
    return small_colornet


def test_a_reader_in_another_process_finds_a_network_at_every_step_of_a_save(net, tmp_path, monkeypatch):
    path = net.save(tmp_path / "cache" / net.key)
    parent, child = CTX.Pipe()
    proc = CTX.Process(target=_reader_on_request, args=(str(path), child), daemon=True)
    proc.start()
    seen: list[str] = []
    real_replace = os.replace

    def read_now() -> None:
        parent.send(True)
        seen.append(parent.recv())

    def replace(src, dst):
        read_now()
        real_replace(src, dst)
        read_now()

    monkeypatch.setattr(os, "replace", replace)
    try:
        for _ in range(3):
            net.save(path)
    finally:
        parent.send(False)
        proc.join(timeout=30)
    assert len(seen) >= 3 * 2 * 2 and all(s.startswith("ok") for s in seen), [s for s in seen if s[:2] != "ok"]
    assert ColorNetwork.load(path).key == net.key
    assert len(list(path.parent.glob(f".{path.name}.*"))) == 1  # only the linked version is left


def _save_many(path: str, n: int) -> None:
    net = ColorNetwork.load(path)
    for _ in range(n):
        net.save(path)


def _load_until(path: str, stop, out) -> None:
    ok = bad = 0
    first = ""
    while not stop.is_set():
        try:
            ColorNetwork.load(path)
            ok += 1
        except Exception as e:
            bad += 1
            first = first or f"{type(e).__name__}: {e}"
    out.put((ok, bad, first))


@pytest.mark.slow  # ~15-70 s (eight saves of the 256^3 lookup table); the deterministic test above is the proof
def test_a_saver_and_a_reader_running_at_once(net, tmp_path):
    path = net.save(tmp_path / net.key)
    stop, out = CTX.Event(), CTX.Queue()
    reader = CTX.Process(target=_load_until, args=(str(path), stop, out), daemon=True)
    reader.start()
    saver = CTX.Process(target=_save_many, args=(str(path), 8))
    saver.start()
    saver.join(timeout=300)
    stop.set()
    ok, bad, first = out.get(timeout=60)
    reader.join(timeout=30)
    assert saver.exitcode == 0 and ok > 0 and bad == 0, (ok, bad, first)
