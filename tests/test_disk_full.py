"""A full disk (ENOSPC, EDQUOT, numpy's short writes) in every writer and app: one line naming the path and the config
key that chose its folder, exit status 2, no temporary file or folder left behind.

Three kinds of test: the shared writers with the failure injected in-process (always run); a real ``thor2-prepare``
subprocess with the failure injected by a ``sitecustomize.py`` of the test on ``PYTHONPATH`` (always runs, no hook in
the product code); and real size-limited file systems (``mount -t tmpfs -o size=...``), which skip only where
mounting is not permitted (not root, no mount namespace).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from fabricate import make_synthetic_library
from thor2exp import cli
from thor2exp.cache.core import UnitResult
from thor2exp.cache.units import write_unit
from thor2exp.color.network import ColorNetwork
from thor2exp.errors import DiskFullError, disk_full_as_error, is_disk_full
from thor2exp.runinfo import atomic_write_bytes, atomic_write_text

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ENOSPC = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
SHORT = OSError("114688 requested and 79840 written")  # numpy's ndarray.tofile on a full disk (no errno)


def leftovers(root: Path) -> list[str]:
    """Temporary files / folders anywhere under ``root`` (what a failed write must not leave)."""
    return sorted(str(p) for p in Path(root).rglob("*") if ".tmp" in p.name)


# ---- the predicate and the context manager ---------------------------------------------------------------------


def test_what_counts_as_a_full_disk():
    assert is_disk_full(ENOSPC) and is_disk_full(SHORT)
    assert is_disk_full(OSError(errno.EDQUOT, "Disk quota exceeded"))
    assert is_disk_full(shutil.Error([("a", "b", "[Errno 28] No space left on device: 'b'")]))
    assert not is_disk_full(OSError(errno.EACCES, "Permission denied"))
    assert not is_disk_full(OSError("something else"))
    assert not is_disk_full(shutil.Error([("a", "b", "[Errno 13] Permission denied: 'b'")]))
    assert not is_disk_full(ValueError("114688 requested and 79840 written"))
    with pytest.raises(DiskFullError) as ei:
        with disk_full_as_error("/x/final"):
            with disk_full_as_error("/x/final/.tmp-1/part"):
                raise SHORT
    assert ei.value.path == "/x/final" and ei.value.key is None  # the outer (final) name wins
    assert str(ei.value) == "disk full while writing /x/final: free space or point the output folder elsewhere"
    with pytest.raises(PermissionError):
        with disk_full_as_error("/x"):
            raise PermissionError(errno.EACCES, "Permission denied")
    import pickle

    back = pickle.loads(pickle.dumps(DiskFullError("/a", "cache_dir")))  # crosses a process pool intact
    assert (back.path, back.key, str(back)) == ("/a", "cache_dir", str(DiskFullError("/a", "cache_dir")))


# ---- the shared writers, failure injected in-process ------------------------------------------------------------


@pytest.mark.parametrize("exc", [ENOSPC, SHORT])
def test_atomic_writes_name_the_final_path_and_leave_no_temporary_file(tmp_path, monkeypatch, exc):
    target = tmp_path / "run" / "run_info.json"
    atomic_write_text(target, "old")
    real = os.fdopen

    class Full:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

        def write(self, data):
            self.f.write(data[: len(data) // 2])
            raise exc

    monkeypatch.setattr(os, "fdopen", lambda fd, *a, **k: Full(real(fd, *a, **k)))
    with pytest.raises(DiskFullError) as ei:
        atomic_write_bytes(target, b"x" * 1000)
    assert ei.value.path == str(target)
    assert target.read_text() == "old" and leftovers(tmp_path) == []


@pytest.mark.parametrize("exc", [ENOSPC, SHORT])
def test_a_cache_unit_names_the_unit_and_leaves_no_temporary_folder(tmp_path, monkeypatch, exc):
    calls = []

    def save(path, arr, **k):
        calls.append(path)
        Path(path).write_bytes(b"\x93NUMPY partial")
        raise exc

    monkeypatch.setattr(np, "save", save)
    res = UnitResult({"a": np.zeros((3, 4), np.float32)})
    with pytest.raises(DiskFullError) as ei:
        write_unit(tmp_path / "units", "u007", res)
    assert calls and ei.value.path == str(tmp_path / "units" / "u007")
    assert sorted(os.listdir(tmp_path / "units")) == []  # neither the unit nor its .tmp-u007.* folder


@pytest.fixture
def net(small_colornet) -> ColorNetwork:
    return small_colornet


def test_a_colour_network_save_keeps_the_old_network_and_leaves_no_temporary_folder(net, tmp_path, monkeypatch):
    path = net.save(tmp_path / "cache" / net.key)
    before = sorted(os.listdir(tmp_path / "cache"))

    def full(*a, **k):
        raise ENOSPC

    monkeypatch.setattr(np, "savez_compressed", full)
    with pytest.raises(DiskFullError) as ei:
        net.save(path)
    assert ei.value.path == str(path)
    assert sorted(os.listdir(tmp_path / "cache")) == before  # the old version, its link, nothing else
    assert ColorNetwork.load(path).key == net.key


# ---- the apps' translation: the key that chose the folder --------------------------------------------------------


def test_the_key_named_is_the_one_whose_folder_holds_the_path(tmp_path):
    cfg = OmegaConf.create({"paths": {"output_root": str(tmp_path / "out"), "cache_dir": "${paths.output_root}/cache"},
                            "cache_dir": "${paths.cache_dir}", "data_root": "${paths.output_root}/run_data",
                            "seed": 3, "rules": {"table": "uwis.yaml"}})
    key = cli.disk_full_key
    assert key(cfg, str(tmp_path / "out" / "cache" / "frames" / "k" / "units" / "u1")) == "cache_dir"  # not paths.*
    assert key(cfg, str(tmp_path / "out" / "run_data" / "library" / "m1")) == "data_root"
    assert key(cfg, str(tmp_path / "out" / "run" / "2026" / "run_info.json")) == "paths.output_root"
    assert key(cfg, "/elsewhere/x", run_dir=Path("/elsewhere")) == "hydra.run.dir"
    assert key(cfg, "/elsewhere/x") is None
    assert key(cfg, str(tmp_path / "out-other" / "x")) is None  # a prefix of the name is not a parent folder


def _run_app_line(tmp_path, capsys, exc) -> tuple[int, str]:
    cfg = OmegaConf.create({"paths": {"output_root": str(tmp_path / "out")}, "cache_dir": str(tmp_path / "cache")})

    def work(c, run_dir):
        raise exc

    with pytest.raises(SystemExit) as ei:
        cli.run_app("thor2-prepare", work, cfg, ("cache_dir",), run_dir=tmp_path / "out" / "run")
    return ei.value.code, capsys.readouterr().err.splitlines()[0]


def test_run_app_turns_disk_full_into_one_line_and_exit_2(tmp_path, capsys):
    where = tmp_path / "cache" / "frames" / "u3"
    code, line = _run_app_line(tmp_path, capsys, DiskFullError(where))
    assert code == 2
    assert line == f"thor2-prepare: disk full while writing {where}: free space or point cache_dir elsewhere"
    raw = OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out" / "run" / "metrics.json"))
    code, line = _run_app_line(tmp_path, capsys, raw)  # an untyped ENOSPC from anywhere, with its file name
    assert code == 2 and line == (f"thor2-prepare: disk full while writing {tmp_path / 'out' / 'run' / 'metrics.json'}"
                                  f": free space or point paths.output_root elsewhere")
    with pytest.raises(PermissionError):  # any other OSError is not ours to rename
        _run_app_line(tmp_path, capsys, PermissionError(errno.EACCES, "Permission denied"))


# ---- a real subprocess, the failure injected by the test's sitecustomize.py ------------------------------------

SITECUSTOMIZE = '''
import os
_full = os.environ.get("T2X_TEST_FULL_UNDER")
if _full:
    import numpy as _np
    _save = _np.save
    def _short_save(file, arr, *a, **k):  # numpy's own report of a short fwrite on a full disk
        if os.path.abspath(os.fspath(file)).startswith(_full):
            with open(file, "wb") as f:
                f.write(b"\\x93NUMPY")
            raise OSError("114688 requested and 79840 written")
        return _save(file, arr, *a, **k)
    _np.save = _short_save
'''


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("df_views") / "views"
    make_synthetic_library(root, azimuths=(0, 90, 180, 270), polars=(40, 140), size=(100, 75))
    return root


def thor2(name: str, args: list[str], tmp_path: Path, timeout: float = 240, **env: str):
    script = BIN / name
    cmd = [str(script)] if script.is_file() else [sys.executable, "-c", f"from thor2exp.cli import "
                                                   f"{name.split('-')[1]} as f; f()"]
    e = dict(os.environ, OMP_NUM_THREADS="1", THOR2EXP_OUTPUTS=str(tmp_path / "outputs"))
    e["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), *filter(None, [e.get("PYTHONPATH")])])
    e.pop("THOR2EXP_VERBOSE", None)
    e.update(env)
    return subprocess.run([*cmd, *args], cwd=tmp_path, env=e, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("workers", [1])
def test_prepare_subprocess_with_short_writes_says_disk_full(views, tmp_path, workers):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    cache = tmp_path / "cache"
    r = thor2("thor2-prepare", [f"dataset.root={views}", f"cache_dir={cache}", "~colornet", "progress=false",
                                f"workers={workers}"], tmp_path, T2X_TEST_FULL_UNDER=str(cache),
              PYTHONPATH=os.pathsep.join([str(site), str(REPO / "src"), os.environ.get("PYTHONPATH", "")]))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr[-3000:]
    assert lines[0].startswith(f"thor2-prepare: disk full while writing {cache}")
    assert lines[0].endswith(": free space or point cache_dir elsewhere") and "/units/" in lines[0]
    assert len(lines) == 2 and "Traceback" not in r.stderr and "log:" in lines[1]
    assert leftovers(cache) == []
    log = Path(lines[1].split("log: ")[1].rstrip(")")).read_text()
    assert "114688 requested and 79840 written" in log  # the cause, with the worker's traceback, is in the log


# ---- real size-limited file systems --------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A folder on a real tmpfs of a given size (``disk(size_kib)``), unmounted afterwards; skips where mounting
    is not permitted."""
    mounted = []

    def disk(kib: int, name: str = "disk") -> Path:
        where = tmp_path / f"{name}-{uuid.uuid4().hex[:6]}"
        where.mkdir()
        if shutil.which("mount") is None:
            pytest.skip("no mount command")
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={kib}k,mode=0777", "tmpfs", str(where)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"mounting a tmpfs is not permitted here ({r.stderr.strip() or r.returncode})")
        mounted.append(where)
        return where

    yield disk
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def test_prepare_on_a_real_full_disk(views, tmp_path, small_disk):
    """The issue's case: the descriptor cache on an 8 MB disk (here 1200 KiB for a smaller data set: its 4 units
    take 488 KiB each, so with 2 workers writing at once the first always fits and the third never does)."""
    disk = small_disk(1200)
    r = thor2("thor2-prepare", [f"dataset.root={views}", f"cache_dir={disk / 'cache'}", "~colornet",
                                "progress=false", "workers=2"], tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr[-3000:]
    assert lines[0].startswith(f"thor2-prepare: disk full while writing {disk / 'cache'}")
    assert lines[0].endswith("free space or point cache_dir elsewhere") and len(lines) == 2
    assert leftovers(disk) == []
    # freeing space and rerunning resumes: the units written before the failure are reused
    done = sorted(p.name for p in disk.glob("cache/*/*/units/*"))
    assert done, "some units fit before the disk was full"
    grown = subprocess.run(["mount", "-o", "remount,size=4096k", str(disk)], capture_output=True, text=True)
    assert grown.returncode == 0, grown.stderr
    r = thor2("thor2-prepare", [f"dataset.root={views}", f"cache_dir={disk / 'cache'}", "~colornet",
                                "progress=false", "workers=2"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"units        4 (computed {4 - len(done)}, reused {len(done)}," in r.stdout, r.stdout


@pytest.mark.slow
@pytest.mark.parametrize("app, size_kib, args, key", [
    ("thor2-colornet", 256, ["colornet=grid8", "plot=false", "progress=false", "cache_dir={disk}/colornet"],
     "cache_dir"),
    ("thor2-render", 300, ["job=views", "progress=false", "views_root={disk}/views",
                           "render.objects.include=[can_red,mug_blue]", "render.views.width=120",
                           "render.views.height=90"], "views_root"),
])
def test_other_apps_on_a_real_full_disk(tmp_path, small_disk, app, size_kib, args, key):
    disk = small_disk(size_kib)
    r = thor2(app, [a.format(disk=disk) for a in args], tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr[-3000:]
    assert lines[0].startswith(f"{app}: disk full while writing {disk}")
    assert lines[0].endswith(f"free space or point {key} elsewhere") and "Traceback" not in r.stderr
    assert leftovers(disk) == []


def test_a_full_disk_under_the_run_folder(views, tmp_path, small_disk):
    """paths.output_root on a full disk: Hydra itself fails writing the run folder, before the app runs."""
    disk = small_disk(64)
    fd = os.open(disk / "fill", os.O_WRONLY | os.O_CREAT)
    try:  # fill it up
        while os.write(fd, b"\0" * 4096):
            pass
    except OSError as e:
        assert e.errno == errno.ENOSPC
    finally:
        os.close(fd)
    r = thor2("thor2-prepare", [f"dataset.root={views}", f"cache_dir={tmp_path / 'cache'}", "~colornet",
                                "progress=false", f"paths.output_root={disk / 'out'}"], tmp_path)
    assert r.returncode == 2, r.stderr[-3000:]
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"thor2-prepare: disk full while writing {disk / 'out' / 'prepare_app'}")
    assert line.endswith("free space or point paths.output_root elsewhere")


# ---- every writer goes through the guarded helpers ---------------------------------------------------------------

#: Writes that need no guard of their own, and why (file, call) -> reason.
UNGUARDED_OK = {
    ("experiments/aggregate.py", "savefig"): "into a BytesIO, then atomic_write_bytes",
    ("color/plot.py", "savefig"): "into a BytesIO, then atomic_write_bytes",
    ("eval/validation.py", "savez"): "into a BytesIO, then atomic_write_bytes",
    ("color/network.py", "save"): "get_or_build calls ColorNetwork.save, which guards itself",
    ("describer.py", "fdopen"): "the RAM file of a shipped frame: a full /dev/shm falls back to pickling the frame",
    ("robot/app.py", "open"): "predictions.jsonl is appended by append_line, which guards each line",
    ("models/library.py", "save"): "safetensors into bytes, then atomic_write_bytes (model folders)",
    ("models/vit_app.py", "save"): "safetensors into bytes, then atomic_write_bytes (the ViT's model folder)",
    ("models/checkpoint.py", "open"): "write_atomically: removes its temporary file, raises DiskFullError (tested)",
    ("models/checkpoint.py", "save"): "torch.save into write_atomically's temporary file",
}
WRITE_CALLS = {"write_text", "write_bytes", "save", "savez", "savez_compressed", "savefig", "tofile", "save_file",
               "imwrite", "copytree", "dump"}


def _unguarded_writes() -> list[tuple[str, int, str]]:
    import ast

    src = REPO / "src" / "thor2exp"
    out = []

    def guarded(stack):
        return any(isinstance(n, ast.With) and any(
            isinstance(i.context_expr, ast.Call) and getattr(i.context_expr.func, "id", None) == "disk_full_as_error"
            for i in n.items) for n in stack)

    def walk(node, stack, rel):
        for ch in ast.iter_child_nodes(node):
            if isinstance(ch, ast.Call):
                f = ch.func
                name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
                write = name in WRITE_CALLS
                if name in ("open", "fdopen"):
                    modes = [a.value for a in ch.args[1:2] if isinstance(a, ast.Constant)]
                    modes += [k.value.value for k in ch.keywords if k.arg == "mode" and isinstance(k.value, ast.Constant)]
                    write = any(isinstance(m, str) and set(m) & set("wax+") for m in modes)
                if write and not guarded(stack + [node]):
                    out.append((rel, ch.lineno, name))
            walk(ch, stack + [node], rel)

    for p in sorted(src.rglob("*.py")):
        rel = p.relative_to(src).as_posix()
        if rel != "runinfo.py":  # the guarded helpers themselves
            walk(ast.parse(p.read_text()), [], rel)
    return out


def test_every_file_write_is_guarded_or_listed():
    """A new writer that bypasses atomic_write_* / disk_full_as_error would print a traceback on a full disk."""
    found = _unguarded_writes()
    assert ("experiments/aggregate.py", "savefig") in {(f, n) for f, _, n in found}  # the scan sees calls (not vacuous)
    bad = [f"{f}:{line} {n}" for f, line, n in found if (f, n) not in UNGUARDED_OK]
    assert not bad, f"unguarded writes (use thor2exp.runinfo.atomic_write_* or errors.disk_full_as_error): {bad}"


def test_a_streamed_predictions_file_keeps_whole_lines(tmp_path):
    from thor2exp.robot.app import append_line

    path = tmp_path / "predictions.jsonl"
    with open(path, "wb", buffering=0) as out:
        append_line(out, b'{"frame_id": "a"}\n', path)

        class Full:
            def __init__(self, f):
                self.f = f

            def tell(self):
                return self.f.tell()

            def truncate(self, n):
                return self.f.truncate(n)

            def write(self, data):
                if len(data) > 4:
                    return self.f.write(bytes(data[:4]))  # a short raw write ...
                raise OSError(errno.ENOSPC, "No space left on device")  # ... then the reason

        with pytest.raises(DiskFullError) as ei:
            append_line(Full(out), b'{"frame_id": "b"}\n', path)
    assert ei.value.path == str(path) and path.read_bytes() == b'{"frame_id": "a"}\n'


def test_a_full_ram_folder_sends_the_frame_pickled_instead(tmp_path, small_disk):
    """The describer ships frames to its workers through a RAM file; a full /dev/shm must not fail the run."""
    from thor2exp import describer
    from thor2exp.camera import Intrinsics
    from thor2exp.data.frames import Frame

    shm = small_disk(16, "shm")
    frame = Frame(rgb=np.zeros((120, 160, 3), np.uint8), depth_m=np.ones((120, 160), np.float32),
                  labels=np.zeros((120, 160), np.int32), intrinsics=Intrinsics.from_hfov(160, 120, 60.0),
                  instances={}, frame_id="a/0")
    shipped = describer._ship_frame(frame, str(shm))  # 57,600 + 76,800 + 76,800 bytes > 16 KiB
    assert shipped is frame and os.listdir(shm) == []
    (tmp_path / "roomy").mkdir()
    roomy = describer._ship_frame(frame, str(tmp_path / "roomy"))  # the normal path, for contrast
    assert roomy is not frame and len(os.listdir(tmp_path / "roomy")) == 1
    np.testing.assert_array_equal(describer._receive_frame(roomy).depth_m, frame.depth_m)


def test_thor2_aggregate_names_its_out_folder(tmp_path, monkeypatch, capsys):
    from thor2exp.experiments import aggregate

    monkeypatch.setattr(aggregate, "collect", lambda d: [])
    monkeypatch.setattr(aggregate, "build_table", lambda runs: None)

    def full(table, out, plot=True):
        with disk_full_as_error(Path(out) / "table.png"):
            raise SHORT

    monkeypatch.setattr(aggregate, "write_table", full)
    assert aggregate.main([str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == (f"thor2-aggregate: disk full while writing {tmp_path / 'table.png'}: "
                                               f"free space or point --out elsewhere")
