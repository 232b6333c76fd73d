"""The one adapter from :class:`thor2exp.models.library.ModelLibrary` to the decision's :class:`Predictor`, and
the check that a library was trained on the descriptors being evaluated.

``descriptor key`` here = a hash of the descriptor-defining parameters (``descriptor.descriptors`` and
``descriptor.view``: slicing, diagrams, images, TOPS2, layers, view normalisation); the cloud / synthetic /
facts settings differ by design between the training views and the test frames, and so does
``view.occlusion_flip`` (the training path never flips), which is left out. A field added after keys existed
(``KEY_OPTIONAL_FIELDS`` of its dataclass, e.g. ``tops2.delta``) is left out while it holds its default, so the
keys of libraries trained before it existed stay valid. The library side is read from
the training cache entry each model records (``cache_path``/meta.json), the evaluation side from the evaluation
cache entry; the colour-network key is compared as recorded.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError
from ..hashing import stable_hash

__all__ = ["LibraryPredictor", "run_requests", "make_pool", "resolve_library_dir", "descriptor_key_of", "library_keys",
           "check_library_keys", "library_dimensions"]


def resolve_library_dir(path: str | Path) -> Path:
    """A model library folder from ``library=``: a train run folder (its ``train_summary.json`` names the
    library) or the library folder itself."""
    p = Path(path)
    if not p.is_dir():
        raise ConfigError(f"library={p}: no such folder (a thor2-train run folder or its library_dir)")
    summ = p / "train_summary.json"
    if summ.is_file():
        try:
            lib = json.loads(summ.read_text())["library_dir"]
        except (ValueError, KeyError) as e:
            raise ConfigError(f"{summ}: unreadable train summary ({e}); pass the library folder instead") from e
        lp = Path(lib)
        if not lp.is_absolute() and not lp.is_dir():
            lp = p / lib
        return lp
    return p


#: (block path, field) of the descriptor parameters that are not part of the descriptor key at all: test-time only.
_TEST_TIME_ONLY = ((("view",), "occlusion_flip"),)


def _optional_defaults() -> list[tuple[tuple[str, ...], str, Any]]:
    """(block path, field, default) of every ``KEY_OPTIONAL_FIELDS`` entry of the descriptor-defining blocks."""
    import dataclasses

    from ..descriptors.params import DescriptorParams
    from ..geometry import ViewParams

    out = []

    def walk(cls: type, path: tuple[str, ...]) -> None:
        for f in dataclasses.fields(cls):
            if f.name in getattr(cls, "KEY_OPTIONAL_FIELDS", ()):
                out.append((path, f.name, f.default))
            if f.default_factory is not dataclasses.MISSING:  # a nested parameter block
                sub = f.default_factory()
                if dataclasses.is_dataclass(sub):
                    walk(type(sub), path + (f.name,))

    walk(DescriptorParams, ("descriptors",))
    walk(ViewParams, ("view",))
    return out


def _key_blocks(describe: Mapping[str, Any]) -> dict[str, Any]:
    """The ``descriptors`` and ``view`` blocks of a JSON DescribeParams as they enter the descriptor key."""
    blocks = {"descriptors": json.loads(json.dumps(describe["descriptors"])), "view": dict(describe["view"])}

    def drop(path: tuple[str, ...], name: str, only_if: Any = None, always: bool = False) -> None:
        d: Any = blocks
        for p in path:
            d = d.get(p) if isinstance(d, dict) else None
        if isinstance(d, dict) and name in d and (always or d[name] == only_if):
            del d[name]

    for path, name in _TEST_TIME_ONLY:
        drop(path, name, always=True)
    for path, name, default in _optional_defaults():
        drop(path, name, only_if=default)
    return blocks


def descriptor_key_of(describe: Mapping[str, Any]) -> str:
    """The descriptor key of a (JSON view of) DescribeParams: its ``descriptors`` and ``view`` blocks (without
    the test-time-only ``view.occlusion_flip``, and without optional fields at their defaults)."""
    try:
        b = _key_blocks(describe)
        return stable_hash("thor2exp.descriptor", b["descriptors"], b["view"], length=16)
    except KeyError as e:
        raise ConfigError(f"descriptor parameters without the {e} block; the cache entry is from another "
                          f"version, rebuild it") from None


def _entry_describe(cache_path: str | Path) -> Mapping[str, Any] | None:
    meta = Path(cache_path) / "meta.json"
    try:
        return json.loads(meta.read_text())["config"]["describe"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def run_requests(predict: Any, requests: list[tuple[str, str, int, np.ndarray]], pool: Any) -> list[np.ndarray]:
    """``[predict(*r) for r in requests]``, on the thread ``pool`` when given (the most expensive first, results in
    request order). Each forward pass is independent and computed exactly as alone (the same model, rows and
    kernel), so running them concurrently changes no value."""
    if pool is None or len(requests) < 2:
        return [predict(*r) for r in requests]
    order = sorted(range(len(requests)), key=lambda i: -requests[i][3].size)
    futures = {i: pool.submit(predict, *requests[i]) for i in order}
    return [futures[i].result() for i in range(len(requests))]


def make_pool(threads: int, name: str) -> Any:
    """A thread pool of ``threads`` workers, or None for ``threads == 1`` (checked: a positive integer)."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ConfigError(f"model_threads={threads!r}: a positive integer (forward passes run concurrently)")
    if threads == 1:
        return None
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=threads, thread_name_prefix=name)


