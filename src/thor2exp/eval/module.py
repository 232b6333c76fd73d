"""The evaluation as a LightningModule: ``trainer.predict`` / ``trainer.test`` over :class:`EvalDataModule`.

Each batch (``index``, ``tops``, ``tops2`` = X_Lmax rows) fills the per-set softmax of its objects
(:func:`thor2exp.eval.evaluate.predict_batch`); at the end of the epoch the decision runs once over every object
(:func:`finish_evaluation`) and the result is :attr:`EvalModule.result`. ``trainer.test`` also logs
``test/acc/<method>`` (the All accuracy). :func:`predict` runs the same hooks without a Trainer (``thor2-eval``
trains nothing, so it has no use for the Trainer's device set-up and its console lines).
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping

import lightning as L
import numpy as np

from ..errors import ConfigError
from .decision import Predictor
from .evaluate import (EvalParams, EvalPlan, EvalResult, ExternalMethod, ObjectInfo, finish_evaluation,
                       plan_evaluation, predict_batch)
from .fusion import FusionFit

__all__ = ["EvalModule", "objects_from_records", "predict", "FEATURE_KEYS"]

#: family -> the EvalDataset batch key holding its X_Lmax
FEATURE_KEYS = {"m1": "tops", "m2": "tops2"}


def objects_from_records(records) -> list[ObjectInfo]:
    """ObjectInfo per :class:`thor2exp.data.datamodules.EvalRecord` (in record order = descriptor row order)."""
    out = []
    for i, r in enumerate(records):
        if r.index != i:
            raise ConfigError(f"evaluation record {i} has descriptor row {r.index}; records must be in row order")
        out.append(ObjectInfo(r.frame_id, int(r.instance_id), r.class_name, r.tags, r.view))
    return out


class EvalModule(L.LightningModule):
    """Wrap the decision for a Trainer. ``predictor``: a :class:`Predictor` (e.g. LibraryPredictor);
    ``objects``: ObjectInfo per dataset row; ``possible``: the rule matrix (None = confidence only);
    ``extra_excluded``: reason -> count excluded before (the cache's skips); ``rule_info``: for metrics.json;
    ``external``: methods decided outside the descriptor path (:class:`~thor2exp.eval.evaluate.ExternalMethod`,
    the ViT), per object; ``fit``: the library's validation fit for the fitted fusion rules."""

    def __init__(self, predictor: Predictor, objects, params: EvalParams, possible: np.ndarray | None,
                 max_layers: int, extra_excluded: Mapping[str, int] | None = None,
                 rule_info: Mapping[str, Any] | None = None, external: Mapping[str, ExternalMethod] | None = None,
                 fit: FusionFit | None = None):
        super().__init__()
        self.predictor, self.params, self.possible = predictor, params, possible
        self.fit = fit
        self.external = dict(external or {})
        self.extra_excluded, self.rule_info = dict(extra_excluded or {}), rule_info
        self.objects = list(objects)
        self.max_layers = int(max_layers)
        self.result: EvalResult | None = None
        self._reset()

    def _reset(self) -> None:
        self.plan: EvalPlan = plan_evaluation(self.objects, self.predictor.class_names, self.params, self.max_layers)
        self._pos = np.full(len(self.objects), -1, dtype=np.int64)
        self._pos[self.plan.rows] = np.arange(len(self.plan.rows))

    def _step(self, batch: Mapping[str, Any]) -> int:
        idx = batch["index"].cpu().numpy()
        pos = self._pos[idx]
        sel = pos >= 0
        if sel.any():
            x = {}
            for f in self.plan.families:
                k = FEATURE_KEYS[f]
                if k not in batch:
                    raise ConfigError(f"family {f} needs {k} batches: give the EvalDataModule a colour network")
                x[f] = batch[k].cpu().numpy()[sel]
            predict_batch(self.plan, self.predictor, pos[sel], x)
        return int(sel.sum())

    def on_predict_epoch_start(self) -> None:
        self._reset()

    def on_test_epoch_start(self) -> None:
        self._reset()

    def predict_step(self, batch, batch_idx: int, dataloader_idx: int = 0) -> int:
        return self._step(batch)

    def test_step(self, batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._step(batch)

    def on_predict_epoch_end(self) -> None:
        self.result = finish_evaluation(self.plan, self.params, self.possible, self.extra_excluded, self.rule_info,
                                        self.external, self.fit)

    def on_test_epoch_end(self) -> None:
        self.result = finish_evaluation(self.plan, self.params, self.possible, self.extra_excluded, self.rule_info,
                                        self.external, self.fit)
        for m, d in self.result.metrics["methods"].items():
            a = d["accuracy"]["All"]["All"]["accuracy"]
            if a is not None and a == a:
                self.log(f"test/acc/{m}", float(a), batch_size=max(1, len(self.result.rows)))

    def configure_optimizers(self):  # evaluation only
        return None


def predict(module: EvalModule, batches: Iterable[Mapping[str, Any]], progress: bool = False) -> EvalResult:
    """What ``trainer.predict(module, batches)`` does for an :class:`EvalModule`, on the CPU without a Trainer:
    the predict hooks in order under ``torch.inference_mode``; returns :attr:`EvalModule.result`. An interruption
    (Ctrl-C, :class:`~thor2exp.interrupt.Interrupted`) propagates before anything is decided."""
    import torch
    from tqdm.auto import tqdm

    module.eval()
    with torch.inference_mode():
        module.on_predict_epoch_start()
        for i, batch in enumerate(tqdm(batches, desc="decide", unit="batch", disable=not progress)):
            module.predict_step(batch, i)
        module.on_predict_epoch_end()
    assert module.result is not None
    return module.result
