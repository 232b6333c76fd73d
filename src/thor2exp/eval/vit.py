"""The RGB-D ViT baseline as a method of the evaluation module (``thor2-eval ... vit=<folder>``).

:func:`vit_method` predicts the crops of the same instances of the same frames as the descriptor path (the crop
cache :class:`~thor2exp.data.crops.FrameCropStage` of the evaluation dataset, with the crop parameters the ViT was
trained with) and returns an :class:`~thor2exp.eval.evaluate.ExternalMethod` aligned with the evaluation's
objects by (frame id, instance id). An object without a ViT crop gets no prediction and the reason the crop stage
recorded (``empty_mask``, ``corrupt_input``, ...; ``no_crop`` when the crop cache does not hold it at all);
:func:`~thor2exp.eval.evaluate.finish_evaluation` then excludes it for every method (``vit:<reason>``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import ConfigError
from .evaluate import ExternalMethod, ObjectInfo

__all__ = ["resolve_vit_dir", "vit_method"]


def resolve_vit_dir(path: str | Path) -> Path:
    """A ViT model folder (``model.json`` + ``model.safetensors``) from ``vit=``: the folder itself, or a
    ``thor2-vit`` run folder whose ``vit_summary.json`` names it."""
    from ..models.vit_app import MODEL_JSON

    p = Path(path)
    if (p / MODEL_JSON).is_file():
        return p
    summ = p / "vit_summary.json"
    if summ.is_file():
        try:
            d = json.loads(summ.read_text()).get("model_dir")
        except ValueError as e:
            raise ConfigError(f"{summ}: unreadable ViT summary ({e}); pass the model folder instead") from e
        if d and (Path(d) / MODEL_JSON).is_file():
            return Path(d)
        raise ConfigError(f"vit={p}: its vit_summary.json names no finished model folder (a fast_dev_run?); train "
                          f"the ViT with thor2-vit first")
    raise ConfigError(f"vit={p}: neither a thor2-vit model folder ({MODEL_JSON}) nor a thor2-vit run folder "
                      f"(vit_summary.json)")


def vit_method(vit: str | Path, objects: Sequence[ObjectInfo], class_names: Sequence[str],
               dataset: Mapping[str, Any], cache_dir: str | Path, batch_size: int = 32, prepare: bool = True,
               prepare_workers: int = 1, progress: bool = False, strict: bool = False,
               frames_per_unit: int | None = 64) -> ExternalMethod:
    """The ViT's label / probability for each of ``objects`` (labels as indices into ``class_names``, the
    library's classes; the ViT's classes must be the same set)."""
    from ..data.crop_datamodules import CropEvalDataModule
    from ..models.vit_app import load_vit, vit_note
    from ..models.vit_module import predict_crops

    folder = resolve_vit_dir(vit)
    model, meta = load_vit(folder)
    vit_classes = [str(c) for c in meta["class_names"]]
    if set(vit_classes) != set(class_names):
        raise ConfigError(f"vit={folder}: the ViT was trained on the classes {sorted(vit_classes)}, the library on "
                          f"{sorted(class_names)}; train both on the same view library")
    to_lib = np.array([list(class_names).index(c) for c in vit_classes], dtype=np.int64)
    dm = CropEvalDataModule(dict(dataset), str(cache_dir), crops=meta["crops"], batch_size=int(batch_size),
                            prepare_workers=int(prepare_workers), progress=bool(progress), strict=bool(strict),
                            frames_per_unit=frames_per_unit)
    if prepare:
        dm.prepare_data()
    dm.setup("predict")
    labels, probs = predict_crops(model, dm.dataset, batch_size=int(batch_size))
    got = {(r.frame_id, int(r.instance_id)): (int(to_lib[int(lb)]), float(p))
           for r, lb, p in zip(dm.records, labels, probs)}
    why: dict[tuple[str, Any], str] = {}
    for e in dm.excluded:
        iid = e.get("instance_id")
        why.setdefault((str(e["frame_id"]), None if iid is None else int(iid)), str(e["reason"]))
    n = len(objects)
    lab = np.full(n, -1, dtype=np.int64)
    prob = np.full(n, np.nan, dtype=np.float64)
    reason = [""] * n
    for i, o in enumerate(objects):
        hit = got.get((o.frame_id, int(o.instance_id)))
        if hit is not None:
            lab[i], prob[i] = hit
        else:
            reason[i] = why.get((o.frame_id, int(o.instance_id))) or why.get((o.frame_id, None)) or "no_crop"
    excluded_by_reason: dict[str, int] = {}
    for e in dm.excluded:
        excluded_by_reason[e["reason"]] = excluded_by_reason.get(e["reason"], 0) + int(e.get("count", 1))
    info = {"model_dir": str(folder), "arch": meta["model"].get("arch"), "model": meta["model"],
            "epochs": meta.get("epochs"), "crops": meta["crops"], "crop_cache": str(dm.entry.path),
            "crops_predicted": int(len(dm.records)),
            "crops_excluded_by_reason": dict(sorted(excluded_by_reason.items())),
            "note": vit_note(meta["model"], meta.get("epochs"))}
    return ExternalMethod(lab, prob, tuple(reason), info)
