"""The one adapter between the model library and the descriptor DataModules.

:func:`library_data` is the only function of ``thor2exp.models`` that touches
:class:`thor2exp.data.datamodules.SyntheticLibraryDataModule`; re-point it when that API changes.
It returns a :class:`LibraryData`: the DataModule set up for X_Lmax (every model l of the (family, view set)
reads the first l·per_layer_dim columns of the same batches), with the facts a model folder records.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np

from ..errors import CacheError, ConfigError

__all__ = ["FAMILIES", "LibraryData", "library_data", "check_training_classes", "count_nonfinite",
           "with_nonfinite_count", "view_library_extents"]

#: family -> descriptor kind: M1 = TOPS, M2 = TOPS2 (THOR2).
FAMILIES = {"m1": "tops", "m2": "tops2"}


@dataclass(frozen=True)
class LibraryData:
    """One (family, view set) training library, ready to train every l = 1..max_layers.

    Attributes
    ----------
    datamodule: the set-up DataModule (batches (x (B, max_layers·per_layer_dim), y (B,))).
    per_layer_dim: 1024 (M1) or 1024 + n_c·n_s (M2). max_layers: L_max = the largest layer count of any view
        of the library (the reference's ``overallMaxLayers``, over all views, not just this set).
    descriptor_key: the descriptor cache entry's key; colornet_key: the colour network's key (None: no network).
    nonfinite: NaN / ±inf values in this set's X_Lmax, replaced by ``nan_to_num`` (NaN -> 0, ±inf -> ±max
        float32) as the reference does (spec §4.5, §5.2).
    """

    family: str
    view_set: str
    kind: str
    class_names: tuple[str, ...]
    per_layer_dim: int
    max_layers: int
    descriptor_key: str
    colornet_key: str | None
    cache_path: str
    nonfinite: int | None
    summary: Mapping[str, Any] = field(default_factory=dict)
    datamodule: Any = None

    @property
    def n_classes(self) -> int:
        return len(self.class_names)


def check_training_classes(labels: np.ndarray, class_names, view_set: str, where: str) -> None:
    """Every class must have training samples (a model cannot learn a class it never sees)."""
    counts = np.bincount(np.asarray(labels, dtype=np.int64), minlength=len(class_names))
    empty = [class_names[i] for i in np.flatnonzero(counts == 0)]
    if empty:
        raise ConfigError(f"view set {view_set!r} of {where}: no training samples for class(es) {empty}; render and "
                          f"describe their views (their views were all skipped or missing), or drop the objects "
                          f"from the library")


def count_nonfinite(images, embeddings, rows: np.ndarray, layers: int, chunk: int = 2048) -> int:
    """NaN / inf values among the first ``layers`` layers of ``rows`` (the values ``nan_to_num`` replaces)."""
    n = 0
    for i in range(0, len(rows), chunk):
        r = rows[i:i + chunk]
        n += int(np.count_nonzero(~np.isfinite(images.take(r)[:, :layers])))
        if embeddings is not None:
            n += int(np.count_nonzero(~np.isfinite(embeddings.take(r)[:, :layers])))
    return n


def library_data(family: str, view_set: str, root: str, cache_dir: str, *, descriptor: Mapping[str, Any] | None = None,
                 colornet: Mapping[str, Any] | None = None, split: Mapping[str, Any] | None = None,
                 batch_size: int = 32, seed: int = 0, num_workers: int = 0, prepare: bool = True,
                 prepare_workers: int = 1, progress: bool = False, count: bool = True) -> LibraryData:
    """Prepare (``prepare=True``) or only load the descriptor cache and set up X_Lmax of (family, view set).

    ``count=False`` leaves :attr:`LibraryData.nonfinite` None (it reads every descriptor once; see
    :func:`with_nonfinite_count`). Raises :class:`ConfigError` for an unknown family, a class without training samples, or a missing /
    corrupt cache when ``prepare=False`` (naming the entry and the command that builds it).
    """
    from .. import cache as cache_mod
    from ..data.datamodules import SyntheticLibraryDataModule

    if family not in FAMILIES:
        raise ConfigError(f"family={family!r}: choose one of {list(FAMILIES)} (m1 = TOPS, m2 = TOPS2)")
    kind = FAMILIES[family]
    common = dict(view_set=view_set, features=kind, descriptor=descriptor, colornet=colornet, split=split,
                  batch_size=batch_size, shuffle_seed=int(seed), num_workers=num_workers,
                  prepare_workers=prepare_workers, progress=progress)
    probe = SyntheticLibraryDataModule(str(root), str(cache_dir), layers=1, **common)
    entry_id = cache_mod.resolve_entry(probe.stage(), cache_dir)
    if prepare:
        probe.prepare_data()
    try:
        entry = cache_mod.load(probe.stage(), cache_dir)
    except CacheError as e:
        raise ConfigError(f"descriptor cache {entry_id.path} (key {entry_id.key}) cannot be used: {e}. Build it with "
                          f"`thor2-prepare dataset=synthetic dataset.root={root} cache_dir={cache_dir}` or run "
                          f"thor2-train with prepare=true") from e
    n_layers = entry.small("n_layers")
    stored = int(entry.array("images").shape[1])
    max_layers = int(min(max(int(n_layers.max()) if len(n_layers) else 1, 1), stored))
    dm = SyntheticLibraryDataModule(str(root), str(cache_dir), layers=max_layers, **common)
    dm.setup("fit")
    check_training_classes(dm.train_set.labels, dm.class_names, view_set, str(entry.path))
    colornet_key = None
    if dm.colornet is not None:
        from ..color.network import params_key

        colornet_key = params_key(dm.colornet)
    emb = dm.train_set.embeddings if kind == "tops2" else None
    nonfinite = count_nonfinite(dm.train_set.images, emb, dm.rows.rows, max_layers) if count else None
    return LibraryData(family=family, view_set=view_set, kind=kind, class_names=tuple(dm.class_names),
                       per_layer_dim=int(dm.input_dim // max_layers), max_layers=max_layers,
                       descriptor_key=str(entry.key), colornet_key=colornet_key, cache_path=str(entry.path),
                       nonfinite=nonfinite, summary=dm.summary(), datamodule=dm)


def with_nonfinite_count(data: LibraryData) -> LibraryData:
    """``data`` with :attr:`LibraryData.nonfinite` counted (once; a no-op when it is already known)."""
    if data.nonfinite is not None:
        return data
    dm = data.datamodule
    emb = dm.train_set.embeddings if data.kind == "tops2" else None
    return replace(data, nonfinite=count_nonfinite(dm.train_set.images, emb, dm.rows.rows, data.max_layers))


def view_library_extents(root: str) -> dict[str, tuple[float, float, float]]:
    """Class name -> the extent (x, y, z, metres) of its mesh in the rendered pose, as the view library at ``root``
    records it (``library.json``'s ``extent_m``; empty for a library rendered before it was recorded)."""
    from ..data.synthetic import SyntheticLibrary

    return SyntheticLibrary(root, require_complete=False).extents
