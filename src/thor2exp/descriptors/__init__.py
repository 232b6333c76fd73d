"""TOPS and TOPS2 descriptors of final aligned object clouds (THOR2 §II-B; reference spec §4, §8.3).

Input everywhere: the final aligned object points ``(N, 3) float64`` in scaled units (after the final
translation T, so min z = 0 and, up to THOR's compat bug, min x = min y = 0) and their sRGB colours
``(N, 3) uint8``. Everything is a pure function of its arguments and frozen parameters.

Pipeline (each step is also callable on its own)::

    slices   = slice_cloud(points, SliceParams())                       # §4.2 rounding + layers
    diagrams = slice_diagrams(slices, DiagramParams(), test_time=True)  # §4.3 one (k, 2) array per slice
    images   = persistence_images(diagrams, ImageGrid())                # §4.4 (L, 32, 32), birth-major
    vec      = tops_vector(images, 7)                                   # §4.5 (7168,), ones padding

    emb      = tops2_embeddings(points, colors, palette, DescriptorParams())  # (L, n_c, 31)
    vec2     = tops2_vector(images, emb, 7)                             # A13/A14 interleaved
    X        = layer_features(batch_images, 3, batch_emb, "tops2")      # X_L of n objects: (n, 3 * (1024 + n_c * 31))

    # one slicing pass for both (the fast path used by thor2exp.describe):
    d = compute_descriptors(points, colors, palette, DescriptorParams(), test_time=True)
    d.images, d.embeddings, d.n_layers, d.tops(7), d.tops2(7)

``palette`` is anything with ``phi(rgb)``, ``set_ids(rgb)``, ``set_phi`` and ``delta`` (see
:class:`Palette`), e.g. ``thor2exp.color.ColorNetwork``. Degenerate objects raise ``ExtentOverflow`` (an x
beyond the column grid), ``EmptyDiagram`` (test-time filter removed a whole slice) or ``TooFewPoints`` (no
points); callers count them with ``SkipCounter``.
"""

from .params import (
    DescriptorParams,
    DiagramParams,
    ImageGrid,
    SliceParams,
    Tops2Params,
    strip_grid,
)
from .slicing import Slices, column_index, slice_cloud
from .diagrams import slice_diagrams
from .images import persistence_images
from .tops import TopsResult, tops_vector
from .tops2 import (Palette, color_embeddings, color_matrices, embeddings_from_matrices, tops2_embeddings,
                    tops2_vector)
from .fused import Descriptors, compute_descriptors, tops_images
from .features import FEATURES, feature_dim, layer_features

__all__ = [
    "FEATURES",
    "feature_dim",
    "layer_features",
    "DescriptorParams",
    "Descriptors",
    "DiagramParams",
    "ImageGrid",
    "Palette",
    "SliceParams",
    "Slices",
    "Tops2Params",
    "TopsResult",
    "color_embeddings",
    "color_matrices",
    "column_index",
    "compute_descriptors",
    "embeddings_from_matrices",
    "persistence_images",
    "slice_cloud",
    "slice_diagrams",
    "strip_grid",
    "tops2_embeddings",
    "tops2_vector",
    "tops_images",
    "tops_vector",
]
