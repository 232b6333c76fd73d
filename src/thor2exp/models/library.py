"""Model folders on disk and :class:`ModelLibrary`, which rebuilds every model without Hydra.

Layout (one folder per model; written to a temporary folder and renamed into place, so a folder either is
complete or does not exist)::

    <library_dir>/<family>/<view_set>/L<l>/weights.safetensors   the ThorMLP state dict (safetensors: no pickle)
    <library_dir>/<family>/<view_set>/L<l>/bn_recalibrated.safetensors
                                                                  every BatchNorm's running mean / variance
                                                                  re-estimated on the training rows after
                                                                  training (models.convergence; used only with
                                                                  ``bn_statistics="recalibrated"``)
    <library_dir>/<family>/<view_set>/L<l>/model.json            format, architecture, class names in order,
                                                                  input size, descriptor cache key, colour
                                                                  network key, seed, recipe + its key, git
                                                                  commit, final metrics, convergence figures,
                                                                  learning curves, tensor shapes, the SHA-256
                                                                  of each weights file
    <library_dir>/classes.json                                   the library's classes in order and each class's
                                                                  extent (metres, the rendered pose) from the
                                                                  view library: the rule codes' dimensions

Integrity: :func:`load_model` (every reader: ``ModelLibrary``, ``thor2-eval``, ``thor2-recognize``) checks the
weights files' SHA-256 (``weights.safetensors``, and ``bn_recalibrated.safetensors`` where it is used) against
``model.json`` and raises a :class:`~thor2exp.errors.DatasetError` naming the
file on a mismatch. Folders of format version 1 (written before checksums) still load, with one warning per
process saying that their weights cannot be checked; ``thor2-train`` does not reuse them (it cannot tell their
recipe), it asks for them to be deleted and retrained.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import torch

from ..errors import ConfigError, DatasetError, DiskFullError, is_disk_full
from ..runinfo import atomic_write_bytes, atomic_write_text
from .mlp import ThorMLP

__all__ = ["MODEL_FORMAT", "MODEL_FORMAT_VERSION", "WEIGHTS_FILE", "BN_RECALIBRATED_FILE", "MODEL_JSON",
           "BN_STATISTICS", "model_dir", "save_model", "load_model", "read_model_json", "check_keys", "LoadedModel",
           "ModelLibrary", "sha256_hex", "verify_weights", "READABLE_VERSIONS", "CLASSES_JSON", "CLASSES_FORMAT", "write_classes_json",
           "read_classes_json"]

log = logging.getLogger(__name__)

MODEL_FORMAT = "thor2exp.model"
MODEL_FORMAT_VERSION = 2
#: Versions :func:`read_model_json` accepts (1: no weights checksum, no recipe).
READABLE_VERSIONS = (1, 2)
WEIGHTS_FILE = "weights.safetensors"
BN_RECALIBRATED_FILE = "bn_recalibrated.safetensors"
MODEL_JSON = "model.json"
#: which BatchNorm running statistics a loaded model uses: as trained (THOR), or re-estimated after training.
BN_STATISTICS = ("trained", "recalibrated")
CLASSES_JSON = "classes.json"
CLASSES_FORMAT = "thor2exp.library-classes"


def model_dir(library_dir: str | Path, family: str, view_set: str, layers: int) -> Path:
    return Path(library_dir) / family / view_set / f"L{int(layers)}"


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def save_model(folder: str | Path, state: Mapping[str, torch.Tensor], info: Mapping[str, Any],
               bn_recalibrated: Mapping[str, torch.Tensor] | None = None, key: str = "library_dir") -> Path:
    """Write ``weights.safetensors`` (+ ``bn_recalibrated.safetensors``) + ``model.json`` (with each weights
    file's SHA-256) into a temporary sibling and rename it to ``folder``. All files get the same mode (0666 minus
    the umask). A failure leaves no temporary folder; a full disk raises :class:`DiskFullError` naming ``key``."""
    from safetensors.torch import save

    folder = Path(folder)
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}"
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
        blob = save(tensors, metadata={"format": MODEL_FORMAT})
        atomic_write_bytes(tmp / WEIGHTS_FILE, blob)
        doc = dict(info, format=MODEL_FORMAT, format_version=MODEL_FORMAT_VERSION, weights=WEIGHTS_FILE,
                   sha256={WEIGHTS_FILE: sha256_hex(blob)},
                   tensors={k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")}
                            for k, v in tensors.items()})
        if bn_recalibrated is not None:
            bad = sorted(set(bn_recalibrated) - set(tensors))
            if bad:
                raise ValueError(f"bn_recalibrated: {bad} are not tensors of the model")
            bn_blob = save({k: v.detach().cpu().contiguous() for k, v in bn_recalibrated.items()},
                           metadata={"format": MODEL_FORMAT})
            atomic_write_bytes(tmp / BN_RECALIBRATED_FILE, bn_blob)
            doc["bn_recalibrated"] = BN_RECALIBRATED_FILE
            doc["sha256"][BN_RECALIBRATED_FILE] = sha256_hex(bn_blob)
        atomic_write_text(tmp / MODEL_JSON, json.dumps(doc, indent=2, sort_keys=True, default=str))
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, Exception) and is_disk_full(e):
            raise DiskFullError(folder, key) from e
        raise
    return folder


def read_model_json(folder: str | Path) -> dict[str, Any]:
    path = Path(folder) / MODEL_JSON
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise ConfigError(f"{path}: no model.json; this is not a model folder (train it with thor2-train)") from e
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: unreadable model.json ({e}); delete the folder and train the model again") from e
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: holds a JSON {type(doc).__name__}, not the object a model.json is; delete the "
                          f"folder and train the model again")
    if doc.get("format") != MODEL_FORMAT or doc.get("format_version") not in READABLE_VERSIONS:
        raise ConfigError(f"{path}: format {doc.get('format')} v{doc.get('format_version')}, expected "
                          f"{MODEL_FORMAT} v{MODEL_FORMAT_VERSION}; retrain the model")
    return doc


def check_keys(info: Mapping[str, Any], descriptor_key: str | None, colornet_key: str | None, where: str) -> None:
    """Raise :class:`ConfigError` naming both keys when a model was trained on other descriptors."""
    for name, have in (("descriptor_key", descriptor_key), ("colornet_key", colornet_key)):
        if info.get(name) != have:
            raise ConfigError(f"{where}: the model was trained with {name} {info.get(name)!r} but the data has "
                              f"{name} {have!r}; use a library trained on this data (or retrain: delete {where})")


@dataclass(frozen=True)
class LoadedModel:
    """A rebuilt model (eval mode) and its ``model.json``."""

    model: ThorMLP
    info: Mapping[str, Any]
    path: Path

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.info["class_names"])

    @property
    def layers(self) -> int:
        return int(self.info["layers"])


def _checked_bytes(path: Path, doc: Mapping[str, Any], folder: Path) -> bytes:
    """The bytes of a weights file of ``folder``, checked against the SHA-256 ``model.json`` records for it (none
    recorded: format v1, unchecked)."""
    try:
        blob = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"{path}: unreadable weights ({e}); delete {folder} and train the model again") from e
    sums = doc.get("sha256")
    recorded = sums.get(path.name) if isinstance(sums, Mapping) else None
    if recorded is not None:
        actual = sha256_hex(blob)
        if actual != recorded:
            raise DatasetError(path, f"SHA-256 {actual[:16]}... differs from the {str(recorded)[:16]}... recorded in "
                                     f"{folder / MODEL_JSON}: the weights were changed or corrupted after training; "
                                     f"delete {folder} and train the model again")
    return blob


def verify_weights(folder: str | Path, doc: Mapping[str, Any] | None = None) -> None:
    """Check every file whose SHA-256 ``model.json`` records (the weights, the recalibrated BN statistics) without
    building the model: a :class:`DatasetError` naming the file on a mismatch (what a reused model must pass)."""
    folder = Path(folder)
    doc = read_model_json(folder) if doc is None else doc
    sums = doc.get("sha256")
    for name in (sums if isinstance(sums, Mapping) else {}):
        _checked_bytes(folder / str(name), doc, folder)


def load_model(folder: str | Path, bn_statistics: str = "trained", warn_unchecked: bool = True) -> LoadedModel:
    """Rebuild the ThorMLP of a model folder; its weights file must have the SHA-256 recorded in ``model.json``
    (:class:`DatasetError` naming the file otherwise) and match it tensor by tensor. A folder without a checksum
    (format v1) loads with a logged warning (``warn_unchecked=False``: the caller warns).

    ``bn_statistics="recalibrated"``: every BatchNorm's running mean / variance from ``bn_recalibrated.safetensors``
    (re-estimated on the training rows after training; the ``bn_recalibration`` ablation) instead of the trained
    ones."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    if bn_statistics not in BN_STATISTICS:
        raise ConfigError(f"bn_statistics={bn_statistics!r}: choose one of {list(BN_STATISTICS)}")
    folder = Path(folder)
    doc = read_model_json(folder)
    arch = doc["architecture"]
    model = ThorMLP(int(arch["input_dim"]), int(arch["n_classes"]), arch["params"], seed=int(doc.get("model_seed", 0)))
    wpath = folder / doc.get("weights", WEIGHTS_FILE)
    blob = _checked_bytes(wpath, doc, folder)
    if not isinstance(doc.get("sha256"), Mapping) and warn_unchecked:
        log.warning("%s: written before weights checksums (model.json v%s), so its weights cannot be checked; "
                    "retrain it to get one", folder, doc.get("format_version"))
    try:
        state = load(blob)
    except (OSError, SafetensorError) as e:
        raise ConfigError(f"{wpath}: unreadable weights ({e}); delete {folder} and train the model again") from e
    expect = model.state_dict()
    recorded = doc.get("tensors", {})
    for name, t in expect.items():
        if name not in state:
            raise ConfigError(f"{wpath}: no tensor {name!r}; the weights do not belong to the architecture in "
                              f"{folder / MODEL_JSON}")
        shp = list(state[name].shape)
        if shp != list(t.shape) or (name in recorded and recorded[name]["shape"] != shp):
            raise ConfigError(f"{wpath}: tensor {name!r} has shape {shp}, but {folder / MODEL_JSON} describes "
                              f"{list(t.shape)} (recorded {recorded.get(name, {}).get('shape')}); the folder is "
                              f"inconsistent, delete it and train the model again")
    extra = sorted(set(state) - set(expect))
    if extra:
        raise ConfigError(f"{wpath}: unexpected tensors {extra[:5]}; they do not belong to the architecture in "
                          f"{folder / MODEL_JSON}")
    if bn_statistics == "recalibrated":
        state = dict(state)
        state.update(_recalibrated(folder, doc, expect))
    model.load_state_dict(state)
    model.eval()
    return LoadedModel(model=model, info=doc, path=folder)


