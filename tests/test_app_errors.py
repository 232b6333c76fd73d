"""What every console script does with errors Hydra raises before the app runs (an unknown config group option, a
misspelt key, an override that does not parse, another app's experiment): one line, exit status 2, no traceback.
Each app's log file is named after it (``hydra.job.name``), as the README says; a joblib sweep prints no Hydra
deprecation boilerplate."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from thor2exp import cli

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def console_scripts() -> dict[str, str]:
    """script name -> function name in thor2exp.cli (pyproject.toml's [project.scripts])."""
    text = (REPO / "pyproject.toml").read_text().split("[project.scripts]", 1)[1].split("\n[", 1)[0]
    rows = [ln.split("=", 1) for ln in text.splitlines() if "=" in ln and not ln.lstrip().startswith("#")]
    return {k.strip(): v.strip().strip('"').split(":")[1] for k, v in rows}


def hydra_apps() -> dict[str, str]:
    """script name -> its Hydra config name, read from the decorators in cli.py."""
    out = {}
    for node in ast.parse((REPO / "src" / "thor2exp" / "cli.py").read_text()).body:
        if not isinstance(node, ast.FunctionDef):
            continue
        app = cfg = None
        for d in node.decorator_list:
            if isinstance(d, ast.Call) and getattr(d.func, "id", None) == "hydra_app":
                app = d.args[0].value
            if isinstance(d, ast.Call) and getattr(d.func, "attr", None) == "main":
                cfg = next(k.value.value for k in d.keywords if k.arg == "config_name")
        if cfg is not None:
            assert app is not None, f"cli.{node.name}: a @hydra.main entry point without @hydra_app"
            out[app] = cfg
    return out


def test_every_hydra_console_script_is_wrapped():
    scripts, apps = console_scripts(), hydra_apps()
    assert set(apps) == set(scripts) - {"thor2-aggregate", "thor2-cache", "thor2-fusion-study"}  # argparse apps
    for name in apps:
        assert getattr(getattr(cli, scripts[name]), "app_name", None) == name


@pytest.mark.parametrize("app", sorted(hydra_apps()))
def test_each_apps_log_file_is_named_after_it(app):
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose(hydra_apps()[app], return_hydra_config=True)
    assert cfg.hydra.job.name == app  # <run folder>/<app>.log, not Hydra's default cli.log


def _popen(app: str, args: list[str], tmp_path: Path) -> subprocess.Popen:
    script = BIN / app
    cmd = [str(script)] if script.is_file() else [sys.executable, "-c", f"import sys; sys.argv[0] = {app!r}; "
                                                   f"from thor2exp.cli import {console_scripts()[app]} as f; f()"]
    env = dict(os.environ, OMP_NUM_THREADS="1", THOR2EXP_OUTPUTS=str(tmp_path / "outputs"),
               PYTHONPATH=os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")]))
    for k in ("THOR2EXP_VERBOSE", "HYDRA_FULL_ERROR"):
        env.pop(k, None)
    return subprocess.Popen([*cmd, *args], cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


RUN_CASES = {
    "unknown experiment": (["experiment=nope"], "thor2-run: config error: experiment=nope: no such option (no "
                                                "conf/experiment/nope.yaml); choose one of custom, demo, demo_quick, "
                                                "ocid_table1, smoke, uwis_table2"),
    "misspelt key": (["experimnt=smoke"], "thor2-run: config error: experimnt: no such key in the config "
                                          "(misspelt? a new key is added with +experimnt=smoke)"),
    "bad override": (["seed=[1"], "thor2-run: config error: cannot parse the override seed=[1: no viable "
                                  "alternative at input '[1' (syntax: "
                                  "https://hydra.cc/docs/1.2/advanced/override_grammar/basic)"),
    "vit experiment": (["experiment=vit_demo"], "thor2-run: config error: experiment=vit_demo is a thor2-vit "
                                                "experiment: run `thor2-vit experiment=vit_demo`; thor2-run's "
                                                "experiments are custom, demo, demo_quick, ocid_table1, smoke, uwis_table2 "
                                                "(conf/experiment/)"),
    "vit experiment in a sweep": (["-m", "experiment=smoke,vit_synthetic"], "thor2-run: config error: "
                                  "experiment=vit_synthetic is a thor2-vit experiment"),
    "unknown launcher": (["hydra/launcher=nope"], "thor2-run: config error: hydra/launcher=nope: no such option (no "
                                                  "conf/hydra/launcher/nope.yaml); choose one of basic, joblib, "
                                                  "submitit_local, submitit_slurm"),
}


def test_hydra_errors_exit_2_with_one_line_in_every_app(tmp_path):
    """Subprocesses, all started at once: thor2-run's cases, a misspelt key in every Hydra app, and thor2-vit given
    a thor2-run experiment."""
    procs = {f"thor2-run: {k}": (_popen("thor2-run", args, tmp_path), want) for k, (args, want) in RUN_CASES.items()}
    for app in sorted(hydra_apps()):
        procs[f"{app}: misspelt key"] = (_popen(app, ["nosuchkey=1"], tmp_path),
                                         f"{app}: config error: nosuchkey: no such key in the config (misspelt? a new "
                                         f"key is added with +nosuchkey=1)")
    procs["thor2-vit: run experiment"] = (_popen("thor2-vit", ["experiment=smoke"], tmp_path),
                                          "thor2-vit: config error: experiment=smoke is a thor2-run experiment: run "
                                          "`thor2-run experiment=smoke`; thor2-vit's experiments are vit_demo, "
                                          "vit_real100, vit_real20, vit_synthetic (conf/experiment/)")
    for case, (p, want) in procs.items():
        out, err = p.communicate(timeout=300)
        lines = err.strip().splitlines()
        assert p.returncode == 2, (case, p.returncode, err[-2000:])
        assert len(lines) == 1 and lines[0].startswith(want), (case, err[-2000:])
        assert "Traceback" not in err and not out.strip(), case
    assert not (tmp_path / "outputs").exists()  # nothing ran: no run folder was made


def test_a_users_hydra_full_error_keeps_hydras_own_report(tmp_path):
    env_full = dict(HYDRA_FULL_ERROR="1")
    script = BIN / "thor2-run"
    cmd = [str(script)] if script.is_file() else [sys.executable, "-c", "from thor2exp.cli import run; run()"]
    r = subprocess.run([*cmd, "experimnt=smoke"], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, **env_full, THOR2EXP_OUTPUTS=str(tmp_path / "o"),
                                PYTHONPATH=os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")])))
    assert r.returncode == 1 and "Traceback" in r.stderr and "ConfigCompositionException" in r.stderr


def test_hydra_error_lines():
    from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException

    e = MissingConfigException("In 'run': Could not find 'experiment/x'", "experiment/x",
                               ["demo", "smoke", "vit_demo"])
    assert cli.hydra_error_line(e, "thor2-run") == "experiment=x: no such option (no conf/experiment/x.yaml); " \
                                                   "choose one of demo, smoke"
    assert "vit_demo" in cli.hydra_error_line(e, "thor2-colornet")
    e = OverrideParseException("a=[", "mismatched input\nSee https://...")
    assert cli.hydra_error_line(e, "thor2-run").startswith("cannot parse the override a=[: mismatched input (syntax:")
    e = ConfigCompositionException("Could not delete from config. 'nope' does not exist.")
    assert cli.hydra_error_line(e, "thor2-run") == "Could not delete from config. 'nope' does not exist."


def test_a_joblib_sweep_prints_no_configstore_warning(tmp_path):
    """Our conf/hydra/launcher/joblib.yaml replaces the plugin's config of that name; Hydra's schema-matching
    deprecation warning (5 copies: 3 in the main process, one per worker) is filtered where the apps start."""
    from fabricate import make_synthetic_library

    views = tmp_path / "views"
    make_synthetic_library(views, azimuths=(0, 180), polars=(90,), size=(60, 45))
    p = _popen("thor2-prepare", ["-m", "hydra/launcher=joblib", f"dataset.root={views}", f"cache_dir={tmp_path / 'c'}",
                                 "~colornet", "progress=false", "verify=checksum,full"], tmp_path)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-3000:]
    assert out.count("thor2-prepare summary") == 2 and "Joblib.Parallel" in err + out
    assert "ConfigStore schema" not in err + out and "automatic_schema_matching" not in err + out, err[-3000:]


def _wait_until_caught(p: subprocess.Popen, signum: int, timeout: float = 60.0) -> None:
    """Until the process ``p`` has a handler for ``signum`` (Linux: the SigCgt mask of /proc/<pid>/status)."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end and p.poll() is None:
        status = Path(f"/proc/{p.pid}/status").read_text()
        mask = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("SigCgt:")), 16)
        if mask >> (int(signum) - 1) & 1:
            return
        time.sleep(0.01)
    raise AssertionError(f"no handler for signal {signum} in {p.args[0]} after {timeout} s (exit {p.poll()})")


@pytest.mark.parametrize("sig, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_while_the_app_starts_is_one_line_not_a_traceback(tmp_path, sig, code):
    """Ctrl-C / SIGTERM while Hydra composes and the app imports torch / Lightning (the first seconds of every
    thor2-train): exit 130 / 143 with one line, as later in the run; before, a Ctrl-C there printed ~80 lines of
    import traceback. Sent at several moments; a late one may meet the app's own runner, whose line is the same
    kind."""
    import signal
    import time

    from fabricate import make_synthetic_library

    views = tmp_path / "views"
    make_synthetic_library(views, azimuths=(0, 90, 180, 270), polars=(40, 140), size=(100, 75))
    for delay in (0.0, 0.6, 1.2, 2.0):
        p = _popen("thor2-train", [f"dataset.root={views}", f"cache_dir={tmp_path / 'cache'}", "family=m1",
                                   "colornet=grid8", "progress=false", f"library_dir={tmp_path / 'lib'}",
                                   "train.epochs=1000"], tmp_path)
        # the moments count from when the console script's handlers are in (Python imports thor2exp.cli and Hydra
        # first: ~0.2 s here, longer on a loaded machine, a window docs/ARCHITECTURE.md names)
        _wait_until_caught(p, signal.SIGTERM)
        time.sleep(delay)
        p.send_signal(getattr(signal, sig))
        try:
            out, err = p.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
            raise AssertionError(f"{sig} {delay} s after the handlers were in: still running 120 s later; "
                                 f"stderr: {err[-3000:]}") from None
        lines = err.strip().splitlines()
        assert p.returncode == code, (delay, p.returncode, err[-3000:])
        assert len(lines) == 1 and lines[0].startswith(f"thor2-train: stopped by {sig} "), (delay, err[-3000:])
        assert "to resume, run the same command again" in lines[0] and "Traceback" not in err


def test_an_error_that_a_start_up_signal_caused_in_the_app_function_is_the_stop(tmp_path):
    """A signal that interrupts the app function's imports (before its runner installs the run's handler) can come
    out as another error, an ImportError of a half-initialised module; Hydra would report that with "Error
    executing job with overrides: ..." before our line. As a subprocess, with Hydra and the console-script
    wrappers of thor2exp.cli, the signal raised at a fixed point: exit 130, one line (fails without
    cli.stoppable_task)."""
    script = tmp_path / "app.py"
    script.write_text(
        "import signal\n"
        "import hydra\n"
        "from thor2exp import cli\n"
        "from thor2exp.interrupt import Interrupted\n"
        "@cli.hydra_app('thor2-demo')\n"
        "@hydra.main(config_path=None, version_base='1.3')\n"
        "@cli.stoppable_task\n"
        "def app(cfg):\n"
        "    try:\n"
        "        signal.raise_signal(signal.SIGINT)\n"
        "    except Interrupted:\n"
        "        raise ImportError('cannot import name x from partially initialized module y')\n"
        "    raise AssertionError('the signal was not taken')\n"
        "app()\n")
    p = subprocess.run([sys.executable, str(script), f"hydra.run.dir={tmp_path / 'run'}"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 130, p.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("thor2-demo: stopped by SIGINT while starting a job"), p.stderr


def test_an_error_without_a_start_up_signal_stays_what_it_is():
    """stoppable_task changes nothing when no signal came: the app's own error reaches Hydra's handling."""
    from thor2exp.interrupt import startup_signal_seen, startup_signals

    def failing(cfg):
        raise ImportError("a real one")

    assert startup_signal_seen() is None
    with startup_signals() as state:
        assert startup_signal_seen() is None and state["seen"] is None
        with pytest.raises(ImportError, match="a real one"):
            cli.stoppable_task(failing)(None)
    assert startup_signal_seen() is None
