"""The ``thor2-eval`` app: a trained library × a frame dataset -> one evaluation run folder (docs/eval.md).

``thor2exp.cli.evaluate`` (Hydra, ``config_name="eval_app"``) calls :func:`run_eval`; tests call it in-process.

1. the library (``library=`` a thor2-train run folder or its library folder) is loaded without Hydra;
2. :class:`~thor2exp.data.datamodules.EvalDataModule` prepares (``prepare=true``) or only loads the evaluation
   descriptor cache; a second method / ablation on the same descriptors reuses that entry (content key);
3. the library's descriptor and colour-network keys must equal the evaluation cache's (an error names both);
4. with ``vit=<thor2-vit model or run folder>``: the ViT predicts the crops of the same objects
   (:func:`~thor2exp.eval.vit.vit_method`, crop cache beside the descriptor cache) and becomes the method ``vit``;
   every method is then scored on the objects all of them decide (docs/eval.md);
5. ``trainer.predict`` of :class:`~thor2exp.eval.module.EvalModule` fills the per-set softmax batch by batch; the
   decision of every method runs once over all objects;
6. ``predictions.csv``, ``metrics.json``, ``figures/`` and ``eval_summary.json`` are written; the per-condition
   table is printed.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping

from ..config import build_params, to_plain
from ..errors import ConfigError, require_keys
from ..runinfo import atomic_write_text, write_run_info
from .evaluate import EvalParams
from .library import LibraryPredictor, check_library_keys, descriptor_key_of, resolve_library_dir
from .module import EvalModule, objects_from_records
from .outputs import format_table, write_outputs
from .rules import resolve_rules

__all__ = ["run_eval"]

_APP_KEYS = ("paths", "dataset", "descriptor", "colornet", "hydra", "library", "cache_dir", "eval", "rules", "prepare",
             "prepare_workers", "batch_size", "frames_per_unit", "figures", "scenes_per_condition", "scene_method",
             "progress", "expect_weights", "ablation", "vit", "vit_batch_size", "bn_statistics")


def _load_library(path: str | Path, bn_statistics: str = "trained"):
    from ..models.library import ModelLibrary

    return ModelLibrary.load(resolve_library_dir(path), bn_statistics=bn_statistics)


def run_eval(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Evaluate the configured methods; write and return the summary (raises ConfigError on bad input)."""
    t0 = time.perf_counter()
    c = dict(to_plain(cfg) or {})
    c.pop("hydra", None)
    c.pop("paths", None)  # conf/paths (where run folders go); the app reads cache_dir
    require_keys(c, _APP_KEYS, "eval_app")
    for key in ("library", "dataset", "cache_dir"):
        if c.get(key) in (None, "", "???"):
            raise ConfigError(f"eval_app.{key}: required (e.g. {key}=...)")
    dataset = dict(c["dataset"])
    if dataset.get("root") in (None, "", "???"):
        raise ConfigError("dataset.root: set the evaluation dataset folder, e.g. dataset.root=/data/uwis")
    params = build_params(EvalParams, c.get("eval") or {}, "eval")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)

    lib = _load_library(c["library"], str(c.get("bn_statistics") or "trained"))
    predictor = LibraryPredictor(lib)
    for f in params.families:
        predictor.per_layer_dim(f)  # the library must hold the family (error names it)
    want_w = c.get("expect_weights")
    if want_w is not None:
        # the recipe's selection (model.json's top-level "weights" names the weights file, see models.library)
        have = sorted({str((lib[k].info.get("train") or {}).get("weights")) for k in lib})
        if have != [str(want_w)]:
            raise ConfigError(f"expect_weights={want_w}: the library {lib.root} holds models with weights {have}; "
                              f"train it with train.weights={want_w}")

    from ..data.datamodules import EvalDataModule

    colornet = c.get("colornet") or None
    if "m2" in params.families and colornet is None:
        raise ConfigError("methods with M2 (m2_only, thor2) need TOPS2: keep a colour network (colornet=default)")
    dm = EvalDataModule(dataset, str(c["cache_dir"]), descriptor=c.get("descriptor"), colornet=colornet,
                        layers=predictor.max_layers, batch_size=int(c.get("batch_size", 1024)),
                        prepare_workers=int(c.get("prepare_workers", 1)), progress=bool(c.get("progress", False)),
                        strict=bool(params.strict), frames_per_unit=c.get("frames_per_unit", 64))
    report = None
    if bool(c.get("prepare", True)):
        dm.prepare_data()
        report = dm.prepare_report
    dm.setup("predict")
    summ = dm.summary()
    if not dm.records:
        raise ConfigError(f"the evaluation dataset {dataset.get('root')} gave no objects with descriptors "
                          f"(excluded: {summ['excluded_by_reason'] or 'none'}; cache {summ['cache']}); nothing to "
                          f"evaluate, no metrics written")
    eval_where = str(dm.entry.path)
    keys = check_library_keys(lib, params.families, descriptor_key_of(dm.entry.meta["config"]["describe"]),
                              dm.entry.meta.get("upstream"), eval_where)
    possible, rules = resolve_rules(c.get("rules"), predictor.class_names)
    rule_info = {"mode": (c.get("rules") or {}).get("mode", "auto"), **(rules.to_dict() if rules else {})}
    objects = objects_from_records(dm.records)
    external = {}
    if c.get("vit") not in (None, ""):
        from .vit import vit_method

        external["vit"] = vit_method(c["vit"], objects, predictor.class_names, dataset, str(c["cache_dir"]),
                                     batch_size=int(c.get("vit_batch_size") or 32),
                                     prepare=bool(c.get("prepare", True)),
                                     prepare_workers=int(c.get("prepare_workers", 1)),
                                     progress=bool(c.get("progress", False)), strict=bool(params.strict),
                                     frames_per_unit=c.get("frames_per_unit", 64))
    module = EvalModule(predictor, objects, params, possible, predictor.max_layers,
                        extra_excluded=summ["excluded_by_reason"], rule_info=rule_info, external=external)

    import lightning as L

    trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=bool(c.get("progress", False)), enable_model_summary=False)
    t1 = time.perf_counter()
    trainer.predict(module, dataloaders=dm.predict_dataloader(), return_predictions=False)
    res = module.result
    if trainer.interrupted or res is None:
        raise KeyboardInterrupt("thor2-eval was interrupted before the decision; nothing was written")
    res.metrics["keys"] = keys
    res.metrics["library"] = str(lib.root)
    res.metrics["cache"] = eval_where
    res.metrics["bn_statistics"] = str(c.get("bn_statistics") or "trained")
    reader = dm.stage().reader() if c.get("figures", True) and int(c.get("scenes_per_condition", 2)) > 0 else None
    frames = None
    if reader is not None:
        fids = sorted({o.frame_id for o in objects})
        frames = {fid: (lambda fid=fid: reader.load(fid)) for fid in fids}
    write_run_info(run_dir, c)
    paths = write_outputs(res, run_dir, figures=bool(c.get("figures", True)), frames=frames,
                          scenes_per_condition=int(c.get("scenes_per_condition", 2)),
                          scene_method=c.get("scene_method"))
    summary = {"library": str(lib.root), "cache": eval_where, "methods": list(res.methods),
               "evaluated": res.metrics["counts"]["evaluated"], "excluded": res.metrics["counts"]["excluded_by_reason"],
               "prepare": None if report is None else {"units_computed": report.units_computed,
                                                       "units_reused": report.units_reused,
                                                       "units_total": report.units_total},
               "accuracy": {m: d["accuracy"]["All"]["All"]["accuracy"] for m, d in res.metrics["methods"].items()},
               "files": paths, "seconds": {"total": round(time.perf_counter() - t0, 3),
                                           "decide": round(time.perf_counter() - t1, 3)}}
    atomic_write_text(run_dir / "eval_summary.json", json.dumps(summary, indent=2, sort_keys=True, default=str))
    print(format_table(res.metrics), flush=True)
    return summary
