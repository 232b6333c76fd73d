"""Thin Hydra entry points, one per verb. Each wrapper only resolves the config and calls a plain function
that tests can call in-process (``thor2exp.<stage>.app.run_*``).

Configs live in the repository's ``conf/`` folder (an editable install, as ``scripts/setup.sh`` makes, keeps
it next to the package).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

CONF_DIR = str(Path(__file__).resolve().parents[2] / "conf")


def _run_dir() -> Path:
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)


@hydra.main(config_path=CONF_DIR, config_name="colornet_app", version_base="1.3")
def colornet(cfg: DictConfig) -> None:
    """Build or load the Mapper colour network, print its summary and draw it (thor2-colornet)."""
    from thor2exp.color.app import run_colornet

    run_colornet(cfg, _run_dir())


@hydra.main(config_path=CONF_DIR, config_name="render_app", version_base="1.3")
def render(cfg: DictConfig) -> None:
    """Render the synthetic view-sphere library and/or cluttered test scenes (thor2-render)."""
    from thor2exp.render.app import run_render

    run_render(cfg, _run_dir())


@hydra.main(config_path=CONF_DIR, config_name="prepare_app", version_base="1.3")
def prepare(cfg: DictConfig) -> None:
    """Pre-compute (cache) TOPS / TOPS2 descriptors for a dataset (thor2-prepare)."""
    from thor2exp.data.app import run_prepare

    run_prepare(cfg, _run_dir())


@hydra.main(config_path=CONF_DIR, config_name="main", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """The end-to-end main job on the configured dataset (thor2-main)."""
    from thor2exp.app import run_main

    run_main(cfg, _run_dir())


@hydra.main(config_path=CONF_DIR, config_name="run", version_base="1.3")
def run(cfg: DictConfig) -> None:
    """The composed pipeline: colour network -> views -> descriptors -> library -> evaluation (thor2-run)."""
    from thor2exp.pipeline import run_pipeline

    run_pipeline(cfg, _run_dir())


def aggregate() -> None:
    """A sweep's run folders -> the paper-style tables (thor2-aggregate SWEEP_DIR). Plain argparse, not Hydra."""
    from thor2exp.aggregate import main as aggregate_main

    raise SystemExit(aggregate_main())


def cache() -> None:
    """List the descriptor cache's entries or garbage-collect the unreferenced ones (thor2-cache list | gc).

    Plain argparse, not Hydra: it reads no config group (``thor2exp.cache.app``)."""
    from thor2exp.cache.app import main as cache_main

    raise SystemExit(cache_main())


@hydra.main(config_path=CONF_DIR, config_name="train_app", version_base="1.3")
def train(cfg: DictConfig) -> None:
    """Train the M1 / M2 view-set model libraries (thor2-train)."""
    from thor2exp.models.app import run_train

    run_train(cfg, _run_dir())


@hydra.main(config_path=CONF_DIR, config_name="eval_app", version_base="1.3")
def evaluate(cfg: DictConfig) -> None:
    """Evaluate THOR / M2 only / THOR2 with a trained library on a frame dataset (thor2-eval)."""
    from thor2exp.eval.app import run_eval

    run_eval(cfg, _run_dir())
