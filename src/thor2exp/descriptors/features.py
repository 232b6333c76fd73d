"""X_L: the one function that assembles a model's input from persistence images (and colour embeddings).

Every caller uses :func:`layer_features`: the per-object vectors (:func:`~thor2exp.descriptors.tops_vector`,
:func:`~thor2exp.descriptors.tops2_vector`, ``Descriptors.tops`` / ``.tops2``, ``ObjectDescriptor.tops`` /
``.tops2``), the training library and the evaluation batches (``thor2exp.data.datamodules``), the models.

Vocabulary (docs/ARCHITECTURE.md): ``features`` = ``"tops"`` (M1) | ``"tops2"`` (M2); ``layers`` = L, the
1-based number of layers of X_L a model uses (THOR 1..7); ``n_layers`` = an object's true slice count (may be
smaller or larger than L).
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError

__all__ = ["FEATURES", "feature_dim", "layer_features"]

#: ``tops`` = M1 inputs (1024·L values), ``tops2`` = M2 inputs (L·(1024 + n_c·n_s) values, interleaved).
FEATURES = ("tops", "tops2")


def _check(features: str, layers: int) -> None:
    if features not in FEATURES:
        raise ConfigError(f"features={features!r}: choose one of {list(FEATURES)}")
    if isinstance(layers, bool) or not isinstance(layers, (int, np.integer)) or layers < 1:
        raise ConfigError(f"layers={layers!r}: must be a positive integer (THOR 1..7)")


def feature_dim(features: str, layers: int, n_c: int = 0, n_s: int = 0, image_size: int = 1024) -> int:
    """Length of X_L: TOPS 1024·L; TOPS2 L·(1024 + n_c·n_s) (A13)."""
    _check(features, layers)
    return layers * image_size if features == "tops" else layers * (image_size + n_c * n_s)


def layer_features(images: np.ndarray, layers: int, embeddings: np.ndarray | None = None, features: str = "tops",
                   dtype: np.dtype | type | None = np.float32) -> np.ndarray:
    """X_L of a batch of objects (spec §4.5, A13, A14): the first L layers, flattened, padded, ``nan_to_num``.

    Parameters
    ----------
    images:
        (n, K, nb, np) persistence images of n objects, K stored layers each (the cache stores K = max_layers,
        padded with ONES beyond each object's ``n_layers``). A single object's (K, nb, np) is accepted too and
        gives a 1-D result.
    layers:
        L ≥ 1 (1-based). Layers beyond the stored K are padded (PI ones, E zeros); layers beyond L are dropped.
    embeddings:
        (n, K_e, n_c, n_s) colour embeddings (or (K_e, n_c, n_s) for one object), padded with ZEROS; required
        for ``features="tops2"``, ignored for ``"tops"``.
    features:
        ``"tops"`` -> (n, nb·np·L) = [vec(PI_0), …, vec(PI_{L−1})];
        ``"tops2"`` -> (n, L·(nb·np + n_c·n_s)) = [vec(PI_0), vec(E_0), vec(PI_1), vec(E_1), …] (E region-major,
        row-major over (n_c, n_s)).
    dtype:
        Result dtype (float32, the models' input, by default; float64 for the per-object reference vectors).
        ``None`` = the result type of the inputs.

    Returns
    -------
    (n, D) (or (D,) for one object) array of ``dtype``, D = :func:`feature_dim`.
    """
    _check(features, layers)
    images = np.asarray(images)
    single = images.ndim == 3
    if single:
        images = images[None]
    if images.ndim != 4:
        raise ConfigError(f"images must be (n, K, nb, np) or (K, nb, np), got shape {images.shape}")
    emb = None
    if features == "tops2":
        if embeddings is None:
            raise ConfigError("features='tops2' needs colour embeddings: prepare the cache with a colour network")
        emb = np.asarray(embeddings)
        if single:
            emb = emb[None]
        if emb.ndim != 4 or emb.shape[0] != images.shape[0]:
            raise ConfigError(f"embeddings must be (n, K, n_c, n_s) with n={images.shape[0]}, got {emb.shape}")
    if dtype is None:
        dtype = np.result_type(images, emb) if emb is not None else images.dtype
    n, big_k = images.shape[:2]
    L = int(layers)
    k = min(L, big_k)
    pi = np.ones((n, L, images.shape[2] * images.shape[3]), dtype=dtype)
    pi[:, :k] = images[:, :k].reshape(n, k, -1)
    if emb is None:
        out = pi.reshape(n, -1)
    else:
        ke = min(L, emb.shape[1])
        e = np.zeros((n, L, emb.shape[2] * emb.shape[3]), dtype=dtype)
        e[:, :ke] = emb[:, :ke].reshape(n, ke, -1)
        out = np.concatenate([pi, e], axis=2).reshape(n, -1)
    out = np.nan_to_num(out, copy=False)
    return out[0] if single else out
