"""TOPS and TOPS2 from one rounding / slicing / binning pass (the fast path of ``thor2exp.describe``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .diagrams import filter_pairs, ph0_diagrams, split_pairs, thor_pairs, thor_pairs_keys
from .images import column_pair_images, persistence_images
from .params import DescriptorParams, strip_grid
from .slicing import check_points, column_index, lattice_column_index, round_keys, slice_cloud, z_layers
from .tops import TopsResult, tops_vector
from .tops2 import (Palette, check_colors, color_embeddings, color_embeddings_cells, strip_index, strips_for,
                    tops2_vector)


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

    def tops(self, layers: int = 7) -> np.ndarray:
        """TOPS_L vector (1024·L,), ones padding (spec §4.5); L = ``layers`` (1-based)."""
        return tops_vector(self.images, layers)

    def tops2(self, layers: int = 7) -> np.ndarray:
        """TOPS2_L vector (L·(1024 + n_c·n_s_max),), interleaved, PI ones / E zeros padding (A13, A14)."""
        if self.embeddings is None:
            raise ValueError("no colour embeddings: call compute_descriptors with a palette to get TOPS2.")
        return tops2_vector(self.images, self.embeddings, layers)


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
    dp = params.diagrams
    if dp.construction == "thor" and params.image.backend == "table":
        return _thor_table(pts, colors if want_tops2 else None, palette, params, test_time)
    s = slice_cloud(pts, params.slices)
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


def tops_images(points: np.ndarray, params: DescriptorParams, test_time: bool) -> TopsResult:
    """Slices → diagrams → persistence images of an aligned cloud (spec §4.1 steps 6-7, §6.3 step 14).

    Parameters
    ----------
    points:
        (N, 3) float64 final aligned object points, scaled units.
    params:
        :class:`DescriptorParams` (``tops2`` is ignored).
    test_time:
        Apply the test-time persistence filter (pers ≤ 0.75) to every slice.

    Raises
    ------
    ExtentOverflow, EmptyDiagram, TooFewPoints
        ObjectSkip subclasses; callers count them.
    """
    d = compute_descriptors(points, None, None, params, test_time)
    return TopsResult(images=d.images, n_layers=d.n_layers)


def _thor_table(pts: np.ndarray, colors: np.ndarray | None, palette: Palette | None, params: DescriptorParams,
                test_time: bool) -> Descriptors:
    """The default path (THOR's column pairs, table-driven images), bit for bit the generic one above.

    x and y are kept as their rounding integers (``np.round(v, d)`` = ``rint(v·10^d) / 10^d``): the column of
    each x is looked up per distinct integer (:func:`lattice_column_index`), the per-column y extrema are taken
    over the integers and divided afterwards (:func:`thor_pairs_keys`), the rounded floats themselves are only
    formed where a non-default strip width needs them; the images are built from the pairs directly
    (:func:`column_pair_images`: no per-slice split and re-concatenation).
    """
    sp, dp = params.slices, params.diagrams
    f = 10.0 ** sp.xy_decimals
    kx = round_keys(pts[:, 0], sp.xy_decimals)
    layer, levels = z_layers(pts[:, 2], sp.z_decimals)
    n_layers = int(levels.shape[0])
    n_keep = n_layers if params.max_layers is None else min(n_layers, params.max_layers)
    columns = dp.columns()
    col = lattice_column_index(kx, f, columns)
    ky = round_keys(pts[:, 1], sp.xy_decimals)
    key = layer * columns.shape[0]  # the (slice, column) cell of each point
    key += col
    pl, pc, birth, death = thor_pairs_keys(key, ky, f, n_layers, columns)
    if test_time:
        keep = (death - birth) <= dp.max_persistence
        if not keep.all():
            filter_pairs(pl, birth, death, n_layers, dp)  # raises EmptyDiagram where a slice lost every pair
            pl, pc, birth, death = pl[keep], pc[keep], birth[keep], death[keep]
    if n_keep < n_layers:
        k = int(np.searchsorted(pl, n_keep))  # pairs are sorted by slice
        pl, pc, birth, death = pl[:k], pc[:k], birth[:k], death[:k]
    images = column_pair_images(pl, pc, birth, death, n_keep, columns, params.image)

    embeddings = None
    if palette is not None:
        if params.tops2.strip_width == dp.column_width:  # strip = column (the same grid): cell = key
            embeddings = color_embeddings_cells(layer, key, colors, palette, n_keep, columns.shape[0], params.tops2,
                                                all_kept=n_keep == n_layers)
        else:
            strip = strip_index(kx / f, strip_grid(dp, params.tops2))
            embeddings = color_embeddings(layer, strip, colors, palette, n_keep, params.n_strips(), params.tops2)
    return Descriptors(images=images, embeddings=embeddings, n_layers=n_layers)
