"""The composed THOR2 pipeline (``thor2-run``, ``conf/run.yaml``; docs/experiments.md).

Each stage is a plain call of its own app function with a sub-config cut from the one composed config, writing
into a numbered sub-folder of the run folder:

1. ``01_colornet``  the Mapper colour network (colour-network cache: content key);
2. ``02_render``    the training views (and, ``render_job=both``, our cluttered scenes of the same objects;
   ``render_job=auto``: the scenes only when the evaluation dataset is this run's scenes folder
   ``<data_root>/scenes``); COMPLETE markers resume;
3. ``03_prepare_views`` / ``04_prepare_scenes``  descriptor caches (content keys, shared between seeds); the
   evaluation dataset's class list defaults to the library's (``render.objects``' names; ``dataset.classes: null``).
   A dataset whose declared classes (``dataset.yaml``, ``dataset.classes``) the library lacks is refused before
   stage 1; one without a class file right after stage 4, from its objects, before training (``eval.classes``:
   ``library`` = refuse, ``subset`` = score the library's classes and say so);
4. ``05_train``     the M1 / M2 library in ``<data_root>/library/<key>/seed<seed>``: ``key`` hashes everything the
   weights depend on (objects, view sphere, descriptor, colour network, model, recipe, split, families, view sets,
   layers, batch size); finished model folders are skipped by ``run_train`` itself;
5b. ``05b_vit``    (``vit.enabled``) the RGB-D ViT baseline (``thor2-vit``'s ``run_vit``) on the crops of the training
   views, in ``<data_root>/vit/<key>/seed<seed>``: ``key`` hashes the objects, the view sphere, the split and the
   ``vit`` settings; a finished model folder is loaded, not retrained. Its folder becomes the evaluation's ``vit=``;
6. ``06_eval``      the evaluation in ``<data_root>/eval/<key>``: ``key`` hashes the library key, the seed and every
   evaluation setting (with the ViT: its folder, so its key and seed); a finished one (``eval_summary.json``) is not
   recomputed. Its files are copied into the run folder;
7. ``run_summary.json`` + the printed report (what :mod:`thor2exp.experiments.aggregate` reads).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any, Mapping

from ..config import to_plain
from ..errors import ConfigError, disk_full_as_error, require_keys
from ..hashing import stable_hash
from ..runinfo import atomic_write_text, write_run_info

__all__ = ["run_pipeline", "shape_group_accuracy", "flatten_accuracy"]

_KEYS = ("experiment", "seed", "data_root", "cache_dir", "workers", "progress", "render_job", "contact", "render",
         "colornet", "descriptor", "dataset", "model", "trainer", "logger", "split", "train", "train_stage", "eval",
         "rules", "expect_weights", "eval_stage", "ablation", "paths", "hydra", "vit", "bn_statistics",
         "experiment_notes")
_TRAIN_STAGE_KEYS = ("family", "view_set", "layers", "batch_size", "num_workers", "group", "checkpoint_every_n_epochs",
                     "jobs")
_EVAL_STAGE_KEYS = ("batch_size", "frames_per_unit", "figures", "scenes_per_condition", "scene_method")
_VIT_STAGE_KEYS = ("enabled", "model", "view_set", "crops", "train", "trainer", "batch_size", "eval_batch_size")
RENDER_JOBS = ("both", "views", "auto")


def flatten_accuracy(metrics: Mapping[str, Any]) -> dict[str, dict[str, float | None]]:
    """``{method: {condition column: accuracy}}`` from a metrics.json document (``All``, ``occlusion=1``, ...)."""
    out: dict[str, dict[str, float | None]] = {}
    for method, d in metrics["methods"].items():
        row: dict[str, float | None] = {}
        for group, values in d["accuracy"].items():
            for value, cell in values.items():
                row["All" if group == "All" else f"{group}={value}"] = cell["accuracy"]
        out[method] = row
    return out


def shape_group_accuracy(metrics: Mapping[str, Any], groups: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    """Accuracy per method over the objects whose class is in a same-shape / different-colour group.

    ``groups`` maps class -> shape group; only groups with two or more of the evaluation's classes count. Pooled
    from the per-class correct / n of metrics.json (micro-average over those objects)."""
    members: dict[str, list[str]] = {}
    known = set(metrics["class_names"])
    for cls, g in groups.items():
        if cls not in known:
            continue
        members.setdefault(g, []).append(cls)
    multi = {g: sorted(v) for g, v in members.items() if len(v) >= 2}
    out: dict[str, dict[str, Any]] = {}
    for method, d in metrics["methods"].items():
        pc = d["per_class"]
        cols: dict[str, Any] = {}
        tot_k = tot_n = 0
        for g, classes in sorted(multi.items()):
            k = sum(int(pc.get(c, {}).get("correct", 0)) for c in classes)
            n = sum(int(pc.get(c, {}).get("n", 0)) for c in classes)
            cols[f"shape:{g}"] = {"accuracy": None if n == 0 else k / n, "n": n, "correct": k, "classes": classes}
            tot_k, tot_n = tot_k + k, tot_n + n
        cols["same_shape_groups"] = {"accuracy": None if tot_n == 0 else tot_k / tot_n, "n": tot_n, "correct": tot_k,
                                     "classes": sorted(c for v in multi.values() for c in v)}
        out[method] = cols
    return out


def _procedural_groups(objects_cfg: Mapping[str, Any]) -> dict[str, str]:
    if (objects_cfg or {}).get("source") != "procedural":
        return {}
    from ..render.procedural import procedural_objects

    return {o.name: str(o.info["shape_group"]) for o in procedural_objects(int(objects_cfg.get("seed", 0)))}


def _training_descriptor(descriptor: Any) -> Any:
    """The descriptor config as training uses it: without ``view.occlusion_flip`` (test time only), so the
    ``no_object_unity`` ablation reuses the library trained with the default descriptors."""
    if not isinstance(descriptor, Mapping) or not isinstance(descriptor.get("view"), Mapping):
        return descriptor
    view = {k: v for k, v in descriptor["view"].items() if k != "occlusion_flip"}
    return dict(descriptor, view=view)


def run_pipeline(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Run (or skip) every stage of the composed pipeline; write and return ``run_summary.json``."""
    from ..color.app import run_colornet
    from ..data.app import run_prepare
    from ..eval.app import run_eval
    from ..models.app import run_train
    from ..render.app import run_render

    t_start = time.perf_counter()
    c = dict(to_plain(cfg) or {})
    c.pop("hydra", None)
    require_keys(c, _KEYS, "run")
    c.pop("paths", None)
    require_keys(c.get("train_stage") or {}, _TRAIN_STAGE_KEYS, "run.train_stage")
    require_keys(c.get("eval_stage") or {}, _EVAL_STAGE_KEYS, "run.eval_stage")
    vit_cfg = dict(c.get("vit") or {"enabled": False})
    require_keys(vit_cfg, _VIT_STAGE_KEYS, "run.vit")
    for key in ("data_root", "cache_dir"):
        if c.get(key) in (None, "", "???"):
            raise ConfigError(f"run.{key}: required, e.g. {key}=outputs/run_data")
    seed = c.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"run.seed={seed!r}: a non-negative integer")
    workers = c.get("workers")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"run.workers={workers!r}: must be an integer >= 1")
    if c.get("render_job") not in RENDER_JOBS:
        raise ConfigError(f"run.render_job={c.get('render_job')!r}: choose one of {list(RENDER_JOBS)}")
    dataset = dict(c.get("dataset") or {})
    if dataset.get("root") in (None, "", "???"):
        raise ConfigError("dataset.root: set the evaluation dataset folder (e.g. dataset.root=/data/uwis)")
    progress = bool(c.get("progress", True))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_info(run_dir, c)

    data_root, cache_dir = Path(c["data_root"]), Path(c["cache_dir"])
    views_root, scenes_root = data_root / "views", data_root / "scenes"
    timings: dict[str, float] = {}
    skipped: list[str] = []

    for note in c.get("experiment_notes") or []:
        print(f"thor2-run [{c['experiment']}]: NOTE: {note}", flush=True)

    def stage(name: str, fn, sub_cfg: Mapping[str, Any]) -> dict[str, Any]:
        print(f"\n=== thor2-run [{c['experiment']} seed={seed} ablation={c['ablation']}]: {name} ===", flush=True)
        t0 = time.perf_counter()
        out = fn(sub_cfg, run_dir / name)
        timings[name] = round(time.perf_counter() - t0, 3)
        return out

    # The evaluation's class list = the library's = render.objects' names (thor2-eval defaults to the same, so
    # stage 04 and the evaluation share one descriptor cache entry); a dataset declaring classes the library
    # lacks is refused now, before anything is rendered or computed.
    from ..config import build_params, user_path
    from ..eval.app import dataset_with_library_classes
    from ..render.objects import ObjectSetParams, load_object_set

    objects_params = build_params(ObjectSetParams, (c.get("render") or {}).get("objects") or {}, "render.objects")
    if objects_params.manifest is not None:
        objects_params = dataclasses.replace(objects_params, manifest=user_path(objects_params.manifest,
                                                                                "render.objects.manifest"))
    library_classes = tuple(o.name for o in load_object_set(objects_params))
    eval_dataset, declared = dataset_with_library_classes(dataset, library_classes, str((c.get("eval") or {}).get(
        "classes", "library")))
    render_job = c["render_job"]
    if render_job == "auto":  # our scenes only when they are what gets evaluated
        own = Path(str(dataset["root"])).absolute() == scenes_root.absolute()
        render_job = "both" if own else "views"
        print(f"render_job=auto: the evaluation dataset {dataset['root']} is "
              + ("this run's scenes folder: rendering the training views and the scenes of the same objects" if own
                 else "not this run's scenes folder: rendering the training views only"), flush=True)
    colornet = stage("01_colornet", run_colornet, {
        "colornet": c.get("colornet"), "cache_dir": str(cache_dir / "colornet"), "plot": True,
        "workers": workers, "progress": progress})
    render = stage("02_render", run_render, {
        "job": render_job, "views_root": str(views_root), "scenes_root": str(scenes_root), "workers": workers,
        "progress": progress, "overwrite": False, "contact": c.get("contact") or {}, "render": c.get("render") or {}})
    common = {"descriptor": c.get("descriptor"), "colornet": c.get("colornet"), "cache_dir": str(cache_dir),
              "workers": workers, "shard": None, "strict": False, "verify": "checksum", "assemble_only": False,
              "progress": progress}
    views = stage("03_prepare_views", run_prepare, dict(common, dataset={
        "_target_": "thor2exp.data.synthetic.SyntheticLibrary", "root": str(views_root)}))
    from ..data.synthetic import SyntheticLibrary

    if tuple(SyntheticLibrary(views_root, require_complete=False).classes) != library_classes:
        raise ConfigError(f"{views_root}: the view library's classes differ from render.objects' "
                          f"{list(library_classes)}; render into another data_root")
    scenes = stage("04_prepare_scenes", run_prepare, dict(common, dataset=eval_dataset))
    # a dataset without a class file (real UW-IS, OCID): its objects tell, now, before the library is trained
    from ..eval.app import check_prepared_classes

    check_prepared_classes(scenes["entries"][-1]["path"], library_classes, declared,
                           str((c.get("eval") or {}).get("classes", "library")))

    ts = dict(c["train_stage"])
    render_cfg = c.get("render") or {}
    lib_key = stable_hash("library-v2", render_cfg.get("objects"), render_cfg.get("views"),
                          _training_descriptor(c.get("descriptor")),
                          c.get("colornet"), c.get("model"), c.get("train"), c.get("split"),
                          {k: ts[k] for k in ("family", "view_set", "layers", "batch_size")}, length=12)
    library_dir = data_root / "library" / lib_key / f"seed{seed}"
    train = stage("05_train", run_train, {
        "dataset": {"_target_": "thor2exp.data.synthetic.SyntheticLibrary", "root": str(views_root),
                    "require_complete": True, "check_files": False},
        "descriptor": c.get("descriptor"), "colornet": c.get("colornet"), "model": c.get("model"),
        "train": c.get("train"), "trainer": c.get("trainer"), "logger": c.get("logger"), "family": ts["family"],
        "view_set": ts["view_set"], "layers": ts["layers"], "library_dir": str(library_dir),
        "cache_dir": str(cache_dir), "seed": seed, "split": c.get("split"), "batch_size": ts["batch_size"],
        "num_workers": ts["num_workers"], "group": ts["group"], "prepare": True, "prepare_workers": workers,
        "progress": progress, "checkpoint_every_n_epochs": ts["checkpoint_every_n_epochs"], "jobs": ts.get("jobs", 1)})
    if not train.get("trained"):
        skipped.append("05_train")

    vit = None
    if vit_cfg.get("enabled"):
        from ..models.vit_app import run_vit

        vkey = stable_hash("vit-v1", render_cfg.get("objects"), render_cfg.get("views"), c.get("split"),
                           {k: vit_cfg.get(k) for k in ("model", "view_set", "crops", "train", "batch_size")},
                           length=12)
        vit = stage("05b_vit", run_vit, {
            "dataset": {"_target_": "thor2exp.data.synthetic.SyntheticLibrary", "root": str(views_root)},
            "model": vit_cfg.get("model"), "name": vkey, "output_root": str(data_root / "vit"),
            "cache_dir": str(cache_dir), "seed": seed, "view_set": vit_cfg.get("view_set", "all"), "objects": None,
            "real": None, "eval_dataset": {"_target_": None}, "crops": vit_cfg.get("crops"), "split": c.get("split"),
            "train": vit_cfg.get("train"), "trainer": vit_cfg.get("trainer"), "logger": {"name": "csv"},
            "batch_size": int(vit_cfg.get("batch_size", 32)),
            "eval_batch_size": int(vit_cfg.get("eval_batch_size", 64)), "num_workers": 0,
            "prepare_workers": workers, "progress": progress, "strict": False})
        vit["key"] = vkey
        if not vit.get("trained"):
            skipped.append("05b_vit")

    es = dict(c["eval_stage"])
    eval_cfg = {"dataset": dataset, "descriptor": c.get("descriptor"), "colornet": c.get("colornet"),
                "library": str(library_dir), "cache_dir": str(cache_dir), "eval": c.get("eval"),
                "rules": c.get("rules"), "prepare": True, "prepare_workers": workers,
                "batch_size": es["batch_size"], "frames_per_unit": es["frames_per_unit"], "figures": es["figures"],
                "scenes_per_condition": es["scenes_per_condition"], "scene_method": es["scene_method"],
                "progress": False, "expect_weights": c.get("expect_weights"), "ablation": c.get("ablation"),
                "views_root": str(views_root)}
    if vit is not None:  # only then: an evaluation without the ViT keeps its key
        eval_cfg.update(vit=vit["model_dir"], vit_batch_size=int(vit_cfg.get("eval_batch_size", 64)))
    if c.get("bn_statistics", "trained") != "trained":  # only then: the default evaluation keeps its key
        eval_cfg["bn_statistics"] = c["bn_statistics"]
    # eval-v2: metrics.json gained the fusion diagnostics and figures/fusion.png (issue 22), so a finished
    # evaluation of an earlier version is redone once (seconds; the library and the descriptors are reused).
    # views_root follows data_root, like the library: not part of the key
    eval_key = stable_hash("eval-v2", lib_key, seed, {k: v for k, v in eval_cfg.items()
                                                        if k not in ("progress", "prepare_workers", "library",
                                                                     "cache_dir", "views_root")}, length=12)
    eval_dir = data_root / "eval" / eval_key
    print(f"\n=== thor2-run [{c['experiment']} seed={seed} ablation={c['ablation']}]: 06_eval ===", flush=True)
    t0 = time.perf_counter()
    if (eval_dir / "eval_summary.json").is_file():
        skipped.append("06_eval")
        print(f"reusing the finished evaluation {eval_dir}", flush=True)
    else:
        tmp = eval_dir.with_name(eval_dir.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        run_eval(eval_cfg, tmp)
        shutil.rmtree(eval_dir, ignore_errors=True)
        tmp.rename(eval_dir)
    with disk_full_as_error(run_dir / "06_eval"):
        shutil.copytree(eval_dir, run_dir / "06_eval", dirs_exist_ok=True)
    timings["06_eval"] = round(time.perf_counter() - t0, 3)
    metrics = json.loads((eval_dir / "metrics.json").read_text())

    groups = _procedural_groups(render_cfg.get("objects") or {})
    summary = {
        "experiment": c["experiment"], "seed": seed, "ablation": c["ablation"],
        "dataset": {"target": dataset.get("_target_"), "root": str(dataset.get("root"))},
        "class_names": metrics["class_names"], "keys": metrics.get("keys"),
        "library": {"key": lib_key, "dir": str(library_dir)}, "eval": {"key": eval_key, "dir": str(eval_dir)},
        "train": {"convergence": train.get("convergence"), "models": train.get("models"),
                  "learning_curves": train.get("learning_curves"),
                  "recipe": {"train": c.get("train"), "batch_size": ts["batch_size"]}},
        "experiment_notes": list(c.get("experiment_notes") or []),
        "accuracy": flatten_accuracy(metrics),
        "shape_groups": shape_group_accuracy(metrics, groups) if groups else {},
        "counts": metrics["counts"],
        "mcnemar": metrics.get("mcnemar") or {},
        "rules": _rules_line((metrics.get("settings") or {}).get("rules") or {}, metrics["class_names"]),
        "classes": metrics.get("classes"),
        "vit": None if vit is None else {"key": vit["key"], "dir": vit["model_dir"], "trained": vit.get("trained"),
                                         "val_acc": (vit.get("metrics") or {}).get("val/acc")},
        "notes": [f"{m}: {info['note']}" for m, info in sorted((metrics.get("external") or {}).items())
                  if info.get("note")],
        "colornet": {k: colornet.get(k) for k in ("n_regions", "n_edges", "coverage")},
        "descriptors": {"training": views.get("descriptors"), "scenes": scenes.get("descriptors"),
                        "training_skipped": views.get("skipped"), "scenes_skipped": scenes.get("skipped")},
        "rendered": {k: (v or {}).get("rendered") for k, v in render.items() if isinstance(v, dict)},
        "stages_reused": skipped,
        "seconds": dict(timings, total=round(time.perf_counter() - t_start, 3)),
    }
    atomic_write_text(run_dir / "run_summary.json", json.dumps(summary, indent=2, sort_keys=True, default=str))
    print(_report(summary, run_dir), flush=True)
    return summary


def _rules_line(rules: Mapping[str, Any], class_names) -> str:
    """metrics.json's rule settings as thor2-eval prints them (which codes, from where)."""
    from ..eval.rules import RuleCodes, describe_rules

    rc = None if not rules.get("source") else RuleCodes({k: tuple(v) for k, v in (rules.get("codes") or {}).items()},
                                                         str(rules["source"]))
    return describe_rules(rc, str(rules.get("mode", "none")), class_names)[len("rule codes: "):]


def _pct(x: Any) -> str:
    return "  n/a" if x is None else f"{100 * float(x):5.1f}"


def _report(s: Mapping[str, Any], run_dir: Path) -> str:
    lines = ["", f"=== thor2-run summary: experiment={s['experiment']} seed={s['seed']} ablation={s['ablation']} ===",
             *[f"NOTE               {n}" for n in s.get("experiment_notes") or []]]
    conv = (s.get("train") or {}).get("convergence") or {}
    if conv:
        k, n, u = conv.get("n_not_converged", 0), conv.get("n_models", 0), conv.get("n_unknown", 0)
        lines.append(f"models             {n - k - u} of {n} converged, {k} not_converged"
                     + (f", {u} without convergence figures" if u else "")
                     + (": " + ", ".join(b["model"] for b in conv.get("not_converged", [])) if k else ""))
    lines += [
             f"objects evaluated  {s['counts']['evaluated']} (excluded {s['counts']['excluded']})",
             f"descriptors        training {s['descriptors']['training']}, scenes {s['descriptors']['scenes']}"]
    for m, row in s["accuracy"].items():
        extra = ""
        if s["shape_groups"]:
            extra = f"   same-shape groups {_pct(s['shape_groups'][m]['same_shape_groups']['accuracy'])} %"
        lines.append(f"{m:<10} All {_pct(row.get('All'))} %{extra}")
    for note in s.get("notes") or []:
        lines.append(f"note               {note}")
    lines.append(f"rule codes         {s.get('rules')}")
    cls = s.get("classes") or {}
    if cls:
        scored = cls.get("scored") or []
        lines.append(f"classes            {'SUBSET (eval.classes=subset): ' if cls.get('policy') == 'subset' else ''}"
                     f"scored {len(scored)} of the library's {len(cls.get('library') or [])} classes {scored}"
                     + (f"; not in the library, not scored: {cls['not_in_library']}" if cls.get("not_in_library")
                        else ""))
    lines += [f"reused stages      {', '.join(s['stages_reused']) or 'none'}", f"run folder         {run_dir}",
              "seconds            " + ", ".join(f"{k}={v:.1f}" for k, v in s["seconds"].items())]
    return "\n".join(lines)
