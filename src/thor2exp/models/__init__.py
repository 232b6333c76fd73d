"""The model library: THOR's view-set MLPs (spec §5.3), trained side by side per (family, view set), saved as
safetensors + ``model.json`` folders and reloaded without Hydra (docs/models.md)."""

from .group import ModelGroup, model_seed
from .mlp import MLPParams, ThorMLP, clipped_categorical_crossentropy
from .training import LibraryModule, TrainParams, lr_at_epoch, make_optimizer

__all__ = ["MLPParams", "ThorMLP", "clipped_categorical_crossentropy", "ModelGroup", "model_seed", "TrainParams",
           "lr_at_epoch", "make_optimizer", "LibraryModule"]
