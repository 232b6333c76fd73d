"""Thin Hydra entry points, one per verb. Each wrapper only resolves the config and calls a plain function
that tests can call in-process (``thor2exp.<stage>.app.run_*``); what every app shares lives here:

* **Configs**: from a source checkout (editable install, or ``PYTHONPATH=src``) the checkout's top-level ``conf/``;
  from an installed wheel the same files shipped as the package ``thor2exp.conf`` (Hydra search path
  ``pkg://thor2exp.conf``; ``setup.py`` maps ``conf/`` to it).
* **Errors**: a :class:`~thor2exp.errors.Thor2Error` (``ConfigError``, ``DatasetError``, ``CacheError``) prints one
  line (``<app>: error: <message>``) plus a hint line, goes into the run's log file with its traceback, and exits
  with status 2. The traceback is printed too when the environment sets ``THOR2EXP_VERBOSE=1``.
* **Signals**: SIGTERM / SIGINT stop the worker pools (:mod:`thor2exp.interrupt`), keep what is finished, print one
  line saying what was kept and how to resume, and exit with 143 / 130; no traceback.
* **Full disks**: a :class:`~thor2exp.errors.DiskFullError` from the shared writers, or any ``OSError`` with
  ``ENOSPC`` / ``EDQUOT``, prints ``disk full while writing <path>: free space or point <key> elsewhere`` (``<key>``:
  the config key whose folder holds the path, e.g. ``cache_dir``, ``paths.output_root``) and exits with status 2.
* **Hydra's own errors** (an unknown config group option, a misspelt key, an override that does not parse, raised
  before the app function runs) print one line and exit with status 2 too (:func:`hydra_app`).
"""

from __future__ import annotations

import functools
import logging
import os
import shlex
import sys
import time
import traceback
import warnings
from pathlib import Path
from typing import Any, Callable

import hydra
from omegaconf import DictConfig, OmegaConf

from .config import config_dir, config_search_path
from .errors import CacheError, ConfigError, DatasetError, DiskFullError, Thor2Error, is_disk_full
from .interrupt import Interrupted, handle_signals, startup_signal_seen, startup_signals

#: ``THOR2EXP_VERBOSE=1``: print the traceback of a typed error, not only its message.
VERBOSE_ENV = "THOR2EXP_VERBOSE"
#: Exit status of a typed error (a bad config or a bad input), as ``argparse`` uses for usage errors.
EXIT_ERROR = 2


CONF_PATH = config_search_path()

# Our conf/hydra/launcher/{joblib,submitit_*}.yaml replace the plugins' configs of the same names on purpose (our
# defaults); Hydra warns about that once per call site and once in every joblib / submitit worker. The filter is
# installed here, at import, because the workers import this module (to unpickle the task function) before Hydra
# composes their config.
warnings.filterwarnings("ignore", message=r"\s*'hydra/launcher/[^']*' is validated against ConfigStore schema",
                        category=UserWarning)


def _run_dir() -> Path:
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)


def _verbose() -> bool:
    return os.environ.get(VERBOSE_ENV, "").strip().lower() not in ("", "0", "false", "no")


def _log_files() -> list[str]:
    return [h.baseFilename for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]


def _to_log_file(level: int, message: str, exc: BaseException | None = None) -> None:
    """Write one record into the run's log file(s) only (the console gets our own short line)."""
    record = logging.LogRecord("thor2exp", level, __file__, 0, message, None,
                               None if exc is None else (type(exc), exc, exc.__traceback__))
    for h in logging.getLogger().handlers:
        if isinstance(h, logging.FileHandler):
            h.handle(record)


def resolve_config(cfg: DictConfig) -> None:
    """Resolve every value once, so an unset ``???`` or a broken interpolation fails as a ConfigError naming
    the key, before any work."""
    from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

    try:
        OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    except MissingMandatoryValue as e:
        key = e.full_key
        raise ConfigError(f"{key}: no value set; give it on the command line, "
                          f"e.g. {key}=<value>") from None
    except OmegaConfBaseException as e:
        raise ConfigError(f"{getattr(e, 'full_key', '') or 'config'}: {getattr(e, 'msg', e)}") from None


