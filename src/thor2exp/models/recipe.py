"""What made a trained model: the resolved recipe, its fingerprint, and the reuse rule of ``thor2-train``.

A model folder records ``recipe`` (below) and ``recipe_key`` (its SHA-256) in ``model.json``. A rerun reuses a
finished model only when its recipe equals the run's; a folder that holds another recipe's model is an error
naming the keys that differ (``thor2-train`` never overwrites a finished model silently, nor reuses one).

The recipe of model l of a (family, view set):

* ``data``: the descriptor cache key, the colour-network key, the class names in class-id order, the inputs per
  layer, the resolved split (``SplitParams``) and the sample order;
* ``seed``, ``batch_size``, ``layers`` (l), ``family``, ``view_set``;
* ``model``: every ``MLPParams`` field; ``train``: every ``TrainParams`` field (epochs, learning rates, schedule,
  Adam settings, ``weights=last|best``, the Adam implementation, ...);
* ``trainer``: the ``trainer`` config without the keys that only change what is printed (``name``,
  ``log_every_n_steps``, ``enable_model_summary``): accelerator, devices, strategy, precision, ``deterministic``,
  ``limit_*_batches``, ``check_val_every_n_epoch``, ...

Left out on purpose, because they do not change the weights (tested where it matters): ``group`` (side by side
or one at a time), ``jobs``, ``num_workers``, ``checkpoint_every_n_epochs`` (a resumed run equals an
uninterrupted one), ``progress``, the logger.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, Mapping, Sequence

from ..config import to_plain
from .mlp import MLPParams
from .training import TrainParams

__all__ = ["RECIPE_VERSION", "RECIPE_CKPT_KEY", "OUTPUT_ONLY_TRAINER_KEYS", "model_recipe", "recipe_key",
           "recipe_diff"]

RECIPE_VERSION = 1
#: The entry of a training checkpoint that holds the recipe of the group it trains (checked at a resume).
RECIPE_CKPT_KEY = "thor2exp_recipe"
#: Trainer keys that change only the console / logs, never the weights.
OUTPUT_ONLY_TRAINER_KEYS = ("name", "log_every_n_steps", "enable_model_summary")


def _canonical(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def model_recipe(data: Any, layers: int | Sequence[int], cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The recipe (module doc) of model ``layers`` (or, for a list, of the group trained together) of ``data``
    (a :class:`~thor2exp.models.data.LibraryData`) under the ``thor2-train`` config ``cfg``."""
    dm = data.datamodule
    split = getattr(dm, "split", None)
    trainer = dict(to_plain(cfg.get("trainer")) or {})
    return _canonical({
        "version": RECIPE_VERSION,
        "family": data.family, "view_set": data.view_set,
        "layers": [int(v) for v in layers] if isinstance(layers, (list, tuple)) else int(layers),
        "data": {"descriptor_key": data.descriptor_key, "colornet_key": data.colornet_key,
                 "class_names": list(data.class_names), "per_layer_dim": int(data.per_layer_dim),
                 "split": dataclasses.asdict(split) if dataclasses.is_dataclass(split) else to_plain(cfg.get("split")),
                 "sample_order": getattr(dm, "sample_order", None)},
        "seed": int(cfg["seed"]),
        "batch_size": int(cfg["batch_size"]),
        "model": MLPParams.from_config(cfg.get("model")).to_dict(),
        "train": TrainParams.from_config(cfg.get("train")).to_dict(),
        "trainer": {k: v for k, v in sorted(trainer.items()) if k not in OUTPUT_ONLY_TRAINER_KEYS},
    })


def recipe_key(recipe: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of the canonical JSON of ``recipe``."""
    return hashlib.sha256(json.dumps(_canonical(recipe), sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, Mapping):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def recipe_diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """``"<dotted key> <old> -> <new>"`` for every key whose value differs (``<unset>`` where one side lacks it)."""
    a, b = _flat(_canonical(old)), _flat(_canonical(new))
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k, "<unset>") != b.get(k, "<unset>"):
            out.append(f"{k} {json.dumps(a[k]) if k in a else '<unset>'} -> {json.dumps(b[k]) if k in b else '<unset>'}")
    return out
