"""The ``thor2-eval`` app: a trained library × a frame dataset -> one evaluation run folder (docs/eval.md).

``thor2exp.cli.evaluate`` (Hydra, ``config_name="eval_app"``) calls :func:`run_eval`; tests call it in-process.

1. the library (``library=`` a thor2-train run folder or its library folder) is loaded without Hydra;
2. :class:`~thor2exp.data.datamodules.EvalDataModule` prepares (``prepare=true``) or only loads the evaluation
   descriptor cache; a second method / ablation on the same descriptors reuses that entry (content key);
3. the library's descriptor and colour-network keys must equal the evaluation cache's (an error names both);
4. with ``vit=<thor2-vit model or run folder>``: the ViT predicts the crops of the same objects
   (:func:`~thor2exp.eval.vit.vit_method`, crop cache beside the descriptor cache) and becomes the method ``vit``;
   every method is then scored on the objects all of them decide (docs/eval.md);
5. :func:`~thor2exp.eval.module.predict` (the hooks of ``trainer.predict`` without a Lightning Trainer: nothing is
   trained, so nothing of the Trainer's set-up is needed or printed) runs :class:`~thor2exp.eval.module.EvalModule`,
   which fills the per-set softmax batch by batch; the decision of every method runs once over all objects;
6. ``predictions.csv``, ``metrics.json``, ``figures/`` and ``eval_summary.json`` are written; the per-condition
   table is printed.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

from ..config import build_params, to_plain
from ..errors import ConfigError, require_keys
from ..runinfo import atomic_write_text, write_run_info
from .decision import FITTED_FUSIONS
from .evaluate import EvalParams
from .library import LibraryPredictor, check_library_keys, descriptor_key_of, library_dimensions, resolve_library_dir
from .module import EvalModule, objects_from_records, predict
from .outputs import format_table, write_outputs
from .rules import describe_rules, resolve_rules

__all__ = ["run_eval", "dataset_with_library_classes", "check_dataset_objects", "check_prepared_classes",
           "describe_classes"]

_APP_KEYS = ("paths", "dataset", "descriptor", "colornet", "hydra", "library", "cache_dir", "eval", "rules", "prepare",
             "prepare_workers", "batch_size", "frames_per_unit", "figures", "scenes_per_condition", "scene_method",
             "progress", "expect_weights", "ablation", "vit", "vit_batch_size", "bn_statistics", "views_root")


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

    lib_classes = tuple(predictor.class_names)
    dataset, declared = dataset_with_library_classes(dataset, lib_classes, params.classes)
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
    class_info = check_dataset_objects([(x.reason, x.class_name, x.count) for x in dm.excluded],
                                       [r.class_name for r in dm.records], lib_classes, declared, params.classes)
    if not dm.records:
        raise ConfigError(f"the evaluation dataset {dataset.get('root')} gave no objects with descriptors "
                          f"(excluded: {summ['excluded_by_reason'] or 'none'}; cache {summ['cache']}); nothing to "
                          f"evaluate, no metrics written")
    eval_where = str(dm.entry.path)
    keys = check_library_keys(lib, params.families, descriptor_key_of(dm.entry.meta["config"]["describe"]),
                              dm.entry.meta.get("upstream"), eval_where)
    possible, rules = resolve_rules(c.get("rules"), predictor.class_names, **library_dimensions(lib.root, lib_classes))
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
    fit = None
    if "thor2" in params.methods and params.fusion in FITTED_FUSIONS:  # from the library's validation rows only
        from .validation import library_fit, resolve_views_root

        fit = library_fit(lib, predictor, resolve_views_root(c.get("views_root"), c["library"]), colornet,
                          str(c["cache_dir"]))
    module = EvalModule(predictor, objects, params, possible, predictor.max_layers,
                        extra_excluded=summ["excluded_by_reason"], rule_info=rule_info, external=external, fit=fit)

    t1 = time.perf_counter()
    res = predict(module, dm.predict_dataloader(), progress=bool(c.get("progress", False)))  # no Trainer: no training
    res.metrics["keys"] = keys
    class_info["scored"] = [n for n in lib_classes if n in {res.objects[int(r)].class_name for r in res.rows}]
    res.metrics["classes"] = class_info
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
               "rules": None if rules is None else rules.source, "classes": class_info,
               "files": paths, "seconds": {"total": round(time.perf_counter() - t0, 3),
                                           "decide": round(time.perf_counter() - t1, 3)}}
    atomic_write_text(run_dir / "eval_summary.json", json.dumps(summary, indent=2, sort_keys=True, default=str))
    print(format_table(res.metrics), flush=True)
    print(describe_rules(rules, rule_info["mode"], lib_classes), flush=True)
    print(describe_classes(class_info), flush=True)
    return summary


def dataset_with_library_classes(dataset: Mapping[str, Any], lib_classes: tuple[str, ...], policy: str
                                 ) -> tuple[dict[str, Any], tuple[str, ...] | None]:
    """The dataset config with its class list defaulting to the library's (``classes: null`` -> the library's,
    so the reader maps every object onto the library's classes), and the class list the dataset itself declares
    (its ``classes``, or ``dataset.yaml``'s; None when only its objects can tell).

    A declared class that the library lacks (after the dataset's aliases) raises :class:`ConfigError` naming both
    lists, before any descriptor is computed, with ``policy="library"`` (``eval.classes``); with ``subset`` it is
    kept in the reader's list after the library's, so its objects are read, described and listed as
    ``unknown_class`` in predictions.csv (the evaluation scores the library's classes only)."""
    from ..data.frames import ClassMap, declared_classes
    from ..errors import UnknownClass

    out = dict(dataset)
    declared = declared_classes(out)
    lacking: list[str] = []
    if declared is not None:
        try:
            cmap = ClassMap(lib_classes, dict(out.get("aliases") or {}),
                            tuple(c for c in (out.get("ignored") or ()) if c not in lib_classes))
        except ConfigError:
            cmap = None  # a bad alias table: the reader names it
        for name in declared if cmap is not None else ():
            try:
                cmap.resolve(name)
            except UnknownClass:
                lacking.append(name)
    if lacking and policy == "library":
        raise ConfigError(
            f"the dataset's classes are not the library's: the library lacks {lacking} (dataset "
            f"{dataset.get('root')}: {list(declared)}; library: {list(lib_classes)}); train a library with "
            f"them, map them with dataset.aliases, or score only the library's classes with eval.classes=subset")
    if out.get("classes") is None:
        out["classes"] = list(lib_classes) + lacking
    return out, declared


def check_dataset_objects(excluded: Iterable[tuple[str, str | None, int]], record_classes: Iterable[str],
                          lib_classes: tuple[str, ...], declared: tuple[str, ...] | None, policy: str
                          ) -> dict[str, Any]:
    """Which dataset objects have a class the library lacks: the reader's ``unknown_class`` skips that name a class
    (``excluded`` = (reason, class name, count) per excluded object) and described objects of classes outside the
    library (``record_classes``, one per object). An error naming them and both lists with ``policy="library"``;
    with ``subset`` they stay excluded and the returned record (metrics.json ``classes``) names them."""
    lacking: dict[str, int] = {}
    for reason, name, count in excluded:  # (a library class missing from a narrower dataset.classes stays unknown)
        if reason == "unknown_class" and name and name not in lib_classes:
            lacking[name] = lacking.get(name, 0) + int(count)
    described = set()
    for name in record_classes:
        described.add(name)
        if name not in lib_classes:
            lacking[name] = lacking.get(name, 0) + 1
    lacking = dict(sorted(lacking.items()))
    seen = sorted(described | set(lacking))
    if lacking and policy == "library":
        n = sum(lacking.values())
        raise ConfigError(
            f"the dataset's classes are not the library's: {n} object(s) of class(es) the library lacks {lacking} "
            f"(dataset classes {list(declared) if declared is not None else seen}; library: {list(lib_classes)}); "
            f"train a library with them, map them with dataset.aliases, or score only the library's classes with "
            f"eval.classes=subset")
    return {"policy": policy, "library": list(lib_classes), "dataset": list(declared) if declared is not None else seen,
            "not_in_library": lacking}


def check_prepared_classes(entry_path: str | Path, lib_classes: tuple[str, ...], declared: tuple[str, ...] | None,
                           policy: str) -> dict[str, Any]:
    """:func:`check_dataset_objects` over a prepared evaluation descriptor entry (``thor2-run`` runs it right after
    preparing the evaluation descriptors, so a dataset without a class file fails before the library is trained)."""
    from ..cache import open_entry

    extras = open_entry(entry_path).extras()
    excluded = [(x.get("reason"), x.get("class_name"), int(x.get("count", 1))) for e in extras for x in e["excluded"]]
    return check_dataset_objects(excluded, [o["class_name"] for e in extras for o in e["objects"]], lib_classes,
                                 declared, policy)


def describe_classes(info: Mapping[str, Any]) -> str:
    """One line saying which classes were scored (printed by thor2-eval; ``eval.classes=subset`` says so)."""
    lib, scored = list(info["library"]), list(info.get("scored") or [])
    if info["policy"] == "subset":
        lacking = info.get("not_in_library") or {}
        return (f"classes: SUBSET (eval.classes=subset): scored {len(scored)} of the library's {len(lib)} classes "
                f"{scored}; dataset objects of classes the library lacks, not scored: {lacking or 'none'}")
    return f"classes: the library's {len(lib)} classes {lib}; objects scored in {len(scored)} of them"