def _kept(cfg: DictConfig, keys: tuple[str, ...]) -> str:
    out = []
    for k in keys:
        v = OmegaConf.select(cfg, k, throw_on_missing=False, throw_on_resolution_failure=False)
        if v not in (None, "", "???"):
            out.append(f"{k}={os.path.abspath(str(v))}")
    return ", ".join(out) or "nothing"


def _inside(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def disk_full_key(cfg: Any, path: str, run_dir: Path | None = None) -> str | None:
    """The config key whose folder holds ``path`` (the longest matching folder; of equal ones the shortest key,
    ``cache_dir`` before ``paths.cache_dir``), ``hydra.run.dir`` when only the run folder holds it, else None."""
    try:
        plain = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    except Exception:  # an unresolvable config: no key to name
        plain = {}
    targets = {os.path.abspath(path), os.path.realpath(path)}
    best: tuple[tuple[int, int], str] | None = None
    stack: list[tuple[str, Any]] = [("", plain)]
    while stack:
        prefix, node = stack.pop()
        if isinstance(node, dict):
            stack += [(f"{prefix}{k}.", v) for k, v in node.items() if isinstance(k, str)]
        elif isinstance(node, str) and node.strip() and "://" not in node and prefix:
            key = prefix[:-1]
            for root in {os.path.abspath(os.path.expanduser(node)), os.path.realpath(os.path.expanduser(node))}:
                if any(_inside(t, root) for t in targets):
                    score = (len(root), -key.count("."))
                    if best is None or score > best[0]:
                        best = (score, key)
    if best is not None:
        return best[1]
    if run_dir is not None and any(_inside(t, os.path.abspath(run_dir)) for t in targets):
        return "hydra.run.dir"
    return None


def _as_disk_full(e: BaseException, cfg: Any, run_dir: Path | None) -> DiskFullError:
    """A DiskFullError naming the config key, from a DiskFullError without one or a disk-full OSError."""
    if isinstance(e, DiskFullError):
        path = e.path
    else:
        path = getattr(e, "filename", None) or (str(run_dir) if run_dir is not None else "a file")
    key = getattr(e, "key", None) or disk_full_key(cfg, str(path), run_dir)
    out = DiskFullError(path, key)
    out.__cause__ = e
    return out


def run_app(name: str, run: Callable[[Any, Path], Any], cfg: DictConfig, kept_keys: tuple[str, ...],
            run_dir: Path | None = None) -> Any:
    """Run one app function with the shared error and signal handling (module docstring). Exits the process
    (``SystemExit``) with 2 on a typed error and 130 / 143 on SIGINT / SIGTERM."""
    run_dir = _run_dir() if run_dir is None else Path(run_dir)
    t0 = time.perf_counter()
    try:
        with handle_signals():
            resolve_config(cfg)
            return run(cfg, run_dir)
    except (Interrupted, KeyboardInterrupt) as e:
        import signal

        signum = e.signum if isinstance(e, Interrupted) else signal.SIGINT
        code = e.exit_code if isinstance(e, Interrupted) else 130
        kept = getattr(e, "kept", None) or _kept(cfg, kept_keys)  # the app's own account, when it gives one
        line = (f"{name}: stopped by {signal.Signals(signum).name} after {time.perf_counter() - t0:.1f} s; "
                f"finished work is kept ({kept}; run folder {run_dir}); "
                f"to resume, run the same command again: {shlex.join([name, *sys.argv[1:]])}")
        _to_log_file(logging.WARNING, line)
        sys.stdout.flush()
        print(line, file=sys.stderr, flush=True)
        sys.exit(code)
    except (Thor2Error, OSError) as e:
        if isinstance(e, OSError) and not is_disk_full(e):
            raise
        if is_disk_full(e):
            e = _as_disk_full(e, cfg, run_dir)
        kind = next((k for cls, k in ((DiskFullError, ""), (ConfigError, "config error"),
                                       (DatasetError, "input error"), (CacheError, "cache error"))
                     if isinstance(e, cls)), "error")  # subclasses too (a reader's FrameDecodeError: input error)
        _to_log_file(logging.ERROR, f"{kind or 'error'}: {e}", e)
        sys.stdout.flush()
        if _verbose():
            traceback.print_exception(type(e), e, e.__traceback__, file=sys.stderr)
        logs = _log_files()
        print(f"{name}: {kind}: {e}" if kind else f"{name}: {e}", file=sys.stderr)
        hint = [] if _verbose() else [f"the traceback: set {VERBOSE_ENV}=1"]
        hint += [f"log: {logs[0]}"] if logs else []
        if hint:
            print(f"{name}: ({'; '.join(hint)})", file=sys.stderr, flush=True)
        sys.exit(EXIT_ERROR)


#: Which experiments (conf/experiment/<name>.yaml) belong to which app: the ``vit_*`` ones are thor2-vit's.
APP_EXPERIMENTS: dict[str, Callable[[str], bool]] = {
    "thor2-run": lambda n: not n.startswith("vit_"),
    "thor2-vit": lambda n: n.startswith("vit_"),
}


def _experiments(app: str) -> list[str]:
    mine = APP_EXPERIMENTS[app]
    return sorted(p.stem for p in (config_dir() / "experiment").glob("*.yaml") if mine(p.stem))


def _foreign_experiment(app: str, argv: list[str]) -> str | None:
    """The one-line refusal of an ``experiment=<name>`` override (in ``argv``) that belongs to another app."""
    if app not in APP_EXPERIMENTS:
        return None
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    for arg in argv:
        if arg.startswith("-") or "experiment" not in arg:
            continue
        try:
            ov = parser.parse_overrides([arg])[0]
            if ov.key_or_group != "experiment" or ov.is_delete():
                continue
            names = list(ov.sweep_string_iterator()) if ov.is_sweep_override() else [ov.get_value_element_as_str()]
        except Exception:  # Hydra reports unparsable overrides itself
            continue
        for n in names:
            if n in ("null", "") or APP_EXPERIMENTS[app](n):
                continue
            owner = next((a for a, mine in APP_EXPERIMENTS.items() if a != app and mine(n)), None)
            where = f"a {owner} experiment: run `{owner} experiment={n}`" if owner else "not one of this app's"
            return (f"experiment={n} is {where}; {app}'s experiments are {', '.join(_experiments(app))} "
                    f"(conf/experiment/)")
    return None


def hydra_error_line(e: BaseException, app: str) -> str:
    """One line for an error Hydra raises while composing the config (before the app function runs)."""
    from hydra.errors import MissingConfigException, OverrideParseException

    if isinstance(e, OverrideParseException):
        first = str(e.message).splitlines()[0] if e.message else "syntax error"
        return (f"cannot parse the override {e.override}: {first} "
                f"(syntax: https://hydra.cc/docs/1.2/advanced/override_grammar/basic)")
    if isinstance(e, MissingConfigException) and e.missing_cfg_file and e.options is not None \
            and "/" in e.missing_cfg_file:
        group, _, option = e.missing_cfg_file.rpartition("/")
        options = [o for o in e.options if group != "experiment" or app not in APP_EXPERIMENTS
                   or APP_EXPERIMENTS[app](o)]
        return f"{group}={option}: no such option (no conf/{group}/{option}.yaml); choose one of {', '.join(options)}"
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    lines = [ln for ln in lines if not ln.startswith(("Config search path", "provider=", "Set the environment"))]
    text = " ".join(lines)
    if text.startswith("Could not override '") and "To append to your config use " in text:
        key = text.split("'")[1]
        new = text.split("To append to your config use ", 1)[1].split()[0]
        return f"{key}: no such key in the config (misspelt? a new key is added with {new})"
    return text or type(e).__name__


def _run_stoppable(name: str, entry: Callable[[], Any]) -> Any:
    """``entry()`` with :func:`~thor2exp.interrupt.startup_signals`: a SIGINT / SIGTERM outside the app's own
    runner (while Hydra composes the config, the app imports torch, or between the jobs of a sweep) prints one line
    and exits with 130 / 143, whatever exception the interrupted code ended in."""
    stopped: dict[str, int | None] = {"seen": None}
    try:
        with startup_signals() as stopped:
            result = entry()
            if stopped["seen"] is not None:  # taken, but library code swallowed its Interrupted
                raise Interrupted(stopped["seen"])
            return result
    except BaseException as e:
        import signal

        if isinstance(e, SystemExit) or not (stopped["seen"] is not None
                                             or isinstance(e, (Interrupted, KeyboardInterrupt))):
            raise
        signum = stopped["seen"] or (e.signum if isinstance(e, Interrupted) else signal.SIGINT)
        sys.stdout.flush()
        print(f"{name}: stopped by {signal.Signals(signum).name} while starting a job (none of its work had "
              f"begun; what earlier jobs finished is kept); to resume, run the same command again: "
              f"{shlex.join([name, *sys.argv[1:]])}", file=sys.stderr, flush=True)
        sys.exit(Interrupted(signum).exit_code)


def stoppable_task(task: Callable[[DictConfig], Any]) -> Callable[[DictConfig], Any]:
    """Under ``@hydra.main``: an error inside the app function after a start-up signal (the interrupted import of
    torch / the app module can end in an ``ImportError`` or a ``RecursionError``) is raised as the
    :class:`~thor2exp.interrupt.Interrupted` it is. Hydra reports an ``Exception`` of the app function with its own
    line ("Error executing job with overrides: ...") before re-raising it; ``Interrupted`` (a
    ``BaseException``) passes through, and :func:`_run_stoppable` prints the one line."""

    @functools.wraps(task)
    def guarded(cfg: DictConfig) -> Any:
        try:
            return task(cfg)
        except Exception as e:
            seen = startup_signal_seen()
            if seen is None:
                raise
            raise Interrupted(seen) from e

    return guarded


def hydra_app(name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Wrap a ``@hydra.main`` entry point (the console script ``name``) so that what Hydra raises before the app
    function runs (config composition, override parsing, writing the run folder) prints one line and exits with
    status 2 like the app's own errors. ``HYDRA_FULL_ERROR=1`` (set by the user) keeps Hydra's own report;
    ``THOR2EXP_VERBOSE=1`` adds the traceback. Also: a ``experiment=`` of another app is refused (thor2-run /
    thor2-vit), and a failing log file does not print logging's own tracebacks (``logging.raiseExceptions``)."""

    def wrap(entry: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(entry)
        def console_script(*args: Any, **kwargs: Any) -> Any:
            if args or kwargs:  # a config passed in (tests): Hydra is bypassed, nothing to wrap
                return entry(*args, **kwargs)
            logging.raiseExceptions = False  # a full disk under the log file must not print a traceback per record
            user_full = os.environ.get("HYDRA_FULL_ERROR") == "1"
            foreign = _foreign_experiment(name, sys.argv[1:])
            if foreign:
                print(f"{name}: config error: {foreign}", file=sys.stderr, flush=True)
                sys.exit(EXIT_ERROR)
            if not user_full:
                os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra re-raises instead of printing and exiting with 1
            try:
                return _run_stoppable(name, entry)
            except Exception as e:
                from hydra.errors import HydraException
                from omegaconf.errors import OmegaConfBaseException

                if user_full:
                    raise
                if isinstance(e, (HydraException, OmegaConfBaseException)):
                    line = f"{name}: config error: {hydra_error_line(e, name)}"
                elif is_disk_full(e):  # Hydra writing the run folder (.hydra/, the log) on a full disk
                    run_dirs = [f.f_locals.get("output_dir") for f, _ in traceback.walk_tb(e.__traceback__)
                                if f.f_code.co_name == "run_job"]  # Hydra's job runner names the run folder
                    where = getattr(e, "filename", None) or next(filter(None, run_dirs), None) or "the run folder"
                    where = os.path.abspath(where) if where != "the run folder" else where
                    line = f"{name}: {DiskFullError(where, 'paths.output_root')}"  # hydra.run.dir derives from it
                else:
                    raise
                sys.stdout.flush()
                if _verbose():
                    traceback.print_exception(type(e), e, e.__traceback__, file=sys.stderr)
                print(line, file=sys.stderr, flush=True)
                sys.exit(EXIT_ERROR)
            finally:
                if not user_full:
                    os.environ.pop("HYDRA_FULL_ERROR", None)

        console_script.app_name = name  # type: ignore[attr-defined]  (tests: every console script is wrapped)
        return console_script

    return wrap


@hydra_app("thor2-colornet")
@hydra.main(config_path=CONF_PATH, config_name="colornet_app", version_base="1.3")
@stoppable_task
def colornet(cfg: DictConfig) -> None:
    """Build or load the Mapper colour network, print its summary and draw it (thor2-colornet)."""
    from thor2exp.color.app import run_colornet

    run_app("thor2-colornet", run_colornet, cfg, ("cache_dir",))


@hydra_app("thor2-render")
@hydra.main(config_path=CONF_PATH, config_name="render_app", version_base="1.3")
@stoppable_task
def render(cfg: DictConfig) -> None:
    """Render the synthetic view-sphere library and/or cluttered test scenes (thor2-render)."""
    from thor2exp.render.app import run_render

    run_app("thor2-render", run_render, cfg, ("views_root", "scenes_root"))


@hydra_app("thor2-prepare")
@hydra.main(config_path=CONF_PATH, config_name="prepare_app", version_base="1.3")
@stoppable_task
def prepare(cfg: DictConfig) -> None:
    """Pre-compute (cache) TOPS / TOPS2 descriptors for a dataset (thor2-prepare)."""
    from thor2exp.data.app import run_prepare

    run_app("thor2-prepare", run_prepare, cfg, ("cache_dir",))


@hydra_app("thor2-main")
@hydra.main(config_path=CONF_PATH, config_name="main", version_base="1.3")
@stoppable_task
def main(cfg: DictConfig) -> None:
    """The end-to-end main job on the configured dataset (thor2-main)."""
    from thor2exp.experiments.main import run_main

    run_app("thor2-main", run_main, cfg, ("data_root", "cache_dir"))


@hydra_app("thor2-run")
@hydra.main(config_path=CONF_PATH, config_name="run", version_base="1.3")
@stoppable_task
def run(cfg: DictConfig) -> None:
    """The composed pipeline: colour network -> views -> descriptors -> library -> evaluation (thor2-run)."""
    from thor2exp.experiments.pipeline import run_pipeline

    run_app("thor2-run", run_pipeline, cfg, ("data_root", "cache_dir"))


def aggregate() -> None:
    """A sweep's run folders -> the paper-style tables (thor2-aggregate SWEEP_DIR). Plain argparse, not Hydra."""
    from thor2exp.experiments.aggregate import main as aggregate_main

    raise SystemExit(aggregate_main())


def fusion_study() -> None:
    """The fusion rules' evaluations of a sweep -> one table (thor2-fusion-study SWEEP_DIR). Plain argparse."""
    from thor2exp.experiments.fusion_study import main as study_main

    raise SystemExit(study_main())


@hydra_app("thor2-vit")
@hydra.main(config_path=CONF_PATH, config_name="vit_app", version_base="1.3")
@stoppable_task
def vit(cfg: DictConfig) -> None:
    """Train / evaluate the RGB-D ViT baseline on crops (thor2-vit, docs/vit.md)."""
    from thor2exp.models.vit_app import run_vit

    run_app("thor2-vit", run_vit, cfg, ("output_root", "cache_dir"))


def cache() -> None:
    """List the descriptor cache's entries or garbage-collect the unreferenced ones (thor2-cache list | gc).

    Plain argparse, not Hydra: it reads no config group (``thor2exp.cache.app``)."""
    from thor2exp.cache.app import main as cache_main

    raise SystemExit(cache_main())


@hydra_app("thor2-train")
@hydra.main(config_path=CONF_PATH, config_name="train_app", version_base="1.3")
@stoppable_task
def train(cfg: DictConfig) -> None:
    """Train the M1 / M2 view-set model libraries (thor2-train)."""
    from thor2exp.models.app import run_train

    run_app("thor2-train", run_train, cfg, ("library_dir",))


@hydra_app("thor2-eval")
@hydra.main(config_path=CONF_PATH, config_name="eval_app", version_base="1.3")
@stoppable_task
def evaluate(cfg: DictConfig) -> None:
    """Evaluate THOR / M2 only / THOR2 with a trained library on a frame dataset (thor2-eval)."""
    from thor2exp.eval.app import run_eval

    run_app("thor2-eval", run_eval, cfg, ("cache_dir",))


@hydra_app("thor2-recognize")
@hydra.main(config_path=CONF_PATH, config_name="recognize_app", version_base="1.3")
@stoppable_task
def recognize(cfg: DictConfig) -> None:
    """thor2-recognize: labels for every frame of a folder with a trained library (docs/recognize.md)."""
    from thor2exp.robot.app import run_recognize

    run_app("thor2-recognize", run_recognize, cfg, ("library",))
