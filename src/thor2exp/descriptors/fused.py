"""TOPS and TOPS2 from one rounding / slicing / binning pass (the fast path of ``thor2exp.describe``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .diagrams import filter_pairs, ph0_diagrams, split_pairs, thor_pairs
from .images import persistence_images
from .params import DescriptorParams
from .slicing import check_points, column_index, slice_cloud
from .tops import tops_vector
from .tops2 import Palette, check_colors, color_embeddings, strips_for, tops2_vector


@dataclass(frozen=True)
class Descriptors:
    """Both descriptors of one aligned object.

    Attributes
    ----------
    images:
        (n_kept, 32, 32) float64 persistence images (birth-major), n_kept = min(n_layers, max_layers).
    embeddings:
        (n_kept, n_c, n_s_max) float64 colour embeddings E^i, or None when no palette was given.
    n_layers:
        The true number of slices of the object.
    """

    images: np.ndarray
    embeddings: np.ndarray | None
    n_layers: int

    def tops(self, n_layers: int = 7) -> np.ndarray:
        """TOPS_L vector (1024·L,), ones padding (spec §4.5)."""
        return tops_vector(self.images, n_layers)

    def tops2(self, n_layers: int = 7) -> np.ndarray:
        """TOPS2_L vector (L·(1024 + n_c·n_s_max),), interleaved, PI ones / E zeros padding (A13, A14)."""
        if self.embeddings is None:
            raise ValueError("no colour embeddings: call compute_descriptors with a palette to get TOPS2.")
        return tops2_vector(self.images, self.embeddings, n_layers)


def compute_descriptors(points: np.ndarray, colors: np.ndarray | None, palette: Palette | None,
                        params: DescriptorParams, test_time: bool) -> Descriptors:
    """TOPS images and (optionally) TOPS2 embeddings of a final aligned cloud, from one slicing pass.

    Parameters
    ----------
    points:
        (N, 3) float64 final aligned object points, scaled units (spec §4.1 step 5 / §6.3 step 14).
    colors:
        (N, 3) uint8 sRGB colours, or None (TOPS only).
    palette:
        A :class:`~thor2exp.descriptors.Palette` (e.g. ``thor2exp.color.ColorNetwork``), or None (TOPS only).
    params:
        :class:`DescriptorParams`.
    test_time:
        Apply THOR's test-time persistence filter (every slice is checked).

    Returns
    -------
    :class:`Descriptors` with images, embeddings (None without palette) and the true slice count.

    Raises
    ------
    ExtentOverflow
        An x beyond the last diagram column (THOR: longer than 0.75 scaled units after the tilt).
    EmptyDiagram
        ``test_time`` and a slice lost every pair to the persistence filter.
    TooFewPoints
        No points.
    """
    pts = check_points(points)
    want_tops2 = palette is not None
    if want_tops2:
        if colors is None:
            raise ValueError("a palette was given without colors; pass the (N, 3) uint8 colours of the points.")
        colors = check_colors(colors, pts.shape[0])
    s = slice_cloud(pts, params.slices)
    dp = params.diagrams
    columns = dp.columns()
    col = column_index(s.x, columns)
    n_layers = s.n_layers
    n_keep = n_layers if params.max_layers is None else min(n_layers, params.max_layers)

    if dp.construction == "thor":
        pl, birth, death = thor_pairs(s.layer, col, s.y, n_layers, columns)
        if test_time:
            pl, birth, death = filter_pairs(pl, birth, death, n_layers, dp)
        if n_keep < n_layers:
            k = np.searchsorted(pl, n_keep)  # pairs are sorted by slice
            pl, birth, death = pl[:k], birth[:k], death[:k]
        diagrams = split_pairs(pl, birth, death, n_keep)
    else:
        diagrams = ph0_diagrams(s, dp, test_time, n_keep)
    images = persistence_images(diagrams, params.image)

    embeddings = None
    if want_tops2:
        strip = strips_for(s.x, col, params)
        embeddings = color_embeddings(s.layer, strip, colors, palette, n_keep, params.n_strips(), params.tops2)
    return Descriptors(images=images, embeddings=embeddings, n_layers=n_layers)
