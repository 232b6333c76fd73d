"""The four console scripts as a user runs them: subprocesses, Hydra multirun, SIGINT / SIGTERM, bad input, another
working folder, and an installed wheel outside the checkout (docs/ARCHITECTURE.md, "Apps")."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from fabricate import make_synthetic_library
from thor2exp.testing.color import SMALL_PARAMS, small_network

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
_FUNCS = {"thor2-colornet": "colornet", "thor2-render": "render", "thor2-prepare": "prepare", "thor2-main": "main"}

TINY_VIEWS = ["render.objects.include=[can_red,mug_blue]", "render.views.width=120", "render.views.height=90",
              "render.views.azimuth_step_deg=120", "render.views.polar_start_deg=50",
              "render.views.polar_stop_deg=130", "render.views.polar_step_deg=80"]
TINY_SCENES = ["render@render.scenes=scenes_small", "render.scenes.environments=[lounge]", "render.scenes.levels=[2]",
               "render.scenes.frames_per_video=1", "render.scenes.placement.n_objects=[3,3]"]


def app(name: str) -> list[str]:
    """The console script of the venv running the tests (as a user calls it), else the same entry point."""
    script = BIN / name
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-c", f"import sys; sys.argv[0] = {name!r}; from thor2exp.cli import {_FUNCS[name]}; "
                                  f"{_FUNCS[name]}()"]


def child_env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), *filter(None, [env.get("PYTHONPATH")])])
    env["THOR2EXP_OUTPUTS"] = str(tmp_path / "outputs")
    env["OMP_NUM_THREADS"] = "1"
    env.pop("THOR2EXP_VERBOSE", None)
    env.update(extra)
    return env


def run(name: str, args: list[str], tmp_path: Path, cwd: Path | None = None, timeout: float = 300,
        **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([*app(name), *args], cwd=cwd or tmp_path, env=child_env(tmp_path, **env),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """A descriptor cache folder that already holds the small (8^3) colour network in <cache>/colornet."""
    root = tmp_path_factory.mktemp("cli_cache")
    small_network(root / "colornet")
    return root


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli_views") / "views"
    make_synthetic_library(root, azimuths=(0, 90, 180, 270), polars=(40, 140), size=(100, 75))
    return root


def _sweep_jobs(outputs: Path, config_name: str) -> list[Path]:
    (sweep,) = (outputs / f"{config_name}_multirun").iterdir()
    return sorted(p for p in sweep.iterdir() if p.is_dir())


# ---- Hydra multirun ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, config_name, args", [
    ("thor2-colornet", "colornet_app", ["colornet=grid8", "plot=true,false"]),
    ("thor2-prepare", "prepare_app", ["~colornet", "verify=checksum,size"]),
    ("thor2-render", "render_app", ["job=views,scenes", *TINY_VIEWS, *TINY_SCENES, "contact.tile_width=64"]),
    ("thor2-main", "main", ["colornet=grid8", "contact.n_views=1,2", "contact.n_scenes=1", "workers=1",
                            "contact.tile_width=64", *TINY_VIEWS, *TINY_SCENES]),
])
def test_multirun_of_every_app(name, config_name, args, cache, views, tmp_path):
    common = {"thor2-colornet": [f"cache_dir={cache / 'colornet'}"],
              "thor2-prepare": [f"dataset.root={views}", f"cache_dir={cache}"],
              "thor2-render": ["views_root=data/views", "scenes_root=data/scenes"],
              "thor2-main": ["data_root=data", f"cache_dir={cache}"]}[name]
    r = run(name, ["-m", *common, *args, "progress=false"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    jobs = _sweep_jobs(tmp_path / "outputs", config_name)
    assert [j.name for j in jobs] == ["0", "1"]  # one folder per job, never shared
    overrides = []
    for j in jobs:
        info = json.loads((j / "run_info.json").read_text())
        overrides.append((j / ".hydra" / "overrides.yaml").read_text())
        assert info["config"] is not None
    assert overrides[0] != overrides[1]
    assert "Traceback" not in r.stderr
    if name == "thor2-render":  # the render app prints a summary like the others
        assert r.stdout.count("thor2-render summary") == 2
        assert str(tmp_path / "data" / "views") in r.stdout and str(tmp_path / "data" / "scenes") in r.stdout
        assert f"run folder   {jobs[0]}" in r.stdout and f"run folder   {jobs[1]}" in r.stdout


def test_render_prints_a_summary(tmp_path):
    r = run("thor2-render", ["job=views", *TINY_VIEWS, "views_root=lib", "progress=false", "contact.tile_width=64"],
            tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    out = r.stdout
    assert "thor2-render summary" in out and "objects      2 (can_red, mug_blue)" in out
    assert "views        12 views of 2 objects: rendered 12, already there 0" in out and str(tmp_path / "lib") in out
    assert "run folder" in out and "seconds" in out
    again = run("thor2-render", ["job=views", *TINY_VIEWS, "views_root=lib", "progress=false",
                                 "contact.tile_width=64"], tmp_path)
    assert "rendered 0, already there 12" in again.stdout


# ---- messages ------------------------------------------------------------------------------------------------


def _one_error(r: subprocess.CompletedProcess, name: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr and "HYDRA_FULL_ERROR" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith(f"{name}: ")]
    assert len(lines) == 2 and "THOR2EXP_VERBOSE=1" in lines[1], r.stderr
    return lines[0]


def test_cache_dir_that_is_a_file_fails_before_any_work(tmp_path):
    (tmp_path / "afile").write_text("x")
    t0 = time.perf_counter()
    r = run("thor2-colornet", ["colornet=grid8", "cache_dir=afile", "progress=false"], tmp_path)
    line = _one_error(r, "thor2-colornet")
    assert f"cache_dir={tmp_path / 'afile'}: is a file, not a folder" in line
    assert "FileExistsError" not in r.stderr and "colour network" not in r.stdout  # nothing was built
    assert time.perf_counter() - t0 < 60
    r = run("thor2-prepare", [f"dataset.root={tmp_path}", "cache_dir=afile/sub"], tmp_path)
    assert "lies below the file" in _one_error(r, "thor2-prepare")


def test_unset_manifest_names_the_key(tmp_path):
    r = run("thor2-render", ["job=views", "render/objects=user_meshes"], tmp_path)
    line = _one_error(r, "thor2-render")
    assert "render.objects.manifest: no value set" in line and "???" not in line
    assert "render.objects.manifest=" in line  # how to set it


def test_integer_keys_say_what_they_are(tmp_path):
    r = run("thor2-render", ["job=views", "render.views.width=ten"], tmp_path)
    line = _one_error(r, "thor2-render")
    assert "render.views.width='ten'" in line and "pixels" in line and "degrees" not in line
    r = run("thor2-render", ["job=views", "render.views.azimuth_step_deg=2.5"], tmp_path)
    assert "degrees" in _one_error(r, "thor2-render")


def test_view_library_mismatch_names_views_root(tmp_path):
    ok = run("thor2-render", ["job=views", *TINY_VIEWS, "views_root=lib", "progress=false", "contact.n_views=0"],
             tmp_path)
    assert ok.returncode == 0, ok.stderr[-3000:]
    r = run("thor2-render", ["job=views", *TINY_VIEWS, "render.views.width=100", "views_root=lib",
                             "progress=false"], tmp_path)
    line = _one_error(r, "thor2-render")
    assert "views_root=" in line and "out_root" not in line


def test_error_goes_into_the_log_and_verbose_shows_the_traceback(tmp_path):
    r = run("thor2-prepare", ["dataset.root=missing", "~colornet"], tmp_path)
    line = _one_error(r, "thor2-prepare")
    assert f"{tmp_path / 'missing'}: synthetic view library folder is missing" in line
    logs = list((tmp_path / "outputs" / "prepare_app").glob("*/thor2-prepare.log"))
    assert len(logs) == 1 and "synthetic view library folder is missing" in logs[0].read_text()
    assert "Traceback" in logs[0].read_text()  # the log keeps the details
    v = run("thor2-prepare", ["dataset.root=missing", "~colornet"], tmp_path, THOR2EXP_VERBOSE="1")
    assert v.returncode == 2 and "Traceback" in v.stderr and "DatasetError" in v.stderr


def test_every_app_applies_one_workers_rule(tmp_path, cache):
    for name, extra in (("thor2-colornet", ["colornet=grid8", f"cache_dir={cache / 'colornet'}"]),
                        ("thor2-render", ["job=views"]), ("thor2-prepare", ["dataset.root=x"]),
                        ("thor2-main", [])):
        r = run(name, [*extra, "workers=0"], tmp_path)
        assert "workers=0: must be an integer >= 1, or -1 for one per CPU core" in _one_error(r, name), name


@pytest.mark.slow  # ~11 s: two colour-network builds as subprocesses (CI runs it)
def test_colornet_rebuild_warning_does_not_contradict_itself(tmp_path):
    from thor2exp.color import get_or_build
    from thor2exp.color.network import params_key

    small_network(tmp_path)
    (tmp_path / params_key(SMALL_PARAMS) / "meta.json").write_text("{not json")
    with pytest.warns(UserWarning) as rec:
        get_or_build(SMALL_PARAMS, tmp_path)
    msg = str(rec[0].message)
    assert "rebuilding it" in msg and "delete the folder" not in msg


# ---- paths ---------------------------------------------------------------------------------------------------


def test_relative_paths_are_relative_to_the_working_folder(tmp_path):
    from thor2exp.render.procedural import procedural_objects, write_object_set

    work = tmp_path / "elsewhere"
    objs = [o for o in procedural_objects(0) if o.name == "can_red"]
    write_object_set(work / "meshes", objects=objs)
    r = run("thor2-render", ["job=views", "render/objects=user_meshes", "render.objects.manifest=meshes/manifest.yaml",
                             "views_root=lib", *TINY_VIEWS[1:], "progress=false", "contact.n_views=0"],
            tmp_path, cwd=work)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (work / "lib" / "views" / "can_red" / "COMPLETE").is_file()
    summary = json.loads(next((tmp_path / "outputs" / "render_app").glob("*/render_summary.json")).read_text())
    assert summary["objects"] == ["can_red"] and summary["views"]["root"] == str(work / "lib")


# ---- SIGTERM / SIGINT ----------------------------------------------------------------------------------------


def _wait_for_workers(proc: psutil.Process, n: int, timeout: float = 120) -> list[psutil.Process]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        kids = [k for k in proc.children(recursive=True) if "spawn_main" in " ".join(k.cmdline())]
        if len(kids) >= n:
            return proc.children(recursive=True)
        time.sleep(0.2)
    raise AssertionError(f"no {n} workers after {timeout} s")


def _stop(tmp_path: Path, name: str, args: list[str], sig: int, group: bool) -> tuple[int, str, str, list]:
    """Start the app, wait until its pool runs, signal it (or its whole process group, as Ctrl-C in a terminal
    does), and return (exit status, stdout, stderr, the processes it had started that are still alive)."""
    p = subprocess.Popen([*app(name), *args], cwd=tmp_path, env=child_env(tmp_path), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        kids = _wait_for_workers(psutil.Process(p.pid), 2)
        if group:  # a terminal's Ctrl-C reaches every worker too: they start with SIGINT blocked
            for k in kids:
                if "spawn_main" in " ".join(k.cmdline()):
                    mask = next(ln for ln in Path(f"/proc/{k.pid}/status").read_text().splitlines()
                                if ln.startswith("SigBlk:"))
                    assert int(mask.split()[1], 16) & (1 << (signal.SIGINT - 1)), f"worker {k.pid}: {mask}"
        time.sleep(0.5)
        if group:
            os.killpg(p.pid, sig)
        else:
            p.send_signal(sig)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    gone, alive = psutil.wait_procs(kids, timeout=10)
    return p.returncode, out, err, alive


@pytest.fixture(scope="module")
def big_views(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli_big") / "views"
    make_synthetic_library(root, azimuths=tuple(range(0, 360, 10)), polars=(40, 60, 90, 120, 140), size=(100, 75))
    return root


# SIGTERM of an app with workers stays in the default suite through thor2-main and thor2-render (below); this
# app's SIGTERM variant (~17 s) runs with -m slow.
@pytest.mark.parametrize("sig, group, code", [pytest.param(signal.SIGTERM, False, 143, marks=pytest.mark.slow),
                                              (signal.SIGINT, True, 130)])
def test_prepare_stops_its_workers_on_a_signal(big_views, tmp_path, sig, group, code):
    args = [f"dataset.root={big_views}", "cache_dir=cache", "~colornet", "workers=2", "progress=false"]
    rc, out, err, alive = _stop(tmp_path, "thor2-prepare", args, sig, group)
    assert rc == code, err[-3000:]
    assert alive == [], f"processes survived the run: {alive}"
    assert "Traceback" not in err, err[-6000:]
    lines = [ln for ln in err.splitlines() if ln.startswith("thor2-prepare: stopped by")]
    assert len(lines) == 1 and f"stopped by {signal.Signals(sig).name}" in lines[0]
    assert f"cache_dir={tmp_path / 'cache'}" in lines[0] and "run the same command again" in lines[0]
    # The cache is consistent: a rerun resumes and completes, reusing whatever was finished.
    r = run("thor2-prepare", args, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    (summary,) = [json.loads(p.read_text())
                  for p in (tmp_path / "outputs" / "prepare_app").glob("*/prepare_summary.json")]
    assert summary["complete"] and summary["descriptors"] > 1000
    assert summary["units"]["computed"] + summary["units"]["reused"] == summary["units"]["total"] == 10


def test_render_stops_its_workers_on_sigterm(tmp_path):
    args = ["job=views", "render.objects.include=[can_red,mug_blue,can_blue,mug_red]", "render.views.width=200",
            "render.views.height=150", "render.views.azimuth_step_deg=10", "render.views.polar_step_deg=20",
            "views_root=lib", "workers=2", "progress=false"]
    rc, out, err, alive = _stop(tmp_path, "thor2-render", args, signal.SIGTERM, False)
    assert rc == 143, err[-3000:]
    assert alive == [], f"processes survived the run: {alive}"
    assert "Traceback" not in err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("thor2-render: stopped by SIGTERM")]
    assert f"views_root={tmp_path / 'lib'}" in line


# ---- an installed wheel ----------------------------------------------------------------------------------------


def test_wheel_ships_the_configs_and_runs_outside_the_checkout(tmp_path, cache):
    """Build the wheel (no downloads: no build isolation, no dependencies), install it into a scratch venv that
    borrows this venv's libraries, and run an app from another folder with no source tree on the path."""
    import shutil
    import sysconfig
    import zipfile

    src = tmp_path / "src_copy"  # a copy, so the build leaves no build/ or egg-info in the checkout
    src.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(REPO / "conf", src / "conf", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(REPO / "src", src / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    env = child_env(tmp_path)
    env.pop("PYTHONPATH")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
                    "-w", str(tmp_path / "dist"), str(src)], check=True, env=env, capture_output=True, timeout=300)
    (whl,) = (tmp_path / "dist").glob("thor2exp-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    assert "thor2exp/conf/main.yaml" in names and "thor2exp/conf/paths/default.yaml" in names
    assert {"thor2exp/experiments/pipeline.py", "thor2exp/robot/recognize.py", "thor2exp/geometry/crops.py",
            "thor2exp/recognize.py"} <= set(names)  # every package of the house, and the Recognizer shim

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    vpy = venv / "bin" / "python"
    purelib = subprocess.run([str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True, env=env).stdout.strip()
    # this venv's third-party libraries, as a plain path entry (its .pth files, e.g. an editable thor2exp, are
    # not processed from there), behind the scratch venv's own site-packages
    Path(purelib, "zz_borrowed.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(vpy), "install", "--no-deps", "--no-index", "-q",
                    str(whl)], check=True, env=env, capture_output=True, timeout=300)

    work = tmp_path / "elsewhere"
    work.mkdir()
    where = subprocess.run([str(vpy), "-c", "import thor2exp, thor2exp.config as c; "
                                            "print(thor2exp.__file__); print(c.config_search_path())"],
                           cwd=work, env=env, capture_output=True, text=True, check=True).stdout.split()
    assert where[0].startswith(purelib) and where[1] == "pkg://thor2exp.conf"
    r = subprocess.run([str(venv / "bin" / "thor2-colornet"), "colornet=grid8", f"cache_dir={cache / 'colornet'}",
                        "progress=false", "plot=false"], cwd=work, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"colour network {small_network(cache / 'colornet').key}" in r.stdout and "loaded" in r.stdout
    assert list((tmp_path / "outputs" / "colornet_app").glob("*/summary.json"))


def test_main_stops_its_workers_on_sigterm(tmp_path, cache):
    args = ["colornet=grid8", f"cache_dir={cache}", "data_root=data", "workers=2", "progress=false",
            "render.objects.include=[can_red,mug_blue,can_blue,mug_red]", "render.views.width=200",
            "render.views.height=150", "render.views.azimuth_step_deg=10", "render.views.polar_step_deg=20"]
    rc, out, err, alive = _stop(tmp_path, "thor2-main", args, signal.SIGTERM, False)
    assert rc == 143, err[-3000:]
    assert alive == [], f"processes survived the run: {alive}"
    assert "Traceback" not in err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("thor2-main: stopped by SIGTERM")]
    assert f"data_root={tmp_path / 'data'}" in line and f"cache_dir={cache}" in line


def test_colornet_stops_on_ctrl_c(tmp_path):
    """No pool here: the build itself is interrupted, and nothing half-written is left in the cache."""
    p = subprocess.Popen([*app("thor2-colornet"), "colornet=grid16", "cache_dir=cn", "progress=false"],
                         cwd=tmp_path, env=child_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and p.poll() is None:
            logs = list((tmp_path / "outputs" / "colornet_app").glob("*/thor2-colornet.log"))
            if logs and "colornet: grid 16^3" in logs[0].read_text():
                break
            time.sleep(0.2)
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("thor2-colornet: stopped by SIGINT")]
    assert f"cache_dir={tmp_path / 'cn'}" in line
    assert not any((tmp_path / "cn").rglob("meta.json"))
