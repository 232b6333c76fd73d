"""THOR's training recipe (spec §5.3) as a LightningModule over a :class:`~thor2exp.models.group.ModelGroup`.

Recipe (``TrainParams`` defaults): Adam(β = 0.9, 0.999; ε = 1e-7, the Keras value), lr 1e-2 for the 0-based
epochs e <= 50 and 1e-3 for e > 50 (set at the start of every epoch, as Keras' ``LearningRateScheduler``),
100 epochs, batch 32 (the DataModule's), shuffling every epoch, the last partial batch kept, the
last-epoch weights (``weights="best"`` keeps each model's best-validation-accuracy weights instead).

Metrics (torchmetrics, epoch level): ``train/loss/L<l>``, ``train/acc/L<l>``, ``val/loss/L<l>``,
``val/acc/L<l>`` for every model l of the group.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import lightning as L
import torch
from torchmetrics.classification import MulticlassAccuracy

from ..config import build_params, to_plain
from ..errors import ConfigError
from .group import ModelGroup
from .mlp import MLPParams

__all__ = ["TrainParams", "lr_at_epoch", "make_optimizer", "LibraryModule", "WEIGHT_CHOICES", "OPTIMIZER_IMPLS",
           "global_rng_state", "set_global_rng_state"]

WEIGHT_CHOICES = ("last", "best")
OPTIMIZER_IMPLS = ("foreach", "fused", "for_loop")


@dataclass(frozen=True)
class TrainParams:
    """The optimisation recipe (spec §5.3; THOR values are the defaults).

    Attributes
    ----------
    lr: learning rate of the epochs e <= ``decay_after_epoch`` (0-based; THOR 1e-2).
    lr_decayed: learning rate of the epochs e > ``decay_after_epoch`` (THOR 1e-3).
    decay_after_epoch: THOR 50 (``lr = 1e-2 if e <= 50 else 1e-3``).
    epochs: THOR 100.
    adam_betas, adam_eps: Adam settings (Keras ε = 1e-7; PyTorch's default 1e-8).
    weights: ``last`` (THOR: the final epoch) or ``best`` (each model's best validation accuracy).
    optimizer_impl: ``fused`` | ``foreach`` | ``for_loop`` (PyTorch Adam implementations; same maths; fused is
        the fastest on CPU).
    """

    lr: float = 1e-2
    lr_decayed: float = 1e-3
    decay_after_epoch: int = 50
    epochs: int = 100
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-7
    weights: str = "last"
    optimizer_impl: str = "fused"

    def __post_init__(self) -> None:
        if not (self.lr > 0 and self.lr_decayed > 0 and self.adam_eps > 0):
            raise ConfigError("train.lr, train.lr_decayed and train.adam_eps must be > 0 (THOR 1e-2, 1e-3, 1e-7)")
        if isinstance(self.epochs, bool) or not isinstance(self.epochs, int) or self.epochs < 1:
            raise ConfigError(f"train.epochs={self.epochs!r}: a positive integer (THOR 100)")
        if isinstance(self.decay_after_epoch, bool) or not isinstance(self.decay_after_epoch, int):
            raise ConfigError(f"train.decay_after_epoch={self.decay_after_epoch!r}: an integer (THOR 50)")
        if self.weights not in WEIGHT_CHOICES:
            raise ConfigError(f"train.weights={self.weights!r}: choose one of {list(WEIGHT_CHOICES)}")
        if self.optimizer_impl not in OPTIMIZER_IMPLS:
            raise ConfigError(f"train.optimizer_impl={self.optimizer_impl!r}: choose one of {list(OPTIMIZER_IMPLS)}")

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | "TrainParams" | None) -> "TrainParams":
        return build_params(cls, cfg, "train")

    def to_dict(self) -> dict[str, Any]:
        return {"lr": self.lr, "lr_decayed": self.lr_decayed, "decay_after_epoch": self.decay_after_epoch,
                "epochs": self.epochs, "adam_betas": list(self.adam_betas), "adam_eps": self.adam_eps,
                "weights": self.weights, "optimizer_impl": self.optimizer_impl}


def lr_at_epoch(epoch: int, params: TrainParams) -> float:
    """Learning rate of the 0-based epoch ``epoch`` (THOR: 1e-2 for e <= 50, 1e-3 for e > 50)."""
    return float(params.lr) if int(epoch) <= params.decay_after_epoch else float(params.lr_decayed)


def make_optimizer(parameters, params: TrainParams) -> torch.optim.Adam:
    """Adam over ``parameters`` with the recipe's settings and implementation."""
    impl = {"foreach": {"foreach": True}, "fused": {"fused": True}, "for_loop": {"foreach": False}}[params.optimizer_impl]
    return torch.optim.Adam(parameters, lr=float(params.lr), betas=tuple(params.adam_betas), eps=float(params.adam_eps),
                            **impl)


def global_rng_state() -> dict[str, Any]:
    """Python's, NumPy's and torch's global RNG states as plain values and tensors (``torch.load(weights_only=True)``
    reads them back; no pickle)."""
    import random

    import numpy as np

    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "gauss": float(gauss)},
            "python": {"version": int(version), "internal": list(internal), "gauss_next": gauss_next}}