def _recalibrated(folder: Path, doc: Mapping[str, Any], expect: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load

    name = doc.get("bn_recalibrated")
    if not name:
        raise ConfigError(f"{folder / MODEL_JSON}: no recalibrated BatchNorm statistics (trained before they were "
                          f"recorded); retrain the library to use bn_statistics=recalibrated")
    path = folder / str(name)
    try:
        stats = load(_checked_bytes(path, doc, folder))
    except SafetensorError as e:
        raise ConfigError(f"{path}: unreadable recalibrated BatchNorm statistics ({e}); delete {folder} and "
                          f"train the model again") from e
    for k, v in stats.items():
        if k not in expect or not k.endswith(("running_mean", "running_var")) or v.shape != expect[k].shape:
            raise ConfigError(f"{path}: tensor {k!r} {list(v.shape)} is not a BatchNorm statistic of the model in "
                              f"{folder / MODEL_JSON}; delete the folder and train the model again")
    return stats


class ModelLibrary:
    """Every model under a library folder: ``lib[(family, view_set, l)]`` -> :class:`LoadedModel`."""

    def __init__(self, root: Path, models: Mapping[tuple[str, str, int], LoadedModel]):
        self.root = Path(root)
        self.models = dict(sorted(models.items()))

    @classmethod
    def load(cls, path: str | Path, bn_statistics: str = "trained") -> "ModelLibrary":
        """Every model folder under ``path`` (``bn_statistics``: see :func:`load_model`)."""
        root = Path(path)
        if not root.is_dir():
            raise ConfigError(f"model library {root}: no such folder (train it with thor2-train library_dir={root})")
        models = {}
        unchecked = []
        for mj in sorted(root.glob(f"*/*/L*/{MODEL_JSON}")):
            folder = mj.parent
            lm = load_model(folder, bn_statistics, warn_unchecked=False)
            key = (str(lm.info["family"]), str(lm.info["view_set"]), int(lm.info["layers"]))
            models[key] = lm
            if not isinstance(lm.info.get("sha256"), Mapping):
                unchecked.append(key)
        if not models:
            raise ConfigError(f"model library {root}: no model folders (<family>/<view_set>/L<l>/model.json)")
        if unchecked:  # one line for the library, not one per model
            log.warning("model library %s: %d of %d models were written before weights checksums (model.json v1), "
                        "so their weights cannot be checked; retrain them to get one", root, len(unchecked),
                        len(models))
        return cls(root, models)

    def __getitem__(self, key: tuple[str, str, int]) -> LoadedModel:
        try:
            return self.models[(key[0], key[1], int(key[2]))]
        except KeyError:
            raise KeyError(f"{self.root}: no model {key}; available: {list(self.models)}") from None

    def __iter__(self) -> Iterator[tuple[str, str, int]]:
        return iter(self.models)

    def __len__(self) -> int:
        return len(self.models)

    def check_data(self, descriptor_key: str, colornet_key: str | None) -> None:
        """Every model must have been trained on the descriptors it is about to be used with."""
        for lm in self.models.values():
            check_keys(lm.info, descriptor_key, colornet_key, str(lm.path))


def write_classes_json(library_dir: str | Path, class_names, extents_m: Mapping[str, Any], views_root: str) -> Path:
    """``<library_dir>/classes.json``: the class names in class-id order and, per class, the AABB extent
    ``[x, y, z]`` in metres of its mesh in the pose it was rendered in (the view library's ``extent_m``; classes of
    a library rendered before that was recorded have none). Written atomically, and only when its content changes
    (a rerun of thor2-train over a finished library adds it to an older library without retraining)."""
    path = Path(library_dir) / CLASSES_JSON
    doc = {"format": CLASSES_FORMAT, "version": 1, "class_names": [str(c) for c in class_names],
           "extent_m": {str(c): [float(x) for x in extents_m[c]] for c in class_names if c in extents_m},
           "views_root": str(views_root)}
    text = json.dumps(doc, indent=2, sort_keys=True)
    if not (path.is_file() and path.read_text() == text):
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, text)
    return path


def read_classes_json(library_dir: str | Path) -> dict[str, Any] | None:
    """The ``classes.json`` of a library folder (:func:`write_classes_json`), or None when it has none; a corrupt
    one raises :class:`ConfigError` naming it."""
    path = Path(library_dir) / CLASSES_JSON
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: unreadable ({e}); rerun thor2-train on this library to rewrite it") from e
    if not isinstance(doc, dict) or doc.get("format") != CLASSES_FORMAT or not isinstance(doc.get("class_names"), list) \
            or not isinstance(doc.get("extent_m"), dict):
        raise ConfigError(f"{path}: not a {CLASSES_FORMAT} file; rerun thor2-train on this library to rewrite it")
    return doc
