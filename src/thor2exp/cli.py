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
"""

from __future__ import annotations

import logging
import os
import shlex
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import hydra
from omegaconf import DictConfig, OmegaConf

from .config import config_search_path
from .errors import ConfigError, Thor2Error
from .interrupt import Interrupted, handle_signals

#: ``THOR2EXP_VERBOSE=1``: print the traceback of a typed error, not only its message.
VERBOSE_ENV = "THOR2EXP_VERBOSE"
#: Exit status of a typed error (a bad config or a bad input), as ``argparse`` uses for usage errors.
EXIT_ERROR = 2


CONF_PATH = config_search_path()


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
    except Thor2Error as e:
        kind = {"ConfigError": "config error", "DatasetError": "input error", "CacheError": "cache error"}.get(
            type(e).__name__, "error")
        _to_log_file(logging.ERROR, f"{kind}: {e}", e)
        sys.stdout.flush()
        if _verbose():
            traceback.print_exception(type(e), e, e.__traceback__, file=sys.stderr)
        logs = _log_files()
        print(f"{name}: {kind}: {e}", file=sys.stderr)
        hint = [] if _verbose() else [f"the traceback: set {VERBOSE_ENV}=1"]
        hint += [f"log: {logs[0]}"] if logs else []
        if hint:
            print(f"{name}: ({'; '.join(hint)})", file=sys.stderr, flush=True)
        sys.exit(EXIT_ERROR)


@hydra.main(config_path=CONF_PATH, config_name="colornet_app", version_base="1.3")
def colornet(cfg: DictConfig) -> None:
    """Build or load the Mapper colour network, print its summary and draw it (thor2-colornet)."""
    from thor2exp.color.app import run_colornet

    run_app("thor2-colornet", run_colornet, cfg, ("cache_dir",))


@hydra.main(config_path=CONF_PATH, config_name="render_app", version_base="1.3")
def render(cfg: DictConfig) -> None:
    """Render the synthetic view-sphere library and/or cluttered test scenes (thor2-render)."""
    from thor2exp.render.app import run_render

    run_app("thor2-render", run_render, cfg, ("views_root", "scenes_root"))


@hydra.main(config_path=CONF_PATH, config_name="prepare_app", version_base="1.3")
def prepare(cfg: DictConfig) -> None:
    """Pre-compute (cache) TOPS / TOPS2 descriptors for a dataset (thor2-prepare)."""
    from thor2exp.data.app import run_prepare

    run_app("thor2-prepare", run_prepare, cfg, ("cache_dir",))


@hydra.main(config_path=CONF_PATH, config_name="main", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """The end-to-end main job on the configured dataset (thor2-main)."""
    from thor2exp.app import run_main

    run_app("thor2-main", run_main, cfg, ("data_root", "cache_dir"))


@hydra.main(config_path=CONF_PATH, config_name="run", version_base="1.3")
def run(cfg: DictConfig) -> None:
    """The composed pipeline: colour network -> views -> descriptors -> library -> evaluation (thor2-run)."""
    from thor2exp.pipeline import run_pipeline

    run_app("thor2-run", run_pipeline, cfg, ("data_root", "cache_dir"))


def aggregate() -> None:
    """A sweep's run folders -> the paper-style tables (thor2-aggregate SWEEP_DIR). Plain argparse, not Hydra."""
    from thor2exp.aggregate import main as aggregate_main

    raise SystemExit(aggregate_main())


@hydra.main(config_path=CONF_PATH, config_name="vit_app", version_base="1.3")
def vit(cfg: DictConfig) -> None:
    """Train / evaluate the RGB-D ViT baseline on crops (thor2-vit, docs/vit.md)."""
    from thor2exp.models.vit_app import run_vit

    run_app("thor2-vit", run_vit, cfg, ("output_root", "cache_dir"))


def cache() -> None:
    """List the descriptor cache's entries or garbage-collect the unreferenced ones (thor2-cache list | gc).

    Plain argparse, not Hydra: it reads no config group (``thor2exp.cache.app``)."""
    from thor2exp.cache.app import main as cache_main

    raise SystemExit(cache_main())


@hydra.main(config_path=CONF_PATH, config_name="train_app", version_base="1.3")
def train(cfg: DictConfig) -> None:
    """Train the M1 / M2 view-set model libraries (thor2-train)."""
    from thor2exp.models.app import run_train

    run_app("thor2-train", run_train, cfg, ("library_dir",))


@hydra.main(config_path=CONF_PATH, config_name="eval_app", version_base="1.3")
def evaluate(cfg: DictConfig) -> None:
    """Evaluate THOR / M2 only / THOR2 with a trained library on a frame dataset (thor2-eval)."""
    from thor2exp.eval.app import run_eval

    run_app("thor2-eval", run_eval, cfg, ("cache_dir",))


@hydra.main(config_path=CONF_PATH, config_name="recognize_app", version_base="1.3")
def recognize(cfg: DictConfig) -> None:
    """thor2-recognize: labels for every frame of a folder with a trained library (docs/recognize.md)."""
    from thor2exp.recognize_app import run_recognize

    run_app("thor2-recognize", run_recognize, cfg, ("library",))