class LibraryPredictor:
    """:class:`~thor2exp.eval.decision.Predictor` over a ModelLibrary (inference mode, float32, no grad).

    ``threads``: forward passes of different models run concurrently on that many Python threads
    (:meth:`predict_many`; torch releases the GIL inside its kernels). For the few-row passes of a robot frame,
    which are memory-bound (each reads its model's 10-40 MB of first-layer weights), use 2 with one torch thread
    (``torch.set_num_threads(1)``): torch's own threads on a handful of rows only add synchronisation. For the
    evaluation's large batches keep 1 and let torch use the cores. The models are in eval mode from
    :func:`~thor2exp.models.library.load_model`; no weights are copied or converted per call.
    """

    def __init__(self, library: Any, batch_size: int = 16384, threads: int = 1):
        self.library = library
        self.batch_size = int(batch_size)
        names = None
        dims: dict[str, int] = {}
        for key in library:
            lm = library[key]
            cn = tuple(lm.info["class_names"])
            if names is None:
                names, first = cn, lm.path
            elif cn != names:
                raise ConfigError(f"model library {library.root}: {lm.path} has classes {list(cn)} but {first} has "
                                  f"{list(names)}; every model of a library must share one class list")
            fam = str(lm.info["family"])
            d = int(lm.info["per_layer_dim"])
            if dims.setdefault(fam, d) != d:
                raise ConfigError(f"{lm.path}: per_layer_dim {d}, other {fam} models have {dims[fam]}")
        self.class_names: tuple[str, ...] = tuple(names or ())
        self._dims = dims
        self.max_layers = max(int(k[2]) for k in library)
        self.families = tuple(sorted(dims))
        self._models = {k: library[k].model for k in library}
        self._pool = make_pool(threads, "thor2exp-models")

    def per_layer_dim(self, family: str) -> int:
        if family not in self._dims:
            raise ConfigError(f"model library {self.library.root}: no {family} models (families {list(self._dims)})")
        return self._dims[family]

    def has(self, family: str, view_set: str, layers: int) -> bool:
        return (family, view_set, int(layers)) in self._models

    def predict(self, family: str, view_set: str, layers: int, x: np.ndarray) -> np.ndarray:
        import torch

        model = self._models[(family, view_set, int(layers))]
        xs = np.ascontiguousarray(x, dtype=np.float32)
        with torch.inference_mode():  # thread-local: set in the thread that runs the pass
            if len(xs) <= self.batch_size:
                return model.predict_proba(torch.from_numpy(xs)).numpy()
            out = np.empty((len(xs), len(self.class_names)), dtype=np.float32)
            for i in range(0, len(xs), self.batch_size):
                out[i:i + self.batch_size] = model.predict_proba(torch.from_numpy(xs[i:i + self.batch_size])).numpy()
        return out

    def predict_many(self, requests: list[tuple[str, str, int, np.ndarray]]) -> list[np.ndarray]:
        """``predict`` of each (family, view_set, layers, x), concurrently on ``threads`` threads."""
        return run_requests(self.predict, requests, self._pool)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def library_keys(library: Any, family: str) -> tuple[str | None, str | None, str]:
    """(descriptor key, colour-network key, where) of a family's models; the models must agree."""
    seen: dict[tuple[str | None, str | None], str] = {}
    for key in library:
        if key[0] != family:
            continue
        lm = library[key]
        desc = _entry_describe(lm.info.get("cache_path", ""))
        dk = None if desc is None else descriptor_key_of(desc)
        seen.setdefault((dk, lm.info.get("colornet_key")), str(lm.path))
    if len(seen) > 1:
        raise ConfigError(f"model library {library.root}: the {family} models were trained on different descriptors: "
                          f"{ {v: k for k, v in seen.items()} }")
    (dk, ck), where = next(iter(seen.items()))
    return dk, ck, where


