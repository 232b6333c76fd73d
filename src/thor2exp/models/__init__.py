"""The model library: THOR's view-set MLPs (spec §5.3), trained side by side per (family, view set), saved as
safetensors + ``model.json`` folders and reloaded without Hydra (docs/models.md).

The training names (``LibraryModule``, ``TrainParams``, ``lr_at_epoch``, ``make_optimizer``) import Lightning, so
they load on first use: importing ``thor2exp.models.*`` for inference or for the crop workers does not."""

from typing import Any

from .group import ModelGroup, model_seed
from .mlp import MLPParams, ThorMLP, clipped_categorical_crossentropy

__all__ = ["MLPParams", "ThorMLP", "clipped_categorical_crossentropy", "ModelGroup", "model_seed", "TrainParams",
           "lr_at_epoch", "make_optimizer", "LibraryModule"]

_TRAINING = ("LibraryModule", "TrainParams", "lr_at_epoch", "make_optimizer")


def __getattr__(name: str) -> Any:
    if name in _TRAINING:
        from . import training

        return getattr(training, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