def set_global_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what :func:`global_rng_state` returned."""
    import random

    import numpy as np

    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), int(n["pos"]), int(n["has_gauss"]),
                         float(n["gauss"])))
    py = state["python"]
    random.setstate((int(py["version"]), tuple(int(v) for v in py["internal"]), py["gauss_next"]))


class LibraryModule(L.LightningModule):
    """The models l ∈ ``layers`` of one (family, view set), trained together (one model: ``layer_counts=[l]``).

    Parameters (plain values only; ``save_hyperparameters`` records them in every checkpoint)
    ----------
    per_layer_dim: inputs per layer (M1 1024; M2 1024 + n_c·n_s).
    layer_counts: the layer counts l of the models (e.g. [1, ..., 7]).
    n_classes: number of classes; class_names: their names in class-id order (recorded, optional).
    model: :class:`MLPParams` fields; train: :class:`TrainParams` fields.
    seed: the training seed (initial weights and dropout of model l come from ``model_seed(seed, l)``).
    """

    def __init__(self, per_layer_dim: int, layer_counts: Sequence[int], n_classes: int,
                 class_names: Sequence[str] | None = None, model: Mapping[str, Any] | None = None,
                 train: Mapping[str, Any] | None = None, seed: int = 0):
        super().__init__()
        model, train = to_plain(model), to_plain(train)
        self.save_hyperparameters()
        self.model_params = MLPParams.from_config(model)
        self.train_params = TrainParams.from_config(train)
        self.group = ModelGroup(per_layer_dim, list(layer_counts), int(n_classes), self.model_params, seed=int(seed))
        self.layers = list(self.group.layers)
        self.class_names = None if class_names is None else [str(c) for c in class_names]
        n = len(self.layers)
        self.train_acc = torch.nn.ModuleList(MulticlassAccuracy(int(n_classes), average="micro") for _ in range(n))
        self.val_acc = torch.nn.ModuleList(MulticlassAccuracy(int(n_classes), average="micro") for _ in range(n))
        self._sums: dict[str, torch.Tensor] = {}
        self.best_acc = [-1.0] * n
        self.best_states: list[dict[str, torch.Tensor] | None] = [None] * n
        self.best_epoch = [-1] * n
        #: The metrics logged by the last epoch of the checkpoint this module resumed from (used when the resumed
        #: run has no epoch left to train).
        self.restored_metrics: dict[str, float] = {}
        # learning curves: per model, one value per finished epoch (travel with the checkpoint)
        self.history: list[dict[str, list[float]]] = [
            {"train_loss": [], "train_acc": [], "val_loss": [], "val_acc": []} for _ in range(n)]

    # -- optimisation -------------------------------------------------------------------------------------
    def configure_optimizers(self):
        return make_optimizer(self.parameters(), self.train_params)

    def on_train_epoch_start(self) -> None:
        lr = lr_at_epoch(self.current_epoch, self.train_params)
        for opt in self.trainer.optimizers:
            for g in opt.param_groups:
                g["lr"] = lr
        self.log("lr", lr, on_step=False, on_epoch=True, sync_dist=True)

    def _accumulate(self, split: str, losses: Sequence[torch.Tensor], n: int) -> None:
        stacked = torch.stack([v.detach() for v in losses]) * n
        if split not in self._sums:
            self._sums[split] = torch.zeros_like(stacked)
            self._sums[split + "_n"] = torch.zeros((), dtype=stacked.dtype, device=stacked.device)
        self._sums[split] += stacked
        self._sums[split + "_n"] += n

    def training_step(self, batch, batch_idx):
        x, y = batch
        scores = self.group(x)
        losses = self.group.losses(scores, y)
        self._accumulate("train", losses, y.shape[0])
        for acc, s in zip(self.train_acc, scores):
            acc.update(s.detach(), y)
        return losses[0] if len(losses) == 1 else torch.stack(losses).sum()

    def validation_step(self, batch, batch_idx):
        x, y = batch
        scores = self.group(x)
        self._accumulate("val", self.group.losses(scores, y), y.shape[0])
        for acc, s in zip(self.val_acc, scores):
            acc.update(s, y)

    def _log_epoch(self, split: str, accs) -> list[float]:
        out = []
        losses: list[float | None] = [None] * len(self.layers)
        if split in self._sums:
            mean = self._sums[split] / self._sums[split + "_n"]
            for i, (v, m) in enumerate(zip(self.layers, mean)):
                self.log(f"{split}/loss/L{v}", m, on_step=False, on_epoch=True, sync_dist=True)
                losses[i] = float(m)
            del self._sums[split], self._sums[split + "_n"]
        for v, acc in zip(self.layers, accs):
            a = acc.compute()
            out.append(float(a))
            self.log(f"{split}/acc/L{v}", a, on_step=False, on_epoch=True, sync_dist=True)
            acc.reset()
        if not self.trainer.sanity_checking:
            for h, loss, a in zip(self.history, losses, out):
                h[f"{split}_loss"].append(loss)
                h[f"{split}_acc"].append(a)
        return out

    def on_train_epoch_end(self) -> None:
        self._log_epoch("train", self.train_acc)

    def on_validation_epoch_end(self) -> None:
        accs = self._log_epoch("val", self.val_acc)
        if self.trainer.sanity_checking or self.train_params.weights != "best":
            return
        for i, a in enumerate(accs):
            if a > self.best_acc[i]:
                self.best_acc[i], self.best_epoch[i] = a, int(self.current_epoch)
                self.best_states[i] = {k: v.detach().clone() for k, v in self.group.models[i].state_dict().items()}

    # -- checkpoints: model generators, global RNG states, best weights and the last epoch's metrics travel
    #    with the Lightning checkpoint (weights, BN buffers, optimizer state and loops are Lightning's), so a
    #    resumed run continues bit for bit (the loader's shuffle generator is the DataModule's state) ---------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["thor2exp"] = {
            "generators": [m.generator.get_state() for m in self.group.models],
            "rng": global_rng_state(),
            "metrics": {k: float(v) for k, v in self.trainer.callback_metrics.items()} if self._trainer else {},
            "best_acc": list(self.best_acc), "best_epoch": list(self.best_epoch),
            "best_states": [s if s is not None else {} for s in self.best_states],
            "history": [{k: list(v) for k, v in h.items()} for h in self.history]}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        extra = checkpoint.get("thor2exp")
        if not extra:
            return
        for m, st in zip(self.group.models, extra["generators"]):
            m.generator.set_state(st)
        if extra.get("rng"):
            set_global_rng_state(extra["rng"])
        self.restored_metrics = dict(extra.get("metrics") or {})
        self.best_acc = list(extra["best_acc"])
        self.best_epoch = list(extra["best_epoch"])
        self.best_states = [s or None for s in extra["best_states"]]
        if "history" in extra:
            self.history = [{k: list(v) for k, v in h.items()} for h in extra["history"]]

    # -- results --------------------------------------------------------------------------------------------
    def final_state(self, layers: int) -> dict[str, torch.Tensor]:
        """Weights to export for model l: the last epoch's, or its best-validation ones (``weights="best"``)."""
        i = self.layers.index(int(layers))
        if self.train_params.weights == "best" and self.best_states[i] is not None:
            return {k: v.detach().cpu().contiguous() for k, v in self.best_states[i].items()}
        return {k: v.detach().cpu().contiguous() for k, v in self.group.models[i].state_dict().items()}
