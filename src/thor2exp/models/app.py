"""The ``thor2-train`` app: THOR's M1 (TOPS) / M2 (TOPS2) view-set libraries (spec §5), resumably.

``thor2exp.cli.train`` (Hydra, ``config_name="train_app"``) calls :func:`run_train`; tests call it in-process
with a composed config. For every (family, view set) of ``family`` × ``view_set``:

1. :func:`thor2exp.models.data.library_data` prepares (or only loads, ``prepare=false``) the descriptor cache
   and sets up X_Lmax (L_max = the library's largest layer count, as the reference);
2. the models l = 1..L_max (or ``layers``) whose folder ``<library_dir>/<family>/<view_set>/L<l>/`` holds a
   model of the same recipe (:mod:`thor2exp.models.recipe`: data keys, seed, the whole resolved recipe) are
   skipped; a folder of another recipe is a ConfigError naming the differing keys; the rest train side by side in
   one pass over the data (``group=true``) or one at a time, in this process or in ``jobs`` spawned workers
   (:mod:`thor2exp.models.workers`);
3. every ``checkpoint_every_n_epochs`` epochs a checkpoint goes to
   ``<library_dir>/<family>/<view_set>/_work/<run>/last.ckpt`` (:mod:`thor2exp.models.checkpoint`: atomic, in
   place, locked per group); a rerun after a stop, crash or kill resumes from it and writes the weights an
   uninterrupted run writes; a finished run writes the model folders (:mod:`thor2exp.models.library`, with the
   weights' SHA-256) and deletes its checkpoint.

``thor2exp.cli.train`` runs it through the shared app runner: SIGINT / SIGTERM -> 130 / 143 with one line naming
the checkpoints that exist (:func:`_stop_report`), typed errors (a full disk included) -> one line, exit 2.
Logs go to the run folder (``logger=csv`` the default, ``logger=wandb`` offline unless configured).
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import signal
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from ..config import to_plain
from ..errors import ConfigError, Thor2Error, require_keys
from ..interrupt import Interrupted
from ..runinfo import atomic_write_text, git_commit, write_run_info
from .checkpoint import AtomicCheckpointIO, checkpoint_epoch, epoch_checkpoint, group_lock, remove_stale_temps
from .console import ModelsBar, epoch_progress, quiet_lightning
from .curves import convergence_table, format_not_converged, plot_learning_curves
from .data import FAMILIES, LibraryData, library_data, view_library_extents, with_nonfinite_count
from .library import (MODEL_JSON, check_keys, model_dir, read_model_json, save_model, verify_weights,
                      write_classes_json)
from .mlp import MLPParams
from .recipe import RECIPE_CKPT_KEY, model_recipe, recipe_diff, recipe_key
from .training import LibraryModule, TrainParams
from .workers import WORKER_STATE, ProgressPump, child_environment, exit_interrupted, init_worker, say, \
    thread_plan, worker_report

__all__ = ["run_train", "TrainingInterrupted", "TRAINER_NAMES", "LOGGER_NAMES", "build_trainer_kwargs", "build_logger"]

log = logging.getLogger(__name__)


class TrainingInterrupted(Thor2Error):
    """Training stopped before its last epoch without a signal of ours (Lightning's own stop, a worker that died);
    the checkpoints are kept for a resume. A SIGINT / SIGTERM raises :class:`thor2exp.interrupt.Interrupted`."""


_APP_KEYS = ("dataset", "descriptor", "colornet", "model", "train", "trainer", "logger", "hydra", "family",
             "view_set", "layers", "library_dir", "cache_dir", "seed", "split", "batch_size", "num_workers", "group",
             "prepare", "prepare_workers", "progress", "checkpoint_every_n_epochs", "jobs", "paths")
TRAINER_NAMES = ("default", "gpu", "ddp")
_TRAINER_KEYS = ("name", "accelerator", "devices", "strategy", "num_nodes", "precision", "deterministic",
                 "log_every_n_steps", "limit_train_batches", "limit_val_batches", "check_val_every_n_epoch",
                 "benchmark", "enable_model_summary")
LOGGER_NAMES = ("csv", "wandb", "none")
_LOGGER_KEYS = {"csv": ("name",), "none": ("name",),
                "wandb": ("name", "project", "mode", "entity", "group", "tags")}
VIEW_SETS = ("front", "side", "top")


def _as_list(value: Any, allowed: Sequence[str], key: str) -> list[str]:
    vals = [value] if isinstance(value, str) else list(value or [])
    if not vals:
        raise ConfigError(f"train_app.{key}: empty; choose from {list(allowed)}")
    bad = [v for v in vals if v not in allowed]
    if bad:
        raise ConfigError(f"train_app.{key}={bad}: choose from {list(allowed)}")
    return [str(v) for v in vals]


def build_trainer_kwargs(trainer: Mapping[str, Any] | None) -> dict[str, Any]:
    """``L.Trainer`` keyword arguments from the ``trainer`` config group (``name`` ∈ default | gpu | ddp)."""
    t = dict(to_plain(trainer) or {"name": "default"})
    name = t.get("name", "default")
    if name not in TRAINER_NAMES:
        raise ConfigError(f"trainer.name={name!r}: unknown trainer; choose one of {list(TRAINER_NAMES)} "
                          f"(conf/trainer/<name>.yaml)")
    require_keys(t, _TRAINER_KEYS, f"trainer ({name})")
    t.pop("name")
    return t


def build_logger(logger: Mapping[str, Any] | None, save_dir: Path, run_name: str):
    """A Lightning logger writing inside ``save_dir`` (the run folder), or None for ``logger=none``."""
    c = dict(to_plain(logger) or {"name": "csv"})
    name = c.get("name", "csv")
    if name not in LOGGER_NAMES:
        raise ConfigError(f"logger.name={name!r}: unknown logger; choose one of {list(LOGGER_NAMES)} "
                          f"(conf/logger/<name>.yaml)")
    require_keys(c, _LOGGER_KEYS[name], f"logger ({name})")
    if name == "none":
        return None
    if name == "csv":
        from lightning.pytorch.loggers import CSVLogger

        return CSVLogger(save_dir=str(save_dir), name="csv", version=run_name)
    from lightning.pytorch.loggers import WandbLogger

    mode = c.get("mode", "offline")
    if mode not in ("offline", "online", "disabled"):
        raise ConfigError(f"logger.mode={mode!r}: choose offline (default), online or disabled")
    wdir = Path(save_dir) / "wandb"
    wdir.mkdir(parents=True, exist_ok=True)
    # wandb's own cache / config / data folders (core logs, artifacts) go to the run folder too, unless the user
    # chose them
    for var, sub in (("WANDB_CACHE_DIR", "cache"), ("WANDB_CONFIG_DIR", "config"), ("WANDB_DATA_DIR", "data"),
                     ("WANDB_ARTIFACT_DIR", "artifacts")):
        if not os.environ.get(var):
            os.environ[var] = str(wdir / sub)
    return WandbLogger(save_dir=str(save_dir), dir=str(save_dir), project=c.get("project") or "thor2exp",
                       name=run_name, mode=mode, entity=c.get("entity"), group=c.get("group"),
                       tags=list(c.get("tags") or []) or None)


def _finished(folder: Path, data: LibraryData, seed: int, recipe: Mapping[str, Any]) -> bool:
    """Whether ``folder`` holds a finished model of this recipe (:mod:`thor2exp.models.recipe`); raises a
    ConfigError naming the differing keys when it holds another recipe's model (or one without a recipe)."""
    if not (folder / MODEL_JSON).is_file():
        return False
    info = read_model_json(folder)
    check_keys(info, data.descriptor_key, data.colornet_key, str(folder))
    if int(info.get("seed", -1)) != int(seed):
        raise ConfigError(f"{folder}: trained with seed {info.get('seed')}, this run has seed={seed}; use another "
                          f"library_dir (the default one includes the seed) or delete the folder")
    if not isinstance(info.get("recipe"), Mapping):
        raise ConfigError(f"{folder}: written by an earlier thor2-train (model.json v{info.get('format_version')}, "
                          f"no recipe fingerprint), so this run cannot tell whether it was trained with this recipe; "
                          f"delete {folder} to retrain it, or use another library_dir")
    if info.get("recipe_key") != recipe_key(recipe):
        diff = recipe_diff(info["recipe"], recipe) or ["recipe_key differs"]
        raise ConfigError(f"{folder} holds a model trained with another recipe (its value -> this run's: "
                          f"{'; '.join(diff[:8])}"
                          f"{f'; and {len(diff) - 8} more' if len(diff) > 8 else ''}); use another library_dir for "
                          f"this recipe, or delete {folder} to retrain it")
    verify_weights(folder, info)  # a reused model's files must still be the ones trained (SHA-256 in model.json)
    return True


def _check_resume(ckpt: Path, hparams: Mapping[str, Any], recipe: Mapping[str, Any], work: Path) -> None:
    """The checkpoint must come from a run of the same recipe (checkpoints of earlier versions: same hparams)."""
    import torch

    try:
        saved = torch.load(str(ckpt), map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # a torn or foreign file
        raise ConfigError(f"{ckpt}: unreadable checkpoint ({type(e).__name__}: {e}); delete {work} to start these "
                          f"models afresh") from e
    old = saved.get(RECIPE_CKPT_KEY)
    if old is None:
        hp = saved.get("hyper_parameters", {})
        if {k: hp.get(k) for k in hparams} != json.loads(json.dumps(hparams)):
            raise ConfigError(f"{ckpt}: the interrupted run had other settings than this one; delete {work} to "
                              f"start these models afresh")
        log.warning("%s was written by an earlier thor2-train: it resumes, but not bit for bit (no shuffle state)",
                    ckpt)
    elif recipe_key(old) != recipe_key(recipe):
        diff = recipe_diff(old, recipe)
        raise ConfigError(f"{ckpt}: the interrupted run had another recipe (its value -> this run's: "
                          f"{'; '.join(diff[:8])}); rerun it with "
                          f"its settings to finish it, or delete {work} to start these models afresh")


def _run_name(layers: Sequence[int]) -> str:
    return f"L{layers[0]}" if len(layers) == 1 else f"L{layers[0]}-L{layers[-1]}" if list(layers) == list(
        range(layers[0], layers[-1] + 1)) else "L" + "_".join(map(str, layers))


def _train_group_safely(data: LibraryData, layers: list[int], c: Mapping[str, Any], run_dir: Path, lib_dir: Path,
                        report: Callable[[int, int], None] | None) -> list[dict[str, Any]]:
    """:func:`_train_group` holding the group's lock (rank 0), after removing dead writers' temporary files, with
    Lightning's boilerplate silenced; removes the emptied ``_work`` folders afterwards."""
    work = lib_dir / data.family / data.view_set / "_work" / _run_name(layers)
    rank = int(os.environ.get("LOCAL_RANK", os.environ.get("RANK", "0")))
    with contextlib.ExitStack() as stack:
        if rank == 0:
            stack.enter_context(group_lock(work, f"{data.family}/{data.view_set}/{_run_name(layers)}"))
            remove_stale_temps(work)
        stack.enter_context(quiet_lightning())
        out = _train_group(data, layers, c, run_dir, lib_dir, report)
    if rank == 0 and out:
        for d in (work, work.parent):
            try:
                d.rmdir()  # only when empty (logs of other runs stay)
            except OSError:
                pass
    return out


def _train_group(data: LibraryData, layers: list[int], c: Mapping[str, Any], run_dir: Path, lib_dir: Path,
                 report: Callable[[int, int], None] | None) -> list[dict[str, Any]]:
    import lightning as L
    import torch

    family, view_set, seed = data.family, data.view_set, int(c["seed"])
    name = _run_name(layers)
    work = lib_dir / family / view_set / "_work" / name
    work.mkdir(parents=True, exist_ok=True)
    ckpt = work / "last.ckpt"
    model_cfg, train_cfg = MLPParams.from_config(c.get("model")), TrainParams.from_config(c.get("train"))
    hparams = dict(per_layer_dim=data.per_layer_dim, layer_counts=layers, n_classes=data.n_classes,
                   class_names=list(data.class_names), model=model_cfg.to_dict(), train=train_cfg.to_dict(),
                   seed=seed)
    recipe = model_recipe(data, list(layers), c)
    resume = ckpt.is_file()
    if resume:
        _check_resume(ckpt, hparams, recipe, work)
    if int(c.get("num_workers", 0)) == 0:  # X_Lmax in memory when small (speed only: the same values)
        data.datamodule.train_set.preload()
        data.datamodule.val_set.preload()
    L.seed_everything(seed, workers=True, verbose=False)
    module = LibraryModule(**hparams)
    data.datamodule.load_state_dict({})  # the loader's shuffle starts from the seed, unless the checkpoint restores it
    logger = build_logger(c.get("logger"), run_dir / "logs" / family / view_set, name)
    callbacks = [epoch_checkpoint(ckpt, int(c.get("checkpoint_every_n_epochs", 1)), {RECIPE_CKPT_KEY: recipe})]
    if report is not None:
        callbacks.append(epoch_progress(report))
    # one progress bar per stage (the models bar, thor2exp.models.console): none of Lightning's
    trainer = L.Trainer(max_epochs=train_cfg.epochs, logger=logger if logger is not None else False,
                        callbacks=callbacks, enable_checkpointing=True, plugins=[AtomicCheckpointIO("library_dir")],
                        num_sanity_val_steps=0, default_root_dir=str(work), enable_progress_bar=False,
                        **build_trainer_kwargs(c.get("trainer")))
    t0 = time.perf_counter()
    try:
        trainer.fit(module, datamodule=data.datamodule, ckpt_path=str(ckpt) if resume else None, weights_only=True)
    except (KeyboardInterrupt, SystemExit) as e:
        # Only where thor2exp.interrupt's handler is not installed (the app runner installs it: it raises
        # Interrupted first): Lightning turns a SIGINT into exit(1) and a SIGTERM into exit(0). Never a success.
        from lightning.pytorch.utilities.exceptions import SIGTERMException

        raise Interrupted(signal.SIGTERM if isinstance(e, SIGTERMException) else signal.SIGINT) from e
    if logger is not None and hasattr(logger, "experiment") and type(logger).__name__ == "WandbLogger":
        logger.experiment.finish()
    if trainer.interrupted or trainer.current_epoch < train_cfg.epochs:
        raise TrainingInterrupted(f"training of {family}/{view_set}/{name} was stopped at epoch "
                                  f"{trainer.current_epoch} of {train_cfg.epochs} (a signal); no model folder was "
                                  f"written. Rerun the same command to resume from {ckpt}")
    seconds = time.perf_counter() - t0
    # a resumed fit with no epoch left logs nothing: the checkpoint's last-epoch metrics stand in
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()} or dict(module.restored_metrics)
    out = []
    if trainer.is_global_zero:
        commit = git_commit()
        t_conv = time.perf_counter()
        reports = _convergence(module, data, layers, int(c["batch_size"]))
        conv_seconds = time.perf_counter() - t_conv
        for i, v in enumerate(layers):
            m = module.group.models[i]
            final = {f"{split}/{what}": metrics.get(f"{split}/{what}/L{v}")
                     for split in ("train", "val") for what in ("loss", "acc")}
            if train_cfg.weights == "best":
                final.update({"best_val/acc": module.best_acc[i], "best_epoch": module.best_epoch[i]})
            conv, bn_stats = reports[i]
            info = {"family": family, "view_set": view_set, "layers": v, "descriptor": data.kind,
                    "architecture": m.architecture(), "class_names": list(data.class_names),
                    "input_dim": m.input_dim, "per_layer_dim": data.per_layer_dim, "max_layers": data.max_layers,
                    "descriptor_key": data.descriptor_key, "colornet_key": data.colornet_key,
                    "cache_path": data.cache_path, "seed": seed, "model_seed": m.seed, "split": c.get("split"),
                    "train": train_cfg.to_dict(), "batch_size": int(c["batch_size"]), "epochs": trainer.current_epoch,
                    "weights": train_cfg.weights, "git": commit, "metrics": final, "resumed": resume,
                    "trained_with": list(layers), "seconds": round(seconds, 3), "nonfinite_replaced": data.nonfinite,
                    "samples": {"train": len(data.datamodule.train_set), "val": len(data.datamodule.val_set)},
                    "convergence": conv, "history": module.history[i],
                    "steps": int(trainer.global_step),
                    # the float results depend on it (BLAS blocking): the same seed, recipe AND thread count give
                    # the same weights bit for bit (docs/models.md)
                    "torch_threads": int(torch.get_num_threads())}
            info["recipe"] = model_recipe(data, v, c)
            info["recipe_key"] = recipe_key(info["recipe"])
            save_model(model_dir(lib_dir, family, view_set, v), module.final_state(v), info,
                       bn_recalibrated=bn_stats)
            out.append({"family": family, "view_set": view_set, "layers": v, "metrics": final,
                        "convergence": conv, "history": module.history[i], "unit": name,
                        "unit_steps": int(trainer.global_step), "unit_seconds": round(seconds, 3)})
        say(_group_line(family, view_set, name, out[-len(layers):], seconds, int(trainer.global_step),
                        conv_seconds))  # above the models bar (from a worker: through the parent)
        ckpt.unlink(missing_ok=True)
    trainer.strategy.barrier("thor2exp-export")
    return out


def _row_reader(dataset, d: int):
    """``rows(positions) -> (x[:, :d], y)`` over a DescriptorDataset; the whole X_Lmax is gathered once when it
    fits in 512 MB (small libraries), else per call."""
    import numpy as np
    import torch

    n, dim = len(dataset), int(dataset.dim)
    if n * dim * 4 <= 512 * 2 ** 20:
        x_all, y_all = dataset.__getitems__(np.arange(n))
        return lambda pos: (x_all[torch.as_tensor(pos)][:, :d], y_all[torch.as_tensor(pos)])

    def rows(pos):
        x, y = dataset.__getitems__(pos)
        return x[:, :d].contiguous(), y

    return rows


def _convergence(module: LibraryModule, data: LibraryData, layers: Sequence[int], batch_size: int):
    """(report, recalibrated BN statistics) of every model of a trained group (:mod:`thor2exp.models.convergence`),
    on the last-epoch weights (the weights="best" export is a snapshot of an earlier epoch; its report is of the
    last epoch too, said in docs/models.md)."""
    from .convergence import convergence_report

    dm = data.datamodule
    out = []
    for i, v in enumerate(layers):
        d = int(v) * data.per_layer_dim
        tr, va = _row_reader(dm.train_set, d), _row_reader(dm.val_set, d)
        out.append(convergence_report(module.group.models[i], (tr, len(dm.train_set)), (va, len(dm.val_set)),
                                      batch_size=batch_size))
    return out


def _group_line(family: str, view_set: str, name: str, trained: Sequence[Mapping[str, Any]], seconds: float,
                steps: int, conv_seconds: float) -> str:
    """One summary line per trained group: eval-mode val accuracy per model, the convergence verdict."""
    accs = " ".join(f"L{t['layers']} {_pct(t['convergence']['accuracy']['val']['eval'])}" for t in trained)
    bad = [f"L{t['layers']}" for t in trained if t["convergence"]["not_converged"]]
    ms = 1000.0 * seconds / max(steps, 1)
    return (f"thor2-train: {family}/{view_set} {name}: {steps} steps in {seconds:.0f} s ({ms:.1f} ms/step); "
            f"val acc (eval mode) {accs}; " + (f"NOT CONVERGED: {', '.join(bad)}" if bad else "all converged")
            + f" (check {conv_seconds:.1f} s)")


def _pct(x: Any) -> str:
    return "n/a" if x is None else f"{100 * float(x):.1f}%"


def _plan(jobs: Sequence[tuple[LibraryData, list[int], list[int]]], group: bool,
          n_jobs: int) -> list[tuple[LibraryData, list[int]]]:
    """The training units (data, layer counts) in submission order. ``group``: a (family, view set)'s models train
    side by side, split into sub-groups when ``n_jobs`` > 1 so that the processes finish together
    (:func:`thor2exp.models.schedule.plan_units`); otherwise one unit per model."""
    from .schedule import plan_units

    todo = [(data, t) for data, _, t in jobs if t]
    if not group:
        todo = [(data, [v]) for data, t in todo for v in t]
    if n_jobs <= 1:
        return [(data, list(t)) for data, t in todo]
    groups = [(len(data.datamodule.train_set), data.per_layer_dim, t) for data, t in todo]
    return [(todo[g][0], layers) for g, layers in (plan_units(groups, n_jobs) if group else
                                                    plan_units(groups, n_jobs, max_splits=0))]


def _train_worker(group: int, family: str, view_set: str, layers: list[int], c: Mapping[str, Any], run_dir: str,
                  lib_dir: str) -> dict[str, Any]:
    """One group in a pool worker (:mod:`thor2exp.models.workers`): reload the (already prepared) data, train,
    write the model folders. A SIGTERM (the parent stopping the pool, or the parent's death) unwinds the training
    and ends the worker with status 143; its last checkpoint stays."""
    from .runtime import keep_freed_memory

    keep_freed_memory()
    try:
        dataset = dict(c["dataset"])
        data = library_data(family, view_set, dataset["root"], c["cache_dir"], descriptor=c.get("descriptor"),
                            colornet=c.get("colornet"), split=c.get("split"), batch_size=int(c.get("batch_size", 32)),
                            seed=int(c["seed"]), num_workers=int(c.get("num_workers", 0)), prepare=False,
                            progress=False)
        models = _train_group_safely(data, layers, dict(c, progress=False), Path(run_dir), Path(lib_dir),
                                     worker_report(group))
    except Interrupted as e:
        exit_interrupted(e)
        raise
    return {"models": models, "threads": WORKER_STATE.get("threads")}


def _train_parallel(work: list[tuple[LibraryData, list[int]]], c: Mapping[str, Any], run_dir: Path, lib_dir: Path,
                    bar: ModelsBar, n_jobs: int, plan: Mapping[str, Any]) -> tuple[list[list[dict[str, Any]]], list[int]]:
    """Train the units of ``work`` in ``n_jobs`` spawned processes, in ``work``'s order (the plan's: largest first,
    :mod:`thor2exp.models.schedule`); returns the results in ``work``'s order and the torch thread counts the
    workers reported.

    Every group seeds itself (``seed_everything``, its models' own generators, its loader's shuffle generator), so
    its weights are byte-identical to a sequential run (tested). Workers get ``plan["threads"]`` threads each
    (:func:`~thor2exp.models.workers.thread_plan`), stop when the parent dies, and report their epochs to ``bar``.
    A SIGINT / SIGTERM of the parent (:mod:`thor2exp.interrupt`, the app runner's handler) terminates them; each
    unwinds and keeps its last checkpoint for a resume."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool
    from multiprocessing import get_context

    from ..interrupt import stop_workers

    ctx = get_context("spawn")
    progress_queue = ctx.Queue()
    pump = ProgressPump(progress_queue, bar.report)
    order = list(range(len(work)))
    results: list[list[dict[str, Any]] | None] = [None] * len(work)
    pool = ProcessPoolExecutor(max_workers=min(n_jobs, len(work)), mp_context=ctx, initializer=init_worker,
                               initargs=(os.getpid(), int(plan["threads"]), progress_queue))
    threads = set()
    try:
        with child_environment(plan["env"]):  # the workers start with their thread counts (before torch loads)
            pending = {pool.submit(_train_worker, i, work[i][0].family, work[i][0].view_set, work[i][1], dict(c),
                                   str(run_dir), str(lib_dir)): i for i in order}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                r = fut.result()
                results[i] = r["models"]
                threads.add(r["threads"])
                bar.finish(i)
    except BaseException as e:
        pool.shutdown(wait=False, cancel_futures=True)
        stop_workers()  # the other group's worker must not train on after a failure (its checkpoint stays)
        if isinstance(e, BrokenProcessPool):
            raise TrainingInterrupted("a training worker process ended without a result (killed by a signal or "
                                      "out of memory?); the other one was stopped, every finished model and "
                                      "checkpoint is kept: rerun the same command to resume") from e
        raise
    finally:
        pump.close()
    pool.shutdown(wait=True)
    return [r or [] for r in results], sorted(threads)


def _stop_report(work: Sequence[tuple[LibraryData, list[int]]], lib_dir: Path, epochs: int) -> str:
    """What an interrupted run kept, checked on disk after its workers stopped: finished models, the checkpoints
    that exist (with their epoch) and the groups that restart."""
    finished, ckpts, restart = 0, [], []
    for data, layers in work:
        name = f"{data.family}/{data.view_set}/{_run_name(layers)}"
        if all((model_dir(lib_dir, data.family, data.view_set, v) / MODEL_JSON).is_file() for v in layers):
            finished += len(layers)
            continue
        ckpt = lib_dir / data.family / data.view_set / "_work" / _run_name(layers) / "last.ckpt"
        if ckpt.is_file():
            n = checkpoint_epoch(ckpt)
            ckpts.append(f"{ckpt.relative_to(lib_dir)} (after epoch {'?' if n is None else n} of {epochs})")
        else:
            restart.append(name)
    parts = [f"library_dir={lib_dir.resolve()}: {finished} model(s) finished by this run"]
    parts += ["checkpoints to resume from: " + ", ".join(ckpts)] if ckpts else ["no checkpoint written yet"]
    if restart and ckpts:
        parts.append("no checkpoint yet (they restart): " + ", ".join(restart))
    return "; ".join(parts)


def run_train(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Train (or skip / resume) every model of ``family`` × ``view_set`` × l; return and write the summary."""
    t0 = time.perf_counter()
    c = dict(to_plain(cfg) or {})
    c.pop("hydra", None)
    require_keys(c, _APP_KEYS, "train_app")
    for key in ("dataset", "library_dir", "cache_dir"):
        if c.get(key) in (None, "", "???"):
            raise ConfigError(f"train_app.{key}: required (e.g. {key}=...)")
    dataset = dict(c["dataset"])
    if dataset.get("root") in (None, "", "???"):
        raise ConfigError("dataset.root: set the synthetic view library, e.g. dataset.root=outputs/default/views")
    families = _as_list(c.get("family"), tuple(FAMILIES), "family")
    view_sets = _as_list(c.get("view_set"), VIEW_SETS, "view_set")
    seed = c.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"train_app.seed={seed!r}: a non-negative integer")
    build_trainer_kwargs(c.get("trainer"))  # fail early on a bad trainer / logger config
    build_logger_check = dict(to_plain(c.get("logger")) or {"name": "csv"})
    if build_logger_check.get("name", "csv") not in LOGGER_NAMES:
        raise ConfigError(f"logger.name={build_logger_check.get('name')!r}: unknown logger; choose one of "
                          f"{list(LOGGER_NAMES)} (conf/logger/<name>.yaml)")
    MLPParams.from_config(c.get("model"))
    TrainParams.from_config(c.get("train"))
    n_jobs = c.get("jobs", 1)
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs < 1:
        raise ConfigError(f"train_app.jobs={n_jobs!r}: an integer >= 1 (how many (family, view set) groups train at "
                          f"once, each in its own process)")
    run_dir, lib_dir = Path(run_dir), Path(c["library_dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    rank = int(os.environ.get("LOCAL_RANK", os.environ.get("RANK", "0")))
    if rank == 0:
        write_run_info(run_dir, c)
    colornet = c.get("colornet")
    if "m2" in families and not colornet:
        raise ConfigError("family m2 (TOPS2) needs a colour network: keep colornet=default (or another) in the config")

    # Resolve every job before training anything (all DDP ranks see the same skip decisions).
    jobs: list[tuple[LibraryData, list[int], list[int]]] = []
    for family in families:
        for view_set in view_sets:
            data = library_data(family, view_set, dataset["root"], c["cache_dir"], descriptor=c.get("descriptor"),
                                colornet=colornet, split=c.get("split"), batch_size=int(c.get("batch_size", 32)),
                                seed=seed, num_workers=int(c.get("num_workers", 0)),
                                prepare=bool(c.get("prepare", True)) and rank == 0, prepare_workers=int(c.get("prepare_workers", 1)),
                                progress=bool(c.get("progress", True)) and rank == 0, count=False)
            want = list(range(1, data.max_layers + 1)) if c.get("layers") is None else [int(v) for v in c["layers"]]
            if any(v < 1 for v in want):
                raise ConfigError(f"train_app.layers={want}: layer counts start at 1")
            done = [v for v in want
                    if _finished(model_dir(lib_dir, family, view_set, v), data, seed, model_recipe(data, v, c))]
            todo = [v for v in want if v not in done]
            jobs.append((with_nonfinite_count(data) if todo else data, want, todo))
    if rank == 0 and jobs:  # the class list and the meshes' extents (rule codes without a user file, docs/eval.md)
        write_classes_json(lib_dir, jobs[0][0].class_names, view_library_extents(dataset["root"]), dataset["root"])
    n_todo = sum(len(t) for _, _, t in jobs)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    work = _plan(jobs, bool(c.get("group", True)), n_jobs if world == 1 else 1)
    if work:
        from .runtime import keep_freed_memory

        keep_freed_memory()  # speed only (models/runtime.py)
    bar = ModelsBar(n_todo, {i: len(layers) for i, (_, layers) in enumerate(work)},
                    enabled=rank == 0 and bool(c.get("progress", True)))
    parallel = None
    try:
        if n_jobs <= 1 or len(work) <= 1 or world > 1:
            results = []
            for i, (data, layers) in enumerate(work):
                results.append(_train_group_safely(data, layers, c, run_dir, lib_dir, functools.partial(bar.report, i)))
                bar.finish(i)
        else:
            plan = thread_plan(min(n_jobs, len(work)))
            parallel = {"jobs": min(n_jobs, len(work)), "threads_per_job": plan["threads"], "threads_from": plan["source"]}
            log.info("jobs=%d: %d worker processes with %d torch / BLAS thread(s) each (%s)", n_jobs,
                     parallel["jobs"], plan["threads"], plan["source"])
            results, parallel["worker_threads"] = _train_parallel(work, c, run_dir, lib_dir, bar, n_jobs, plan)
    except Interrupted as e:
        bar.close()
        e.kept = _stop_report(work, lib_dir, TrainParams.from_config(c.get("train")).epochs)
        raise
    finally:
        bar.close()
    # in config order (family, view set, l), whatever order the plan trained them in
    trained: list[dict[str, Any]] = sorted((t for r in results for t in r), key=lambda t: (
        families.index(t["family"]), view_sets.index(t["view_set"]), int(t["layers"])))
    infos = [read_model_json(model_dir(lib_dir, d.family, d.view_set, v)) for d, w, _ in jobs for v in w
             if (model_dir(lib_dir, d.family, d.view_set, v) / MODEL_JSON).is_file()] if rank == 0 else []
    convergence = convergence_table(infos)
    curves = plot_learning_curves(infos, run_dir / "learning_curves.png") if rank == 0 and infos else None
    summary = {
        "library_dir": str(lib_dir),
        "jobs": [{"family": d.family, "view_set": d.view_set, "max_layers": d.max_layers, "layers": w,
                  "skipped": [v for v in w if v not in t], "trained": t, "descriptor_key": d.descriptor_key,
                  "colornet_key": d.colornet_key, "nonfinite_replaced": d.nonfinite,
                  "samples": d.summary.get("samples"), "missing_samples": d.summary.get("missing")}
                 for d, w, t in jobs],
        "trained": trained,
        "convergence": {k: v for k, v in convergence.items() if k != "models"},
        "models": convergence["models"],
        "learning_curves": None if curves is None else str(curves),
        "parallel": parallel,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    if rank == 0:
        atomic_write_text(run_dir / "train_summary.json", json.dumps(summary, indent=2, sort_keys=True, default=str))
        print(_format_summary(summary), flush=True)
    return summary


def _format_summary(s: Mapping[str, Any]) -> str:
    lines = ["thor2-train summary", f"  library      {s['library_dir']}"]
    for j in s["jobs"]:
        lines.append(f"  {j['family']}/{j['view_set']:<6} L_max={j['max_layers']} trained {j['trained'] or '-'} "
                     f"skipped {j['skipped'] or '-'}  samples {j['samples']} (missing {j['missing_samples']}), "
                     f"non-finite values replaced "
                     f"{'(not counted: nothing to train)' if j['nonfinite_replaced'] is None else j['nonfinite_replaced']}")
    # each trained group's line (its models' eval-mode validation accuracy, the verdict) was printed as it finished;
    # every model's figures are in train_summary.json ("models") and its model.json
    conv = dict(s["convergence"], models=s.get("models", []))
    lines += ["  " + ln for ln in format_not_converged(conv)]
    if s.get("learning_curves"):
        lines.append(f"  curves       {s['learning_curves']}")
    lines.append(f"  seconds      {s['seconds']:.1f}")
    return "\n".join(lines)
