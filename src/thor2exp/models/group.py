"""Several THOR MLPs of one (family, view set) trained side by side in one pass over the data.

X_l is a prefix of X_Lmax (spec §4.5: TOPS = concat vec(PI_0..l-1); TOPS2 interleaves [PI_k, E_k] per layer),
so one batch of X_Lmax feeds every model l through ``x[:, :l·per_layer_dim]``. The loss is the sum of the
models' losses: the gradient of the sum with respect to model l's weights is model l's own gradient, BN and
dropout are per model (dropout draws from each model's own generator), and Adam is element-wise, so every
model follows exactly the trajectory it would follow alone with the same initial weights and batch order
(tested bit for bit in tests/test_models.py).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from torch import nn

from ..errors import ConfigError
from .mlp import MLPParams, ThorMLP, model_loss

__all__ = ["ModelGroup", "model_seed"]


def model_seed(seed: int, layers: int) -> int:
    """The seed of model l of a run seeded ``seed`` (init + dropout): independent of the other models."""
    return int(seed) * 1009 + int(layers)


class ModelGroup(nn.Module):
    """Models l ∈ ``layers`` with inputs ``l · per_layer_dim`` (M1: 1024; M2: 1024 + n_c·n_s).

    ``forward(x)`` with x (B, >= max(layers)·per_layer_dim) -> list of (B, n_classes) scores, one per model.
    """

    def __init__(self, per_layer_dim: int, layers: Sequence[int], n_classes: int,
                 params: MLPParams | Mapping[str, Any] | None = None, seed: int = 0):
        super().__init__()
        layers = [int(v) for v in layers]
        if not layers or any(v < 1 for v in layers) or len(set(layers)) != len(layers):
            raise ConfigError(f"layers={layers!r}: distinct positive layer counts")
        self.per_layer_dim, self.layers, self.seed = int(per_layer_dim), layers, int(seed)
        self.params = MLPParams.from_config(params)
        self.models = nn.ModuleList(ThorMLP(v * self.per_layer_dim, int(n_classes), self.params,
                                            seed=model_seed(seed, v)) for v in layers)

    @property
    def input_dim(self) -> int:
        return max(self.layers) * self.per_layer_dim

    def model(self, layers: int) -> ThorMLP:
        return self.models[self.layers.index(int(layers))]

    def inputs(self, x: torch.Tensor, layers: int) -> torch.Tensor:
        d = int(layers) * self.per_layer_dim
        return x if x.shape[1] == d else x[:, :d].contiguous()

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if x.shape[1] < self.input_dim:
            raise ConfigError(f"inputs have {x.shape[1]} features; the group needs {self.input_dim} "
                              f"(l = {max(self.layers)} x {self.per_layer_dim})")
        return [m(self.inputs(x, v)) for v, m in zip(self.layers, self.models)]

    def losses(self, scores: Sequence[torch.Tensor], y: torch.Tensor) -> list[torch.Tensor]:
        return [model_loss(s, y, self.params) for s in scores]
