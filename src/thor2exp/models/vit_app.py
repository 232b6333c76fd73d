"""The ``thor2-vit`` app: train the RGB-D ViT baseline on crops, save it, and (optionally) predict a frame dataset.

``thor2exp.cli.vit`` (Hydra, ``config_name="vit_app"``) calls :func:`run_vit`; tests call it in-process with a
composed config. Steps:

1. the crop cache (``thor2exp.cache``) of the synthetic library and, with ``real``, of the YCB real images
   (:class:`~thor2exp.data.crop_datamodules.CropDataModule`, the descriptor DataModules' split);
2. ``lightning.seed_everything(seed)``, :class:`~thor2exp.models.vit_module.ViTModule`, a Trainer with the
   ``trainer`` settings (``precision: auto`` = ``bf16-mixed`` with CUDA, ``32-true`` on the CPU) and a
   checkpoint ``<output_root>/<name>/seed<seed>/_work/last.ckpt`` after every epoch: a rerun resumes from it;
3. a finished run writes ``model.safetensors`` + ``model.json`` (:func:`load_vit` rebuilds the model without
   Hydra) into ``<output_root>/<name>/seed<seed>/``; a rerun finding them skips training;
4. with ``eval_dataset._target_`` set: crops of that frame dataset, :func:`~thor2exp.models.vit_module.predict_crops`,
   ``vit_predictions.csv`` (``frame_id, instance_id, true_class, status, vit_label, vit_prob``) and the accuracy
   in ``vit_summary.json`` in the run folder.

``trainer.fast_dev_run=true`` runs one batch of each loop and writes no model folder.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import signal
import time
from pathlib import Path
from typing import Any, Mapping

from ..config import to_plain
from ..errors import ConfigError, require_keys
from ..interrupt import Interrupted
from ..runinfo import atomic_write_bytes, atomic_write_text, git_commit, write_run_info
from .checkpoint import AtomicCheckpointIO, checkpoint_epoch
from .console import ModelsBar, epoch_progress, quiet_lightning

__all__ = ["run_vit", "load_vit", "resolve_precision", "vit_note", "MODEL_FILE", "MODEL_JSON"]

MODEL_FILE, MODEL_JSON = "model.safetensors", "model.json"
_APP_KEYS = ("paths", "dataset", "model", "hydra", "name", "output_root", "cache_dir", "seed", "view_set", "objects", "real",
             "eval_dataset", "crops", "split", "train", "trainer", "logger", "batch_size", "eval_batch_size",
             "num_workers", "prepare_workers", "progress", "strict")
_TRAINER_KEYS = ("accelerator", "devices", "strategy", "precision", "deterministic", "log_every_n_steps",
                 "limit_train_batches", "limit_val_batches", "fast_dev_run", "enable_model_summary")
_LOGGER_KEYS = {"csv": ("name",), "none": ("name",), "wandb": ("name", "project", "mode", "entity", "group", "tags")}


def resolve_precision(precision: Any) -> Any:
    """``auto`` -> ``bf16-mixed`` when CUDA is available, else ``32-true``; anything else unchanged."""
    if precision in (None, "auto"):
        import torch

        return "bf16-mixed" if torch.cuda.is_available() else "32-true"
    return precision


def vit_note(model: Mapping[str, Any], epochs: Any) -> str | None:
    """The warning printed beside every ViT result that is not the paper's pretrained ViT-B/16 (None for a
    ViT-B/16 loaded from weights). ``model``: ViTParams fields; ``epochs``: how long it was trained."""
    arch, weights = str(model.get("arch")), model.get("weights")
    if arch == "vit_base_patch16_224" and weights:
        return None
    d = [f"{k} {model[k]}" for k in ("embed_dim", "depth", "num_heads") if model.get(k)]
    size = f", {model.get('img_size')} px crops" if model.get("img_size") not in (None, 224) else ""
    return (f"a {arch.split('_')[1]} ViT ({', '.join(d) + ', ' if d else ''}"
            f"{'random init' if not weights else 'weights ' + str(weights)}{size}, {epochs} epochs) is not the "
            f"paper's pretrained ViT-B/16; its accuracy is not comparable to the paper's RGB-D ViT rows")


def _trainer_kwargs(trainer: Mapping[str, Any] | None) -> dict[str, Any]:
    t = dict(to_plain(trainer) or {})
    require_keys(t, _TRAINER_KEYS, "trainer")
    t["precision"] = resolve_precision(t.get("precision"))
    for k in ("limit_train_batches", "limit_val_batches"):
        if t.get(k) is None:
            t.pop(k, None)
    return t


def _logger(cfg: Mapping[str, Any] | None, save_dir: Path):
    c = dict(to_plain(cfg) or {"name": "csv"})
    name = c.get("name", "csv")
    if name not in _LOGGER_KEYS:
        raise ConfigError(f"logger.name={name!r}: choose one of {sorted(_LOGGER_KEYS)}")
    require_keys(c, _LOGGER_KEYS[name], f"logger ({name})")
    if name == "none":
        return False
    if name == "csv":
        from lightning.pytorch.loggers import CSVLogger

        return CSVLogger(save_dir=str(save_dir), name="csv")
    from lightning.pytorch.loggers import WandbLogger

    return WandbLogger(project=c.get("project", "thor2exp"), mode=c.get("mode", "offline"), entity=c.get("entity"),
                       group=c.get("group"), tags=list(c.get("tags") or []), save_dir=str(save_dir))


def _epoch_checkpoint(path: Path):
    import lightning as L

    class EpochCheckpoint(L.Callback):
        """``last.ckpt`` after every training epoch, written atomically (temporary file + rename)."""

        def on_train_epoch_end(self, trainer, module) -> None:
            if trainer.fast_dev_run:
                return
            # optimizer + loops too: a rerun resumes; atomic through the Trainer's AtomicCheckpointIO plugin
            trainer.save_checkpoint(str(path), weights_only=False)

    return EpochCheckpoint()


def _vit_kept(ckpt: Path, out_dir: Path, epochs: int) -> str:
    """What an interrupted thor2-vit kept (checked on disk)."""
    if ckpt.is_file():
        n = checkpoint_epoch(ckpt)
        return f"checkpoint {ckpt} (after epoch {'?' if n is None else n} of {epochs}); the model folder {out_dir} " \
               f"is written when training ends"
    return f"no checkpoint written yet (the first one comes after epoch 1): a rerun starts {out_dir} afresh"


def load_vit(folder: str | Path):
    """(RGBDViT, model.json dict) of a finished ``thor2-vit`` model folder (no Hydra, no pickle). The weights
    must have the SHA-256 recorded in ``model.json`` (folders written before checksums are not checked)."""
    from safetensors.torch import load

    from .library import sha256_hex

    from ..errors import DatasetError
    from .vit import RGBDViT, ViTParams

    folder = Path(folder)
    meta_path = folder / MODEL_JSON
    if not meta_path.is_file():
        raise DatasetError(meta_path, "missing; not a finished thor2-vit model folder")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(meta_path, f"unreadable ({e}); delete {folder} and train the ViT again") from e
    if not isinstance(meta, dict):
        raise DatasetError(meta_path, f"a JSON {type(meta).__name__}, not the object a model.json is; delete "
                                      f"{folder} and train the ViT again")
    wpath = folder / MODEL_FILE
    blob = wpath.read_bytes()
    recorded = (meta.get("sha256") or {}).get(MODEL_FILE) if isinstance(meta.get("sha256"), dict) else None
    if recorded is not None and sha256_hex(blob) != recorded:
        raise DatasetError(wpath, f"SHA-256 differs from the one recorded in {meta_path}: the weights were changed "
                                  f"or corrupted after training; delete {folder} and train the ViT again")
    params = ViTParams.from_config({**meta["model"], "weights": None})
    model = RGBDViT(params, int(meta["n_classes"]))
    model.load_state_dict(load(blob))
    return model.eval(), meta


def _f(x: float) -> str:
    return f"{float(x):.6f}"


def _evaluate(c: Mapping[str, Any], vit, class_names, run_dir: Path) -> dict[str, Any]:
    import numpy as np

    from ..data.crop_datamodules import CropEvalDataModule
    from .vit_module import predict_crops

    dm = CropEvalDataModule(c["eval_dataset"], c["cache_dir"], crops=c.get("crops"),
                            batch_size=int(c.get("eval_batch_size", 64)), prepare_workers=int(c["prepare_workers"]),
                            progress=bool(c["progress"]), strict=bool(c["strict"]))
    dm.prepare_data()
    dm.setup()
    known = np.array([r.class_name in class_names for r in dm.records], dtype=bool)
    labels, probs = predict_crops(vit, dm.dataset, batch_size=dm.batch_size)
    rows, correct = [], 0
    for r, ok, lb, p in zip(dm.records, known, labels, probs):
        if not ok:
            rows.append([r.frame_id, str(r.instance_id), r.class_name, "unknown_class", "", ""])
            continue
        name = class_names[int(lb)]
        correct += name == r.class_name
        rows.append([r.frame_id, str(r.instance_id), r.class_name, "evaluated", name, _f(p)])
    for e in dm.excluded:
        rows.append([e["frame_id"], "" if e.get("instance_id") is None else str(e["instance_id"]),
                     e.get("class_name") or "", e["reason"], "", ""])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame_id", "instance_id", "true_class", "status", "vit_label", "vit_prob"])
    w.writerows(rows)
    atomic_write_text(run_dir / "vit_predictions.csv", buf.getvalue())
    n = int(known.sum())
    return {"objects": n, "accuracy": (correct / n) if n else None, "unknown_class": int((~known).sum()),
            "excluded": int(sum(int(e.get("count", 1)) for e in dm.excluded)), "skips": dm.skips.to_dict(),
            "predictions": str(run_dir / "vit_predictions.csv")}


def run_vit(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Train (or skip / resume) the ViT of the config, then optionally predict ``eval_dataset``; return the
    summary (also written to ``<run_dir>/vit_summary.json``)."""
    import lightning as L
    import torch

    t0 = time.perf_counter()
    c = dict(to_plain(cfg) or {})
    c.pop("hydra", None)
    c.pop("paths", None)
    require_keys(c, _APP_KEYS, "vit_app")
    dataset = dict(c.get("dataset") or {})
    if dataset.get("root") in (None, "", "???"):
        raise ConfigError("dataset.root: set the synthetic view library, e.g. dataset.root=outputs/default/views")
    real = c.get("real")
    if real is not None and (not isinstance(real, Mapping) or real.get("root") in (None, "", "???")):
        raise ConfigError(f"experiment {c.get('name')!r} adds real YCB images and needs your YCB real-image "
                          f"manifest: pass real.root=/path/to/ycb_real (the folder holding manifest.yaml, format "
                          f"thor2exp.ycb-real, docs/datasets.md), or use experiment=vit_synthetic")
    seed = c.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"vit_app.seed={seed!r}: a non-negative integer")
    tk = _trainer_kwargs(c.get("trainer"))
    fast = bool(tk.get("fast_dev_run"))
    from .vit import ViTParams
    from .vit_module import ViTModule, ViTTrainParams

    model_cfg, train_cfg = ViTParams.from_config(c.get("model")), ViTTrainParams.from_config(c.get("train"))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_info(run_dir, c)
    out_dir = Path(c["output_root"]) / str(c["name"]) / f"seed{seed}"
    from ..data.crop_datamodules import CropDataModule

    L.seed_everything(seed, workers=True, verbose=False)
    dm = CropDataModule(dataset["root"], c["cache_dir"], view_set=c.get("view_set", "all"), crops=c.get("crops"),
                        split=c.get("split"), real=real, objects=c.get("objects"), batch_size=int(c["batch_size"]),
                        num_workers=int(c["num_workers"]), shuffle_seed=seed,
                        prepare_workers=int(c["prepare_workers"]), progress=bool(c["progress"]),
                        strict=bool(c["strict"]))
    dm.prepare_data()
    dm.setup("fit")
    if model_cfg.img_size != dm.crops.size:
        raise ConfigError(f"model.img_size={model_cfg.img_size} differs from crops.size={dm.crops.size}; set both to "
                          f"the same side (224 for vit_*_patch16_224)")
    hparams = dict(n_classes=dm.n_classes, class_names=list(dm.class_names), model=model_cfg.to_dict(),
                   train=train_cfg.to_dict(), seed=seed)
    summary: dict[str, Any] = {"name": c["name"], "model_dir": None if fast else str(out_dir), "fast_dev_run": fast,
                               "data": dm.summary(), "precision": tk["precision"]}
    done = (out_dir / MODEL_JSON).is_file() and not fast
    if done:
        vit, meta = load_vit(out_dir)
        if meta.get("hparams") != json.loads(json.dumps(hparams)):
            raise ConfigError(f"{out_dir} holds a ViT trained with other settings; use another name= or delete it")
        summary.update(trained=False, metrics=meta.get("metrics"))
    else:
        work = out_dir / "_work"
        work.mkdir(parents=True, exist_ok=True)
        ckpt = work / "last.ckpt"
        resume = ckpt.is_file() and not fast
        if resume:
            saved = torch.load(str(ckpt), map_location="cpu", weights_only=True).get("hyper_parameters", {})
            if {k: saved.get(k) for k in hparams} != json.loads(json.dumps(hparams)):
                raise ConfigError(f"{ckpt}: the interrupted run had other settings; delete {work} to start afresh")
        module = ViTModule(**hparams)
        logger = _logger(c.get("logger"), run_dir / "logs")
        # one progress bar for the stage (epochs, thor2exp.models.console), none of Lightning's, no boilerplate
        bar = ModelsBar(1, {0: 1}, enabled=bool(c["progress"]), desc="vit")
        try:
            with quiet_lightning():
                trainer = L.Trainer(max_epochs=train_cfg.epochs, logger=logger,
                                    callbacks=[_epoch_checkpoint(ckpt), epoch_progress(functools.partial(bar.report, 0))],
                                    enable_checkpointing=False, plugins=[AtomicCheckpointIO("output_root")],
                                    num_sanity_val_steps=0, default_root_dir=str(work), enable_progress_bar=False,
                                    **tk)
                trainer.fit(module, datamodule=dm, ckpt_path=str(ckpt) if resume else None, weights_only=True)
        except (KeyboardInterrupt, SystemExit, Interrupted) as e:
            # Lightning turns a SIGINT it catches into exit(1) and a SIGTERM into exit(0); the app runner's handler
            # raises Interrupted first. Either way: 130 / 143 and what is kept.
            from lightning.pytorch.utilities.exceptions import SIGTERMException

            signum = e.signum if isinstance(e, Interrupted) else (
                signal.SIGTERM if isinstance(e, SIGTERMException) else signal.SIGINT)
            raise Interrupted(signum, kept=_vit_kept(ckpt, out_dir, train_cfg.epochs)) from e
        finally:
            bar.close()
        if not fast and trainer.current_epoch < train_cfg.epochs:
            raise Interrupted(signal.SIGTERM, kept=_vit_kept(ckpt, out_dir, train_cfg.epochs))
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
        vit = module.vit.eval()
        summary.update(trained=True, resumed=resume, metrics=metrics)
        if not fast:
            from safetensors.torch import save

            from .library import sha256_hex

            blob = save({k: v.detach().cpu().contiguous() for k, v in vit.state_dict().items()})
            # same mode as model.json (0666 minus the umask); a full disk: DiskFullError, no temporary file left
            atomic_write_bytes(out_dir / MODEL_FILE, blob)
            meta = {"format": "thor2exp.vit", "version": 1, "hparams": hparams, "model": model_cfg.to_dict(),
                    "sha256": {MODEL_FILE: sha256_hex(blob)},
                    "n_classes": dm.n_classes, "class_names": list(dm.class_names), "crops": dm.crops.to_dict(),
                    "metrics": metrics, "epochs": trainer.current_epoch, "data": summary["data"], "git": git_commit(),
                    "seconds": round(time.perf_counter() - t0, 3)}
            atomic_write_text(out_dir / MODEL_JSON, json.dumps(meta, indent=2, sort_keys=True, default=str))
            ckpt.unlink(missing_ok=True)
            try:
                work.rmdir()
            except OSError:
                pass
    ev = dict(c.get("eval_dataset") or {})
    if ev.get("_target_"):
        summary["eval"] = _evaluate({**c, "eval_dataset": ev}, vit.float(), list(dm.class_names), run_dir)
    note = vit_note(model_cfg.to_dict(), train_cfg.epochs)
    if note:
        summary["note"] = note
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    atomic_write_text(run_dir / "vit_summary.json", json.dumps(summary, indent=2, sort_keys=True, default=str))
    print(_format(summary), flush=True)
    return summary


def _format(s: Mapping[str, Any]) -> str:
    m = s.get("metrics") or {}
    acc = m.get("val/acc")
    lines = [f"thor2-vit {s['name']}: {'fast_dev_run ' if s['fast_dev_run'] else ''}"
             f"{'trained' if s.get('trained') else 'loaded'} "
             f"(train {s['data']['train']} crops incl. {s['data']['real']} real, val {s['data']['val']}), "
             f"val/acc {'n/a' if acc is None else f'{100 * acc:.2f} %'}, precision {s['precision']}"]
    if s.get("note"):
        lines.append(f"  note         {s['note']}")
    if s.get("model_dir"):
        lines.append(f"  model        {s['model_dir']}")
    if "eval" in s:
        e = s["eval"]
        a = e["accuracy"]
        lines.append(f"  eval         {e['objects']} objects, accuracy {'n/a' if a is None else f'{100 * a:.2f} %'}, "
                     f"excluded {e['excluded']}, unknown class {e['unknown_class']} -> {e['predictions']}")
    lines.append(f"  seconds      {s['seconds']:.1f}")
    return "\n".join(lines)
