"""``thor2-cache list`` / ``thor2-cache gc`` as a user runs them (subprocesses): sizes, ages, references from run
records, dry run by default, deletes only unreferenced, idle, old-enough entries."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from fabricate import make_synthetic_library
from thor2exp.data.app import run_prepare

REPO = Path(__file__).resolve().parents[1]


def thor2_cache(args: list[str], outputs: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO / "src") + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["THOR2EXP_OUTPUTS"] = str(outputs)
    return subprocess.run([sys.executable, "-c", "from thor2exp.cli import cache; cache()", *args], env=env,
                          capture_output=True, text=True, timeout=120, cwd=outputs.parent)


@pytest.fixture
def two_entries(tmp_path):
    """Two descriptor entries under <outputs>/cache; only the first one's run folder is kept."""
    lib = tmp_path / "lib"
    make_synthetic_library(lib, azimuths=(0, 180), polars=(40, 140), size=(60, 45))
    out = tmp_path / "outputs"
    keys = []
    for name, extra in (("kept", []), ("gone", ["descriptor.descriptors.max_layers=5"])):
        with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
            cfg = compose("prepare_app", [f"dataset.root={lib}", f"cache_dir={out / 'cache'}", "~colornet",
                                          "progress=false", *extra])
        s = run_prepare(cfg, out / "runs" / name)
        keys.append(s["entries"][-1]["key"])
    shutil.rmtree(out / "runs" / "gone")  # the run that made the second entry was deleted
    return {"out": out, "kept": keys[0], "gone": keys[1]}


def test_list_shows_sizes_ages_and_references(two_entries):
    out = two_entries["out"]
    r = thor2_cache(["list", "--json"], out)
    assert r.returncode == 0, r.stderr
    rows = {e["key"]: e for e in json.loads(r.stdout)}
    assert set(rows) == {two_entries["kept"], two_entries["gone"]}
    kept, gone = rows[two_entries["kept"]], rows[two_entries["gone"]]
    assert kept["referenced"] and not gone["referenced"] and "runs/kept" in kept["referenced_by"][0]
    assert all(e["bytes"] > 10_000 and e["complete"] and 0 <= e["age_s"] < 600 and e["stage"] == "synthetic_views"
               for e in rows.values())
    table = thor2_cache(["list"], out)
    assert table.returncode == 0 and "2 entries" in table.stdout and "unreferenced" in table.stdout
    assert f"synthetic_views/{two_entries['gone']}" in table.stdout and "KiB" in table.stdout


def test_gc_is_a_dry_run_by_default_and_deletes_only_unreferenced_entries(two_entries):
    out = two_entries["out"]
    cache = out / "cache" / "synthetic_views"
    fresh = thor2_cache(["gc"], out)  # both were written seconds ago: the 1 h minimum age keeps them
    assert fresh.returncode == 0 and "would delete 0 entries" in fresh.stdout and "min age" in fresh.stdout
    dry = thor2_cache(["gc", "--min-age-hours", "0"], out)
    assert dry.returncode == 0, dry.stderr
    assert "would delete 1 entries" in dry.stdout and two_entries["gone"] in dry.stdout and "dry run" in dry.stdout
    assert (cache / two_entries["gone"]).is_dir()  # nothing deleted
    # a live writer protects an entry even when nothing references it
    busy = cache / two_entries["gone"] / "units" / ".tmp-x-123"
    busy.mkdir()
    (busy / "owner.json").write_text(json.dumps({"host": os.uname().nodename, "pid": os.getpid()}))
    r = thor2_cache(["gc", "--min-age-hours", "0", "--yes"], out)
    assert r.returncode == 0 and "live process" in r.stdout and (cache / two_entries["gone"]).is_dir()
    shutil.rmtree(busy)
    r = thor2_cache(["gc", "min_age_hours=0", "dry_run=false", "--json"], out)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert not rep["dry_run"] and [e["key"] for e in rep["deleted"]] == [two_entries["gone"]]
    assert rep["bytes_freed"] > 10_000 and [e["key"] for e in rep["kept"]] == [two_entries["kept"]]
    assert not (cache / two_entries["gone"]).exists() and (cache / two_entries["kept"] / "COMPLETE").is_file()
    assert not list(cache.glob(".gc-*"))  # deleted through an atomic rename, nothing left behind


def test_bad_arguments_exit_2_with_one_line(tmp_path):
    out = tmp_path / "outputs"
    out.mkdir()
    r = thor2_cache(["gc", "dry_run=maybe"], out)
    assert r.returncode == 2 and "dry_run" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "afile").write_text("x")
    r = thor2_cache(["list", "--cache-dir", str(tmp_path / "afile")], out)
    assert r.returncode == 2 and "is a file" in r.stderr
    r = thor2_cache(["list", "cache_dri=x"], out)
    assert r.returncode == 2 and "cache_dri" in r.stderr


def test_gc_deletes_a_linked_colour_network_and_its_version_folder(tmp_path):
    """A colour network entry is a link to a hidden version folder (ColorNetwork.save): gc removes both."""
    from thor2exp.cache.manage import gc, list_entries

    nets = tmp_path / "cache" / "colornet"
    version = nets / ".abc123.0f0f.v"
    version.mkdir(parents=True)
    (version / "meta.json").write_text(json.dumps({"format": "thor2exp.colornet", "complete": True}))
    (version / "network.npz").write_bytes(b"x" * 100)
    os.symlink(version.name, nets / "abc123")
    (e,) = list_entries(tmp_path / "cache")
    assert (e.stage, e.key, e.bytes) == ("colornet", "abc123", 100 + len((version / "meta.json").read_bytes()))
    rep = gc(tmp_path / "cache", runs=[], dry_run=False, min_age_s=0)
    assert [d.key for d in rep.deleted] == ["abc123"]
    assert sorted(os.listdir(nets)) == []  # neither the link nor the version folder nor a .gc- leftover