def check_library_keys(library: Any, families: tuple[str, ...], eval_descriptor_key: str,
                       eval_colornet_key: str | None, eval_where: str) -> dict[str, Any]:
    """Raise :class:`ConfigError` naming both keys when a family's models were trained on other descriptors (or
    another colour network) than the evaluation cache holds. M1 (TOPS) does not depend on the colour network.
    Returns the keys compared (for metrics.json)."""
    out = {"eval": {"descriptor_key": eval_descriptor_key, "colornet_key": eval_colornet_key}}
    for f in families:
        dk, ck, where = library_keys(library, f)
        if dk is None:
            raise ConfigError(f"{where}: its training cache entry (model.json cache_path) is not readable, so the "
                              f"descriptor key of the library cannot be checked against {eval_where}")
        if dk != eval_descriptor_key:
            raise ConfigError(f"descriptor key mismatch: the {f} library ({where}) was trained on descriptor key "
                              f"{dk} but the evaluation cache ({eval_where}) has descriptor key {eval_descriptor_key}; "
                              f"evaluate with the descriptor settings the library was trained with")
        if f == "m2" and ck != eval_colornet_key:
            raise ConfigError(f"colour-network key mismatch: the m2 library ({where}) was trained with colornet key "
                              f"{ck} but the evaluation cache ({eval_where}) has colornet key {eval_colornet_key}")
        out[f] = {"descriptor_key": dk, "colornet_key": ck}
    return out


def library_dimensions(library_dir: Path, lib_classes: tuple[str, ...]) -> dict[str, Any]:
    """``resolve_rules``' library arguments: the class extents the library recorded (``classes.json``; none for a
    library trained before they were recorded) and the file they came from."""
    from ..models.library import CLASSES_JSON, read_classes_json

    path = Path(library_dir) / CLASSES_JSON
    doc = read_classes_json(library_dir)
    if doc is None:
        return {"library_dimensions": {}, "library_source": f"{path} is missing"}
    if list(doc["class_names"]) != list(lib_classes):
        raise ConfigError(f"{path}: lists the classes {doc['class_names']}, but the library's models have "
                          f"{list(lib_classes)}; rerun thor2-train on this library to rewrite it")
    return {"library_dimensions": {k: tuple(v) for k, v in doc["extent_m"].items()}, "library_source": str(path)}
