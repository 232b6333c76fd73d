"""A model library's validation rows -> the :class:`~thor2exp.eval.fusion.FusionFit` of the fitted fusion rules
(``calibrated``, ``percentile``; docs/eval.md "Fusion rules"). Never a row of the evaluated dataset.

For every (family, view set) of the library, the validation split of the synthetic training views exactly as
training drew it: :func:`thor2exp.models.data.library_data` (the one adapter to the training DataModule) over the
view library ``views_root``, with the describe parameters and cache folder of the training cache entry each model
records (``model.json`` ``cache_path``) and the split it records (``model.json`` ``split``). The entry that gives
must be the recorded one (else an error names both). Every model (family, view set, L) predicts the X_L of its set's
validation rows. Per family, over all its models' validation predictions: the temperature minimising the NLL
(:func:`~thor2exp.eval.fusion.fit_temperature`) and the ascending top-1 confidences (the percentile reference).

Computed once per library and rows: ``<cache_dir>/fusion_fit/<key>/`` (``fit.json``, ``confidences.npz``), ``key``
= hash of every model's weights checksum (SHA-256 of its loaded state dict: with ``bn_statistics=recalibrated`` the
recalibrated BatchNorm statistics), every set's validation rows (the training cache entry's key, the rows and their
labels) and the fit settings. A retrained library (other weights)
or another split gets another entry; the same library evaluated again (another rule, another dataset) reuses it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import ConfigError
from ..hashing import stable_hash
from ..runinfo import atomic_write_text
from .fusion import LOG_P_FLOOR, T_MAX, T_MIN, FusionFit, fit_temperature, log_probs

__all__ = ["FIT_STAGE", "FIT_VERSION", "resolve_views_root", "weights_checksum", "validation_sets", "library_fit"]

FIT_STAGE = "fusion_fit"
FIT_VERSION = 1
#: validation rows per forward pass
_CHUNK = 2048


def resolve_views_root(views_root: str | Path | None, library_arg: str | Path) -> Path:
    """The synthetic view library a library was trained on: ``views_root`` when given, else the ``dataset.root``
    recorded in the ``run_info.json`` of ``library=`` when that is a thor2-train run folder."""
    if views_root not in (None, ""):
        p = Path(str(views_root))
        if not p.is_dir():
            raise ConfigError(f"views_root={p}: no such folder (the synthetic view library the models were trained on)")
        return p
    info = Path(library_arg) / "run_info.json"
    try:
        root = json.loads(info.read_text())["config"]["dataset"]["root"]
    except (OSError, ValueError, KeyError, TypeError):
        root = None
    if root in (None, "", "???") or not Path(str(root)).is_dir():
        raise ConfigError(f"the fitted fusion rules (calibrated, percentile) fit on the library's validation rows, "
                          f"so they need the synthetic view library it was trained on: set views_root=<that folder> "
                          f"(library={library_arg} is not a thor2-train run folder that records it)")
    return Path(str(root))


def weights_checksum(model: Any) -> str:
    """SHA-256 over a loaded model's state dict (names, dtypes, shapes, bytes, in name order): the weights as they
    predict, so BatchNorm statistics loaded from elsewhere (``bn_statistics=recalibrated``) give another checksum
    than the trained ones."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        a = t.detach().cpu().contiguous().numpy()
        h.update(f"{name}:{a.dtype}:{list(a.shape)};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:20]


def _entry_describe(cache_path: str, where: str) -> Mapping[str, Any]:
    meta = Path(cache_path) / "meta.json"
    try:
        return json.loads(meta.read_text())["config"]["describe"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"{where}: its training cache entry {cache_path} is not readable ({e}); the validation rows "
                          f"of the library cannot be rebuilt (prepare the views again with the library's settings)") \
            from None


def validation_sets(library: Any, views_root: str | Path, colornet: Mapping[str, Any] | None
                    ) -> dict[tuple[str, str], Any]:
    """(family, view set) -> the :class:`~thor2exp.models.data.LibraryData` of the library's training data (its
    ``datamodule.val_set`` holds the validation rows), checked to come from the cache entry the models record."""
    from ..models.data import library_data

    groups: dict[tuple[str, str], list[Any]] = {}
    for key in library:
        groups.setdefault((str(key[0]), str(key[1])), []).append(library[key])
    out = {}
    for (family, view_set), models in sorted(groups.items()):
        first = models[0]
        paths = {str(m.info.get("cache_path")) for m in models}
        splits = {json.dumps(m.info.get("split"), sort_keys=True) for m in models}
        if len(paths) != 1 or len(splits) != 1:
            raise ConfigError(f"{library.root}/{family}/{view_set}: its models record different training data "
                              f"(cache entries {sorted(paths)}, splits {sorted(splits)}); retrain them together")
        cache_path = paths.pop()
        describe = _entry_describe(cache_path, str(first.path))
        data = library_data(family, view_set, str(views_root), str(Path(cache_path).parents[1]), descriptor=describe,
                            colornet=colornet, split=first.info.get("split"), prepare=False, count=False)
        if Path(data.cache_path).resolve() != Path(cache_path).resolve():
            raise ConfigError(f"{first.path}: trained on the descriptor cache entry {cache_path}, but the view library "
                              f"{views_root} with the library's descriptor / colour-network settings gives "
                              f"{data.cache_path}; set views_root= the view library the library was trained on")
        if tuple(data.class_names) != tuple(first.class_names):
            raise ConfigError(f"{first.path}: classes {list(first.class_names)}, but its training views {views_root} "
                              f"have {list(data.class_names)}")
        out[(family, view_set)] = data
    return out


def _load(folder: Path, key: str) -> FusionFit | None:
    try:
        doc = json.loads((folder / "fit.json").read_text())
        with np.load(folder / "confidences.npz", allow_pickle=False) as z:
            conf = {f: z[f] for f in z.files}
    except (OSError, ValueError, KeyError):
        return None
    if doc.get("key") != key or doc.get("version") != FIT_VERSION:
        return None
    info = dict(doc["info"], cache=str(folder), reused=True)
    return FusionFit({f: float(t) for f, t in doc["temperature"].items()}, conf, info)


def _save(folder: Path, key: str, fit: FusionFit) -> None:
    import io

    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    buf = io.BytesIO()
    np.savez(buf, **{f: np.asarray(c, np.float32) for f, c in fit.confidences.items()})
    (tmp / "confidences.npz").write_bytes(buf.getvalue())
    info = {k: v for k, v in fit.info.items() if k not in ("cache", "reused")}
    atomic_write_text(tmp / "fit.json", json.dumps({"key": key, "version": FIT_VERSION,
                                                    "temperature": dict(fit.temperature), "info": info},
                                                   indent=2, sort_keys=True))
    if folder.exists():  # an unreadable or stale entry under this key (_load refused it): replace it
        shutil.rmtree(folder, ignore_errors=True)
    try:
        os.replace(tmp, folder)
    except OSError:  # another process wrote the same entry just now: keep its (identical) result
        shutil.rmtree(tmp, ignore_errors=True)


def library_fit(library: Any, predictor: Any, views_root: str | Path, colornet: Mapping[str, Any] | None,
                cache_dir: str | Path, families: Sequence[str] = ("m1", "m2"), progress: bool = True) -> FusionFit:
    """The :class:`FusionFit` of ``library`` (a :class:`~thor2exp.models.library.ModelLibrary`, ``predictor`` its
    :class:`~thor2exp.eval.library.LibraryPredictor`) from its validation rows; cached (module docstring)."""
    sets = {k: v for k, v in validation_sets(library, views_root, colornet).items() if k[0] in families}
    missing = [f for f in families if not any(k[0] == f for k in sets)]
    if missing:
        raise ConfigError(f"model library {library.root}: no {missing} models to fit the fusion on")
    models = sorted((k for k in library if k[0] in families), key=lambda k: (k[0], k[1], int(k[2])))
    weights = [(f, vs, int(lay), weights_checksum(library[(f, vs, lay)].model)) for f, vs, lay in models]
    rows = []
    for (f, vs), data in sorted(sets.items()):
        val = data.datamodule.val_set
        rows.append((f, vs, data.descriptor_key, _sha(val.rows), _sha(val.labels), int(len(val))))
    key = stable_hash("fusion-fit", FIT_VERSION, weights, rows, [T_MIN, T_MAX], LOG_P_FLOOR, length=20)
    folder = Path(cache_dir) / FIT_STAGE / key
    cached = _load(folder, key)
    if cached is not None:
        if progress:
            print(f"fusion fit: reusing {folder}", flush=True)
        return cached

    logp: dict[str, list[np.ndarray]] = {f: [] for f in families}
    ys: dict[str, list[np.ndarray]] = {f: [] for f in families}
    for (f, vs), data in sorted(sets.items()):
        val = data.datamodule.val_set
        d = int(predictor.per_layer_dim(f))
        layers = sorted(int(k[2]) for k in models if k[0] == f and k[1] == vs)
        for i in range(0, len(val), _CHUNK):
            pos = np.arange(i, min(i + _CHUNK, len(val)))
            x = val.features(pos)  # X_Lmax of the rows; model L reads its first L·d columns
            y = val.labels[pos]
            for lay in layers:
                if lay * d > x.shape[1]:
                    raise ConfigError(f"{library.root}/{f}/{vs}/L{lay}: wider than its training rows' X_Lmax")
                logp[f].append(log_probs(predictor.predict(f, vs, lay, x[:, :lay * d])))
                ys[f].append(y)
    temperature, conf, per_family = {}, {}, {}
    for f in families:
        lp, y = np.concatenate(logp[f]), np.concatenate(ys[f])
        t = fit_temperature(lp, y)
        top = np.exp(lp.max(axis=1)).astype(np.float32)
        temperature[f] = t["temperature"]
        conf[f] = top
        per_family[f] = dict(t, accuracy=float(np.mean(lp.argmax(axis=1) == y)),
                             models=sum(1 for k in models if k[0] == f))
    info = {"source": "validation rows of the library's training views (no evaluated object)",
            "views_root": str(views_root), "library": str(library.root), "families": per_family,
            "sets": [{"family": f, "view_set": vs, "cache_key": ck, "rows": n} for f, vs, ck, _, _, n in rows],
            "key": key}
    fit = FusionFit(temperature, conf, info)
    _save(folder, key, fit)
    if progress:
        fitted = ", ".join(f"{f} T={temperature[f]:.4g} ({per_family[f]['n']} predictions)" for f in families)
        print(f"fusion fit: {fitted} -> {folder}", flush=True)
    return FusionFit(fit.temperature, fit.confidences, dict(info, cache=str(folder), reused=False))
