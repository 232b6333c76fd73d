"""Training of the RGB-D ViT baseline: a LightningModule (plain-value constructor, ``save_hyperparameters``),
AdamW with linear warm-up and cosine decay per optimiser step, and :func:`predict_crops` for the evaluation.

Metrics (epoch level, the MLP library's naming): ``train/loss``, ``train/acc``, ``val/loss``, ``val/acc``, ``lr``.
Mixed precision is a Trainer setting: the ViT app uses ``bf16-mixed`` when CUDA is available and ``32-true`` on
the CPU (``trainer.precision``), see docs/vit.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F

from ..config import build_params, to_plain
from ..errors import ConfigError
from .vit import RGBDViT, ViTParams

__all__ = ["ViTTrainParams", "lr_factor", "param_groups", "ViTModule", "predict_crops", "vit_method_columns"]


@dataclass(frozen=True)
class ViTTrainParams:
    """epochs; lr: peak AdamW learning rate; min_lr: the cosine's floor; weight_decay (not applied to biases,
    norms, the position embedding and the class token); betas, eps: AdamW; warmup_epochs: linear warm-up
    length in epochs (fractions allowed; converted to optimiser steps); label_smoothing of the cross-entropy."""

    epochs: int = 30
    lr: float = 1e-4
    min_lr: float = 1e-6
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    warmup_epochs: float = 2.0
    label_smoothing: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.epochs, bool) or not isinstance(self.epochs, int) or self.epochs < 1:
            raise ConfigError(f"train.epochs={self.epochs!r}: a positive integer")
        if not (self.lr > 0 and 0 <= self.min_lr <= self.lr):
            raise ConfigError(f"train.lr={self.lr!r}, train.min_lr={self.min_lr!r}: need lr > 0 and 0 <= min_lr <= lr")
        if not (self.weight_decay >= 0 and self.warmup_epochs >= 0 and 0 <= self.label_smoothing < 1):
            raise ConfigError("train.weight_decay and train.warmup_epochs must be >= 0, label_smoothing in [0, 1)")

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | "ViTTrainParams" | None) -> "ViTTrainParams":
        return build_params(cls, cfg, "train")

    def to_dict(self) -> dict[str, Any]:
        return {"epochs": self.epochs, "lr": self.lr, "min_lr": self.min_lr, "weight_decay": self.weight_decay,
                "betas": list(self.betas), "eps": self.eps, "warmup_epochs": self.warmup_epochs,
                "label_smoothing": self.label_smoothing}


def lr_factor(step: int, total_steps: int, warmup_steps: int, min_ratio: float) -> float:
    """Multiplier of the peak lr at optimiser step ``step`` (0-based): (step + 1) / warmup_steps during the
    warm-up, then min_ratio + (1 − min_ratio) · (1 + cos(π t)) / 2 with t going 0 -> 1 over the remaining steps."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    rest = max(total_steps - warmup_steps, 1)
    t = min(max(step - warmup_steps, 0) / rest, 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: decay for weight matrices / kernels, none for biases, norms, pos_embed and cls_token."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 or name in ("pos_embed", "cls_token") else decay).append(p)
    return [{"params": decay, "weight_decay": float(weight_decay)}, {"params": no_decay, "weight_decay": 0.0}]


class ViTModule(L.LightningModule):
    """The ViT baseline for training and prediction.

    Parameters (plain values only; recorded in every checkpoint)
    ----------
    n_classes, class_names: the classes (class id = index).
    model: :class:`~thor2exp.models.vit.ViTParams` fields. train: :class:`ViTTrainParams` fields.
    seed: the training seed (recorded; the app calls ``lightning.seed_everything(seed)``); the random initial
    weights come from ``model.init_seed``.

    Batches: ``(rgb, normals, y)`` (training / validation) or dicts with ``rgb``, ``normals`` (prediction).
    """

    def __init__(self, n_classes: int, class_names: Sequence[str] | None = None,
                 model: Mapping[str, Any] | None = None, train: Mapping[str, Any] | None = None, seed: int = 0):
        super().__init__()
        model, train = to_plain(model), to_plain(train)
        self.save_hyperparameters()
        self.model_params = ViTParams.from_config(model)
        self.train_params = ViTTrainParams.from_config(train)
        self.class_names = None if class_names is None else [str(c) for c in class_names]
        if self.class_names is not None and len(self.class_names) != int(n_classes):
            raise ConfigError(f"class_names: {len(self.class_names)} names for n_classes={n_classes}")
        self.vit = RGBDViT(self.model_params, int(n_classes))
        from torchmetrics.classification import MulticlassAccuracy

        self.train_acc = MulticlassAccuracy(int(n_classes), average="micro")
        self.val_acc = MulticlassAccuracy(int(n_classes), average="micro")

    def forward(self, rgb: torch.Tensor, normals: torch.Tensor | None = None) -> torch.Tensor:
        return self.vit(rgb, normals)

    def configure_optimizers(self):
        tp = self.train_params
        opt = torch.optim.AdamW(param_groups(self.vit, tp.weight_decay), lr=tp.lr, betas=tuple(tp.betas), eps=tp.eps)
        total = max(int(self.trainer.estimated_stepping_batches), 1)
        steps_per_epoch = total / max(int(self.trainer.max_epochs or tp.epochs), 1)
        warm = int(round(tp.warmup_epochs * steps_per_epoch))
        ratio = tp.min_lr / tp.lr
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, total, warm, ratio))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}

    def _step(self, batch, acc) -> tuple[torch.Tensor, int]:
        rgb, normals, y = batch
        logits = self(rgb, normals)
        loss = F.cross_entropy(logits.float(), y, label_smoothing=self.train_params.label_smoothing)
        acc.update(logits.detach().float(), y)
        return loss, int(y.shape[0])

    def training_step(self, batch, batch_idx):
        loss, n = self._step(batch, self.train_acc)
        self.log("train/loss", loss, on_step=False, on_epoch=True, batch_size=n, sync_dist=True)
        self.log("lr", self.trainer.optimizers[0].param_groups[0]["lr"], on_step=False, on_epoch=True, batch_size=n)
        return loss

    def validation_step(self, batch, batch_idx):
        loss, n = self._step(batch, self.val_acc)
        self.log("val/loss", loss, on_step=False, on_epoch=True, batch_size=n, sync_dist=True)

    def on_train_epoch_end(self) -> None:
        self.log("train/acc", self.train_acc.compute(), sync_dist=True)
        self.train_acc.reset()

    def on_validation_epoch_end(self) -> None:
        self.log("val/acc", self.val_acc.compute(), sync_dist=True)
        self.val_acc.reset()

    def predict_step(self, batch, batch_idx):
        logits = self(batch["rgb"], batch["normals"])
        return torch.softmax(logits.float(), dim=1)


