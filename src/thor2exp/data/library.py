"""Training-library assembly: the M1 (TOPS) / M2 (TOPS2) inputs per view set and layer count, the labels, and
the train / validation split (spec §5.1-§5.2; THOR2 §III-C; A13/A14 for TOPS2).

Everything here is a pure function of arrays loaded from the descriptor cache:

* :func:`library_rows`: the cache rows of one view set, in the reference sample order
  (class order × b × a × flip, with the view-set iteration order of :mod:`thor2exp.data.viewsets`), and the
  samples that have no row (views whose descriptor was skipped) with their count;
* :func:`~thor2exp.descriptors.layer_features` (re-exported here): X_L = the first L layers (spec §4.5 / A13 /
  A14), batched, ``nan_to_num``: the one X_L assembly, in ``thor2exp.descriptors.features``;
* :func:`split_library`: the reference random stratified 80/20 split (``train_test_split(test_size=0.2,
  stratify=labels, random_state=seed)`` over the sample order) or a view-grouped stratified split that keeps
  neighbouring views and all flips of a view on one side (spec §4.1 step 8, §5.2, §9.2: aug 2 ≈ aug 0,
  aug 3 ≈ aug 1 and 5° neighbours leak across a random split).

The split seed is separate from the training seed: the reference draws the split with the training seed
(2019-2023), which you reproduce by passing the same number to both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..descriptors.features import FEATURES, feature_dim, layer_features  # the one X_L assembly (re-exported)
from ..errors import ConfigError

__all__ = [
    "SPLIT_MODES",
    "DESCRIPTOR_KINDS",
    "FEATURES",
    "SplitParams",
    "LibraryRows",
    "library_rows",
    "layer_features",
    "feature_dim",
    "split_library",
    "stratified_split",
    "view_grouped_split",
    "label_counts",
]

SPLIT_MODES = ("random", "view_grouped")
#: Deprecated name of :data:`thor2exp.descriptors.FEATURES` (``tops`` = M1, ``tops2`` = M2).
DESCRIPTOR_KINDS = FEATURES


@dataclass(frozen=True)
class SplitParams:
    """Train / validation split of one view-set library (spec §5.2).

    Attributes
    ----------
    mode:
        ``"random"`` = the reference: sklearn ``train_test_split(test_size=val_fraction, stratify=labels,
        random_state=seed)`` over the reference sample order. ``"view_grouped"`` = whole groups of views go to
        validation: a group is (object, polar block, azimuth block) of ``group_polar_deg`` × ``group_azimuth_deg``
        degrees, so all four flips of a view and its nearest neighbours share a side; per class,
        ``round(val_fraction · n_groups)`` groups (at least one when the class has two or more) are drawn with
        ``numpy.random.default_rng(seed)``.
    val_fraction:
        Validation share, in (0, 1) (THOR 0.2).
    seed:
        Split seed, independent of the training seed (THOR used one number for both; shell default 2022).
    group_azimuth_deg, group_polar_deg:
        View-group block sizes for ``"view_grouped"`` (degrees, > 0).
    """

    mode: str = "random"
    val_fraction: float = 0.2
    seed: int = 2022
    group_azimuth_deg: int = 30
    group_polar_deg: int = 30

    def __post_init__(self) -> None:
        if self.mode not in SPLIT_MODES:
            raise ConfigError(f"split.mode={self.mode!r}: choose one of {list(SPLIT_MODES)}")
        if not (isinstance(self.val_fraction, (int, float)) and 0.0 < float(self.val_fraction) < 1.0):
            raise ConfigError(f"split.val_fraction={self.val_fraction!r}: must lie strictly between 0 and 1 (THOR 0.2)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"split.seed={self.seed!r}: must be a non-negative integer (THOR 2019-2023)")
        for k in ("group_azimuth_deg", "group_polar_deg"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ConfigError(f"split.{k}={v!r}: must be a positive whole number of degrees")


@dataclass(frozen=True)
class LibraryRows:
    """One view set's samples, resolved against the cache.

    Attributes
    ----------
    rows: (n,) int64 cache rows in the reference sample order.
    labels: (n,) int64 class ids of those rows.
    n_expected: number of (object, a, b, flip) samples of the set.
    missing: the samples without a row (their view was skipped while describing), as
        (class_id, azimuth, polar, flip) tuples, in sample order.
    """

    rows: np.ndarray
    labels: np.ndarray
    n_expected: int
    missing: tuple[tuple[int, int, int, int], ...]

    def __len__(self) -> int:
        return int(self.rows.shape[0])


def _row_key(class_id: np.ndarray, azimuth: np.ndarray, polar: np.ndarray, flip: np.ndarray) -> np.ndarray:
    # azimuth < 360, polar <= 180, flip < 4, class id < 2**20: one int64 per sample
    return ((class_id.astype(np.int64) * 512 + azimuth.astype(np.int64)) * 256 + polar.astype(np.int64)) * 8 \
        + flip.astype(np.int64)


def library_rows(samples: Sequence[tuple[int, int, int, int]], class_id: np.ndarray, azimuth: np.ndarray,
                 polar: np.ndarray, flip: np.ndarray) -> LibraryRows:
    """Map samples (class_id, azimuth°, polar°, flip) in the wanted order to cache rows.

    ``class_id``, ``azimuth``, ``polar``, ``flip``: (N,) integer metadata arrays of the cache entry (one row per
    descriptor). A sample with no row (a skipped view) is reported in :attr:`LibraryRows.missing`; a
    duplicated row raises :class:`ConfigError` (the cache would be inconsistent).
    """
    keys = _row_key(np.asarray(class_id), np.asarray(azimuth), np.asarray(polar), np.asarray(flip))
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    if sk.size > 1 and np.any(sk[1:] == sk[:-1]):
        raise ConfigError("descriptor cache holds duplicate (object, azimuth, polar, flip) rows; rebuild it")
    s = np.asarray(samples, dtype=np.int64).reshape(-1, 4)
    want = _row_key(s[:, 0], s[:, 1], s[:, 2], s[:, 3])
    pos = np.searchsorted(sk, want)
    pos_c = np.minimum(pos, max(sk.size - 1, 0))
    found = (pos < sk.size) & (sk[pos_c] == want) if sk.size else np.zeros(len(want), bool)
    rows = order[pos_c[found]].astype(np.int64)
    missing = tuple(tuple(int(v) for v in r) for r in s[~found])
    return LibraryRows(rows=rows, labels=s[found, 0].astype(np.int64), n_expected=int(len(s)), missing=missing)


def stratified_split(labels: np.ndarray, val_fraction: float = 0.2, seed: int = 2022) -> tuple[np.ndarray, np.ndarray]:
    """The reference split: positions (into ``labels``) of the train and validation samples.

    Exactly ``sklearn.model_selection.train_test_split(arange(n), test_size=val_fraction, stratify=labels,
    random_state=seed)``: the partition depends only on the labels in sample order, n and the seed, so it is
    the one the reference drew over its feature matrix. Orders are sklearn's (the reference X_train order).
    """
    from sklearn.model_selection import train_test_split

    labels = np.asarray(labels)
    counts = np.bincount(labels) if labels.size else np.array([])
    present = counts[counts > 0]
    if present.size and present.min() < 2:
        raise ConfigError("split: every class needs at least 2 samples for a stratified split; use more views")
    idx = np.arange(labels.shape[0])
    tr, va = train_test_split(idx, test_size=float(val_fraction), stratify=labels, random_state=int(seed))
    return np.asarray(tr, dtype=np.int64), np.asarray(va, dtype=np.int64)


def view_grouped_split(labels: np.ndarray, azimuth: np.ndarray, polar: np.ndarray, val_fraction: float = 0.2,
                       seed: int = 2022, group_azimuth_deg: int = 30,
                       group_polar_deg: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Stratified split by view groups: positions of train and validation samples, each ascending.

    A group is (class, polar // group_polar_deg, azimuth // group_azimuth_deg); every flip of a view and its
    neighbours within a block share a side. Per class (ascending id), ``round(val_fraction · n_groups)`` groups
    (at least 1 when there are ≥ 2 groups, at most n_groups − 1) go to validation, drawn by one
    ``numpy.random.default_rng(seed)`` in class order. Block edges still touch neighbouring blocks (leakage
    through the block boundary is reduced, not removed).
    """
    labels = np.asarray(labels, dtype=np.int64)
    az = np.asarray(azimuth, dtype=np.int64) // int(group_azimuth_deg)
    po = np.asarray(polar, dtype=np.int64) // int(group_polar_deg)
    gid = (labels * 1024 + po) * 1024 + az
    rng = np.random.default_rng(int(seed))
    val_mask = np.zeros(labels.shape[0], dtype=bool)
    for c in np.unique(labels):
        groups = np.unique(gid[labels == c])
        if groups.size < 2:
            raise ConfigError(f"split: class {int(c)} has {groups.size} view group(s); the view-grouped split needs "
                              f"at least 2 (use smaller group_azimuth_deg / group_polar_deg or more views)")
        k = int(np.clip(round(float(val_fraction) * groups.size), 1, groups.size - 1))
        chosen = rng.choice(groups, size=k, replace=False)
        val_mask |= np.isin(gid, chosen)
    return np.flatnonzero(~val_mask).astype(np.int64), np.flatnonzero(val_mask).astype(np.int64)


def split_library(labels: np.ndarray, azimuth: np.ndarray, polar: np.ndarray,
                  params: SplitParams) -> tuple[np.ndarray, np.ndarray]:
    """Dispatch to :func:`stratified_split` or :func:`view_grouped_split` (positions into the sample order)."""
    if params.mode == "random":
        return stratified_split(labels, params.val_fraction, params.seed)
    return view_grouped_split(labels, azimuth, polar, params.val_fraction, params.seed, params.group_azimuth_deg,
                              params.group_polar_deg)


def label_counts(labels: np.ndarray, n_classes: int) -> Mapping[int, int]:
    """{class id: count} for every class id in ``range(n_classes)``."""
    c = np.bincount(np.asarray(labels, dtype=np.int64), minlength=n_classes)
    return {i: int(c[i]) for i in range(n_classes)}
