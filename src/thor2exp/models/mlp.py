"""THOR's view-set MLP (spec §5.3) as a plain ``nn.Module``, with Keras or PyTorch defaults.

Architecture: input D = 1024·l (M1, TOPS) or l·(1024 + n_c·n_s) (M2, TOPS2) -> Dense 512 -> BN -> ReLU ->
Dropout 0.2 -> Dense 256 -> ... -> Dense 64 -> BN -> ReLU -> Dropout 0.2 -> Dense n_classes -> BN -> softmax.

``MLPParams(preset="keras")`` (the default) reproduces the Keras 2 settings of the reference: glorot-uniform
weights and zero biases, BatchNormalization(momentum=0.99, epsilon=1e-3) -- which is PyTorch
``momentum=0.01`` (PyTorch updates ``running = (1 - m)·running + m·batch``, Keras
``running = m·running + (1 - m)·batch``) -- and the clipped categorical cross-entropy on probabilities.
``preset="torch"`` gives PyTorch's own defaults (Kaiming-uniform Linear init, BN momentum 0.1 / eps 1e-5,
cross-entropy on the BN outputs taken as logits).

Dropout draws its masks from a ``torch.Generator`` owned by the model (seeded from the model's own seed), so
a model's training does not depend on what other models consume from the global RNG; that makes a group of
models trained side by side (:mod:`thor2exp.models.group`) equal to each model trained alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from ..config import build_params
from ..errors import ConfigError

__all__ = ["MLPParams", "ThorMLP", "clipped_categorical_crossentropy", "model_loss", "DEFAULT_PRESETS"]

#: Per-preset values of the settings left at ``None`` in :class:`MLPParams`.
DEFAULT_PRESETS: dict[str, dict[str, Any]] = {
    "keras": {"init": "glorot_uniform", "bn_momentum": 0.01, "bn_eps": 1e-3, "loss": "clipped_probabilities"},
    "torch": {"init": "torch", "bn_momentum": 0.1, "bn_eps": 1e-5, "loss": "logits"},
}
INITS = ("glorot_uniform", "torch")
LOSSES = ("clipped_probabilities", "logits")


@dataclass(frozen=True)
class MLPParams:
    """Architecture and layer settings of one MLP (spec §5.3).

    Attributes
    ----------
    hidden: widths of the hidden Dense layers (THOR 512, 256, 128, 64).
    dropout: dropout rate after every hidden block (THOR 0.2).
    output_bn: BatchNormalization after the last Dense, before the softmax (THOR: yes).
    preset: ``keras`` (the reference) or ``torch``; fills every setting below that is None.
    init: ``glorot_uniform`` (zero bias; Keras Dense) or ``torch`` (``nn.Linear.reset_parameters``).
    bn_momentum: PyTorch convention (weight of the new batch): Keras momentum 0.99 = 0.01 here.
    bn_eps: BatchNorm epsilon (Keras 1e-3, PyTorch 1e-5).
    loss: ``clipped_probabilities`` (Keras ``categorical_crossentropy`` on softmax outputs clipped to
        [clip_eps, 1 - clip_eps]) or ``logits`` (``F.cross_entropy`` on the final BN outputs).
    clip_eps: the Keras backend epsilon 1e-7.
    """

    hidden: tuple[int, ...] = (512, 256, 128, 64)
    dropout: float = 0.2
    output_bn: bool = True
    preset: str = "keras"
    init: str | None = None
    bn_momentum: float | None = None
    bn_eps: float | None = None
    loss: str | None = None
    clip_eps: float = 1e-7

    def __post_init__(self) -> None:
        if self.preset not in DEFAULT_PRESETS:
            raise ConfigError(f"model.preset={self.preset!r}: choose one of {list(DEFAULT_PRESETS)}")
        for k, v in DEFAULT_PRESETS[self.preset].items():
            if getattr(self, k) is None:
                object.__setattr__(self, k, v)
        if self.init not in INITS:
            raise ConfigError(f"model.init={self.init!r}: choose one of {list(INITS)}")
        if self.loss not in LOSSES:
            raise ConfigError(f"model.loss={self.loss!r}: choose one of {list(LOSSES)}")
        if not self.hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ConfigError(f"model.hidden={self.hidden!r}: a non-empty list of positive integers (THOR 512, 256, "
                              f"128, 64)")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ConfigError(f"model.dropout={self.dropout!r}: must lie in [0, 1) (THOR 0.2)")
        if not 0.0 < float(self.bn_momentum) <= 1.0:
            raise ConfigError(f"model.bn_momentum={self.bn_momentum!r}: PyTorch convention, in (0, 1] (Keras 0.99 "
                              f"= 0.01 here)")
        if not float(self.bn_eps) > 0 or not 0 < float(self.clip_eps) < 0.5:
            raise ConfigError("model.bn_eps must be > 0 and model.clip_eps in (0, 0.5)")

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | "MLPParams" | None) -> "MLPParams":
        return build_params(cls, cfg, "model")

    def to_dict(self) -> dict[str, Any]:
        return {"hidden": list(self.hidden), "dropout": float(self.dropout), "output_bn": bool(self.output_bn),
                "preset": self.preset, "init": self.init, "bn_momentum": float(self.bn_momentum),
                "bn_eps": float(self.bn_eps), "loss": self.loss, "clip_eps": float(self.clip_eps)}


def _glorot_uniform_(w: torch.Tensor, generator: torch.Generator) -> None:
    fan_out, fan_in = w.shape
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    with torch.no_grad():
        w.uniform_(-limit, limit, generator=generator)


def _torch_linear_init_(lin: nn.Linear, generator: torch.Generator) -> None:
    # nn.Linear.reset_parameters (kaiming_uniform a=sqrt(5) -> bound 1/sqrt(fan_in)), with our generator
    bound = 1.0 / math.sqrt(lin.in_features)
    with torch.no_grad():
        lin.weight.uniform_(-bound, bound, generator=generator)
        lin.bias.uniform_(-bound, bound, generator=generator)


class ThorMLP(nn.Module):
    """One view-set model: ``forward(x) -> (B, n_classes)`` pre-softmax scores (the output BN's values).

    Parameters
    ----------
    input_dim: D (1024·l or l·(1024 + n_c·n_s)).
    n_classes: number of classes (THOR 17).
    params: :class:`MLPParams` or its mapping.
    seed: seeds this model's own generator (initial weights and dropout masks).
    """

    def __init__(self, input_dim: int, n_classes: int, params: MLPParams | Mapping[str, Any] | None = None,
                 seed: int = 0):
        super().__init__()
        if isinstance(input_dim, bool) or not isinstance(input_dim, int) or input_dim < 1:
            raise ConfigError(f"input_dim={input_dim!r}: must be a positive integer")
        if isinstance(n_classes, bool) or not isinstance(n_classes, int) or n_classes < 2:
            raise ConfigError(f"n_classes={n_classes!r}: must be an integer >= 2")
        self.params = p = MLPParams.from_config(params)
        self.input_dim, self.n_classes, self.seed = int(input_dim), int(n_classes), int(seed)
        widths = [self.input_dim, *p.hidden]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.norms = nn.ModuleList(nn.BatchNorm1d(b, eps=p.bn_eps, momentum=p.bn_momentum) for b in p.hidden)
        self.out = nn.Linear(widths[-1], self.n_classes)
        self.out_norm = nn.BatchNorm1d(self.n_classes, eps=p.bn_eps, momentum=p.bn_momentum) if p.output_bn else None
        self.generator = torch.Generator()
        self.generator.manual_seed(self.seed)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Initial weights from the model's generator (re-seeded: the same seed gives the same weights)."""
        self.generator.manual_seed(self.seed)
        for lin in [*self.linears, self.out]:
            if self.params.init == "glorot_uniform":
                _glorot_uniform_(lin.weight, self.generator)
                nn.init.zeros_(lin.bias)
            else:
                _torch_linear_init_(lin, self.generator)
        for bn in [*self.norms] + ([self.out_norm] if self.out_norm is not None else []):
            bn.reset_parameters()

    def _dropout(self, h: torch.Tensor) -> torch.Tensor:
        p = float(self.params.dropout)
        if not self.training or p == 0.0:
            return h
        keep = torch.empty(h.shape, dtype=h.dtype, device=h.device)
        if h.device.type == "cpu":
            keep.bernoulli_(1.0 - p, generator=self.generator)
        else:  # a CPU generator cannot drive a GPU kernel: draw on the CPU, move (same masks on every device)
            keep = torch.empty(h.shape, dtype=h.dtype).bernoulli_(1.0 - p, generator=self.generator).to(h.device)
        return h * keep * (1.0 / (1.0 - p))

    @staticmethod
    def _norm(bn: nn.BatchNorm1d, h: torch.Tensor) -> torch.Tensor:
        if bn.training and h.shape[0] == 1:
            # PyTorch cannot take batch statistics of one sample (a last partial batch of 1, or a DDP shard's):
            # normalise it with the running statistics and leave them unchanged (docs/DEVIATIONS.md).
            return F.batch_norm(h, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)
        return bn(h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for lin, bn in zip(self.linears, self.norms):
            h = self._dropout(F.relu(self._norm(bn, lin(h))))
        z = self.out(h)
        return self._norm(self.out_norm, z) if self.out_norm is not None else z

    def predict_proba(self, x: torch.Tensor) -> torch.Tensor:
        """Softmax probabilities (the Keras model's output)."""
        return torch.softmax(self.forward(x), dim=1)

    def loss(self, scores: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return model_loss(scores, y, self.params)

    def n_parameters(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def architecture(self) -> dict[str, Any]:
        """Plain description (``model.json``): enough to rebuild the module."""
        return {"class": "ThorMLP", "input_dim": self.input_dim, "n_classes": self.n_classes,
                "params": self.params.to_dict(), "n_parameters": self.n_parameters()}


def clipped_categorical_crossentropy(scores: torch.Tensor, y: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Keras ``categorical_crossentropy`` on ``softmax(scores)``: probabilities clipped to [eps, 1 - eps], mean
    over the batch of −log p[y]."""
    p = torch.softmax(scores, dim=1).gather(1, y.view(-1, 1)).squeeze(1)
    return -torch.log(p.clamp(eps, 1.0 - eps)).mean()


def model_loss(scores: torch.Tensor, y: torch.Tensor, params: MLPParams) -> torch.Tensor:
    if params.loss == "clipped_probabilities":
        return clipped_categorical_crossentropy(scores, y, params.clip_eps)
    return F.cross_entropy(scores, y)