@torch.no_grad()
def predict_crops(model: RGBDViT | ViTModule, crops: Any, batch_size: int = 32, device: str | torch.device = "cpu"
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per-object predictions in the evaluation module's form: (labels (N,) int64 class ids, probs (N,) float64
    = the softmax probability of that label).

    ``crops``: a pair ``(rgb, normals)`` of (N, S, S, 3) uint8 arrays (as the crop cache stores them), a
    :class:`~thor2exp.data.crops.CropEvalDataset` / ``CropDataset``, or an iterable of batches (dicts with
    ``rgb`` / ``normals`` tensors, or ``(rgb, normals, y)`` tuples, ImageNet-normalised). Dataset order is kept.
    """
    from ..data.crops import to_tensor

    net = model.vit if isinstance(model, ViTModule) else model
    was_training = net.training
    net.eval()
    net.to(device)

    def batches():
        if isinstance(crops, tuple) and len(crops) == 2 and isinstance(crops[0], np.ndarray):
            rgb, nrm = crops
            if rgb.shape != nrm.shape:
                raise ConfigError(f"predict_crops: rgb {rgb.shape} and normals {nrm.shape} differ")
            for i in range(0, rgb.shape[0], batch_size):
                yield to_tensor(rgb[i:i + batch_size]), to_tensor(nrm[i:i + batch_size])
        elif hasattr(crops, "__getitems__") and hasattr(crops, "__len__"):
            for i in range(0, len(crops), batch_size):
                b = crops.__getitems__(list(range(i, min(i + batch_size, len(crops)))))
                yield (b["rgb"], b["normals"]) if isinstance(b, Mapping) else (b[0], b[1])
        else:
            for b in crops:
                yield (b["rgb"], b["normals"]) if isinstance(b, Mapping) else (b[0], b[1])

    labels, probs = [], []
    try:
        for rgb, nrm in batches():
            p = torch.softmax(net(rgb.to(device), nrm.to(device)).float(), dim=1)
            pr, lb = p.max(dim=1)
            labels.append(lb.cpu().numpy().astype(np.int64))
            probs.append(pr.cpu().numpy().astype(np.float64))
    finally:
        net.train(was_training)
    if not labels:
        return np.zeros(0, np.int64), np.zeros(0, np.float64)
    return np.concatenate(labels), np.concatenate(probs)


def vit_method_columns(records: Sequence[Any], labels: np.ndarray, probs: np.ndarray, class_names: Sequence[str],
                       method: str = "vit") -> dict[tuple[str, int], dict[str, str]]:
    """The ``<method>_label`` / ``<method>_prob`` cells of predictions.csv per (frame_id, instance_id) (the key the
    evaluation module's objects carry), formatted as the evaluation module formats them (probability with six
    decimals). ``records``: the :class:`~thor2exp.data.crops.CropRecord` list of a CropEvalDataModule."""
    if not (len(records) == len(labels) == len(probs)):
        raise ConfigError(f"vit_method_columns: {len(records)} records, {len(labels)} labels, {len(probs)} probs")
    return {(r.frame_id, int(r.instance_id)): {f"{method}_label": str(class_names[int(lb)]),
                                               f"{method}_prob": f"{float(p):.6f}"}
            for r, lb, p in zip(records, labels, probs)}
