"""TOPS: the per-slice persistence images of an aligned cloud (:class:`TopsResult`, computed by
:func:`thor2exp.descriptors.fused.tops_images`) and the padded L-layer vector (spec §4.1-§4.5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TopsResult:
    """Persistence images of the first ``min(n_layers, max_layers)`` slices.

    Attributes
    ----------
    images:
        (n_kept, 32, 32) float64, birth-major.
    n_layers:
        The object's true number of slices (THOR's "#layers", used by the layer choice, spec §6.4 step 22).
    """

    images: np.ndarray
    n_layers: int


def tops_vector(images: np.ndarray, layers: int) -> np.ndarray:
    """TOPS_L = concat(vec(PI_0), …, vec(PI_{L−1})) (spec §4.5) of one object, by
    :func:`thor2exp.descriptors.features.layer_features` (the one X_L assembly).

    Parameters
    ----------
    images:
        (n, nb, np) persistence images.
    layers:
        L, 1-based (THOR test: 7 → 7168 values).

    Returns
    -------
    (L · nb · np,) float64: missing layers (n < L) are vectors of ONES, layers beyond L are dropped, and
    ``nan_to_num`` is applied, as in THOR's ``getFeatureNewPad`` / ``getLthPIs``.
    """
    from .features import layer_features

    images = np.asarray(images, dtype=np.float64)
    if images.ndim != 3:
        raise ValueError(f"images must have shape (n, nb, np), got {images.shape}.")
    return layer_features(images, layers, None, "tops", dtype=np.float64)
