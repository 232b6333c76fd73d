"""TOPS2 colour embeddings (THOR2 §II-B; spec §8.2 A10-A14, §8.3).

For slice i (the same slices as TOPS, A20) and strip j (σ2-wide x strips, ceiling-binned like the diagram
columns on the same rounded x, A10), the colour vector Φ^j ∈ R^{n_c} sums, over the strip's points, the
point's φ row (unit mass spread over the colour regions containing its colour; a zero row for a colour in no
region). The colour matrix C^i (n_s_max × n_c) holds Φ^j in row j (absolute placement, A11; zero rows for empty
strips), and the embedding is E^i = (C^i Δ)ᵀ (n_c × n_s_max), or E^i = C^iᵀ with ``tops2.delta="identity"``
(the ``tops2_no_delta`` ablation). Φ normalisation options: A12.

Speed: the palette maps each colour to a *set id* (the set of regions containing it), and ``set_phi`` holds one
φ row per set. C is then a (cell × present set) count matrix — one ``np.bincount`` — times the present sets'
φ rows, instead of a per-point (N × n_c) φ array; C Δ is associated as counts · (φ_sets Δ) when fewer
colour sets than cells are present (row normalisation and placement commute with the right product).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from .params import DescriptorParams, Tops2Params, strip_grid
from .slicing import ceil_index, check_points, column_index, slice_cloud

# Above this many (cell × present set) counts, C is accumulated from φ rows with np.add.at instead.
_MAX_COUNT_CELLS = 1 << 22


@runtime_checkable
class Palette(Protocol):
    """What TOPS2 needs from a colour network (``thor2exp.color.ColorNetwork`` satisfies it).

    * ``delta``: (n_c, n_c) float64 similarity matrix Δ.
    * ``set_phi``: (n_sets, n_c) float64, the φ row of each colour set (rows sum to 1, or 0 for "no region").
    * ``set_ids(rgb)``: (N,) integer set id of each colour of an (N, 3) uint8 array.
    * ``phi(rgb)``: (N, n_c) float64 φ rows (= ``set_phi[set_ids(rgb)]``); not used by the fast path, the tests
      check the fast path against a per-point sum of these rows.
    """

    @property
    def delta(self) -> np.ndarray: ...

    @property
    def set_phi(self) -> np.ndarray: ...

    def set_ids(self, rgb: np.ndarray) -> np.ndarray: ...

    def phi(self, rgb: np.ndarray) -> np.ndarray: ...


def check_colors(colors: np.ndarray, n_points: int) -> np.ndarray:
    """Validate (N, 3) uint8 sRGB colours matching the points."""
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape != (n_points, 3):
        raise ValueError(f"colors must have shape ({n_points}, 3) to match the points, got {c.shape}.")
    if c.dtype != np.uint8:
        raise ValueError(f"colors must be uint8 sRGB, got {c.dtype}; round voxel-averaged colours first "
                         "(np.clip(np.rint(c), 0, 255).astype(np.uint8)).")
    return c


def strip_index(x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Strip index of each rounded x: ceiling-binned onto the strip grid (A10), clamped into the last strip.

    The clamp matters only when σ2 does not divide the column range (σ2 = 0.1: x in (0.7, 0.75] → strip 7);
    x beyond the diagram columns has already raised ExtentOverflow.
    """
    return np.minimum(ceil_index(x, grid), grid.shape[0] - 1)


def palette_arrays(palette: Palette) -> tuple[np.ndarray, np.ndarray]:
    """(Δ (n_c, n_c), set_phi (n_sets, n_c)) as float64, with their shapes checked (ValueError otherwise)."""
    delta = np.asarray(palette.delta, dtype=np.float64)
    if delta.ndim != 2 or delta.shape[0] != delta.shape[1]:
        raise ValueError(f"palette.delta must be square (n_c, n_c), got {delta.shape}.")
    set_phi = np.asarray(palette.set_phi, dtype=np.float64)
    if set_phi.ndim != 2 or set_phi.shape[1] != delta.shape[0]:
        raise ValueError(f"palette.set_phi must be (n_sets, n_c={delta.shape[0]}), got {set_phi.shape}.")
    return delta, set_phi


def _strip_rows(layer: np.ndarray, strip: np.ndarray, colors: np.ndarray, palette: Palette, n_layers: int,
                n_strips: int, right: np.ndarray | None, params: Tops2Params, cell: np.ndarray | None = None,
                set_phi: np.ndarray | None = None, all_kept: bool = False) -> np.ndarray:
    """Σ over each (slice, strip) cell of the points' φ rows, times ``right`` when given, normalised and placed.

    Returns (n_layers, n_strips, k) float64 with k = n_c (``right`` None: the colour matrices C^i) or
    k = right.shape[1] (C^i · right). Row scaling (phi_norm) and row shifts (placement) commute with the right
    product, so C Δ is formed as counts · (φ_sets · Δ) when there are fewer present colour sets than cells.
    ``cell`` (optional) is ``layer * n_strips + strip`` when the caller has it already, ``set_phi`` the checked
    ``palette_arrays(palette)[1]``; ``all_kept`` tells that every layer is < n_layers (no filtering needed).
    """
    if set_phi is None:
        _, set_phi = palette_arrays(palette)
    n_sets = set_phi.shape[0]
    keep = None if all_kept else layer < n_layers
    if keep is not None and not keep.all():
        layer, colors = layer[keep], colors[keep]
        if cell is None:
            strip = strip[keep]
        else:
            cell = cell[keep]
    n_cells = n_layers * n_strips
    if cell is None:
        cell = layer * n_strips + strip
    ids = np.asarray(palette.set_ids(colors))
    if ids.shape != (cell.shape[0],) or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"palette.set_ids must return ({cell.shape[0]},) integers, got {ids.shape} {ids.dtype}.")
    ids = ids.astype(np.intp)  # as int64 before (huge uint64 ids become negative); one conversion for all uses
    if ids.size and (ids.min() < 0 or ids.max() >= n_sets):
        raise ValueError(f"palette.set_ids returned ids outside [0, {n_sets}).")
    present = np.flatnonzero(np.bincount(ids, minlength=n_sets))
    n_u = present.size
    if n_cells * n_u <= _MAX_COUNT_CELLS:
        remap = np.zeros(n_sets, dtype=np.int64)
        remap[present] = np.arange(n_u)
        key = remap.take(ids)
        key += cell * n_u
        counts = np.bincount(key, minlength=n_cells * n_u).reshape(n_cells, n_u)
        counts = counts.astype(np.float64)
        phi_u = set_phi[present]
        if right is None:
            m = counts @ phi_u
        elif n_u < n_cells:
            m = counts @ (phi_u @ right)
        else:
            m = (counts @ phi_u) @ right
    else:
        m = np.zeros((n_cells, set_phi.shape[1]))
        np.add.at(m, cell, set_phi[ids])
        if right is not None:
            m = m @ right
    m = m.reshape(n_layers, n_strips, m.shape[1])
    if params.phi_norm != "none":
        if params.phi_norm == "slice_fraction":
            n = np.bincount(layer, minlength=n_layers).astype(np.float64)[:, None, None]
        else:  # strip_fraction
            n = np.bincount(cell, minlength=n_cells).astype(np.float64).reshape(n_layers, n_strips, 1)
        m = np.divide(m, n, out=np.zeros_like(m), where=n > 0)
    if params.placement == "left":
        occupied = np.bincount(cell, minlength=n_cells).reshape(n_layers, n_strips) > 0
        first = np.argmax(occupied, axis=1)
        for i in np.flatnonzero(first):
            m[i] = np.roll(m[i], -int(first[i]), axis=0)  # rows before `first` are zero, so nothing wraps
    return m


def color_matrices(layer: np.ndarray, strip: np.ndarray, colors: np.ndarray, palette: Palette,
                   n_layers: int, n_strips: int, params: Tops2Params) -> np.ndarray:
    """Colour matrices C^i for slices 0 … n_layers − 1 (THOR2 eq. for φ, A11, A12).

    Parameters
    ----------
    layer, strip:
        (N,) int64 slice and strip index per point; points with layer ≥ n_layers are ignored.
    colors:
        (N, 3) uint8 sRGB.
    palette:
        A :class:`Palette`.
    n_layers, n_strips:
        Output size (slices kept, n_s_max).
    params:
        :class:`Tops2Params` (placement, phi_norm).

    Returns
    -------
    (n_layers, n_strips, n_c) float64; row j of C^i = Φ^j (point counts unless normalised).
    """
    return _strip_rows(layer, strip, colors, palette, n_layers, n_strips, None, params)


def _right(delta: np.ndarray, params: Tops2Params) -> np.ndarray | None:
    """The right factor of E^i = (C^i Δ)ᵀ: Δ, or None (no product: E^i = C^iᵀ) for ``delta="identity"``."""
    return None if params.delta == "identity" else delta


def color_embeddings(layer: np.ndarray, strip: np.ndarray, colors: np.ndarray, palette: Palette,
                     n_layers: int, n_strips: int, params: Tops2Params) -> np.ndarray:
    """E^i = (C^i Δ)ᵀ for slices 0 … n_layers − 1: (n_layers, n_c, n_strips) float64 (THOR2 eq. for E).

    Same arguments as :func:`color_matrices`; equal to ``embeddings_from_matrices(color_matrices(...), Δ)`` up
    to rounding (the product is associated in the cheaper order). With ``params.delta="identity"``: exactly
    the transposed colour matrices C^iᵀ.
    """
    delta, set_phi = palette_arrays(palette)
    m = _strip_rows(layer, strip, colors, palette, n_layers, n_strips, _right(delta, params), params,
                    set_phi=set_phi)
    return np.ascontiguousarray(np.swapaxes(m, 1, 2))


def color_embeddings_cells(layer: np.ndarray, cell: np.ndarray, colors: np.ndarray, palette: Palette,
                           n_layers: int, n_strips: int, params: Tops2Params, all_kept: bool = False) -> np.ndarray:
    """:func:`color_embeddings` given ``cell = layer * n_strips + strip`` instead of the strips (same result);
    ``all_kept``: every layer is known to be < n_layers."""
    delta, set_phi = palette_arrays(palette)
    m = _strip_rows(layer, None, colors, palette, n_layers, n_strips, _right(delta, params), params, cell=cell,
                    set_phi=set_phi, all_kept=all_kept)
    return np.ascontiguousarray(np.swapaxes(m, 1, 2))


def embeddings_from_matrices(c: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """E^i = (C^i Δ)ᵀ for a stack (n_layers, n_s, n_c) → (n_layers, n_c, n_s) float64 (THOR2 eq. for E)."""
    return np.ascontiguousarray(np.swapaxes(c @ delta, 1, 2))


def tops2_embeddings(points: np.ndarray, colors: np.ndarray, palette: Palette,
                     params: DescriptorParams) -> np.ndarray:
    """TOPS2 colour embeddings of an aligned coloured cloud (THOR2 §II-B; spec §8.3 steps 2-3).

    Parameters
    ----------
    points:
        (N, 3) float64 final aligned points, scaled units.
    colors:
        (N, 3) uint8 sRGB colours of the points.
    palette:
        A :class:`Palette` (n_c colour regions, similarity Δ).
    params:
        :class:`DescriptorParams` (slicing, column grid for the extent check and strip rule, tops2 options,
        max_layers).

    Returns
    -------
    (n_kept, n_c, n_s_max) float64, n_kept = min(n_layers, max_layers). Use
    :func:`~thor2exp.descriptors.compute_descriptors` to get the true slice count and the PIs from one pass.

    Raises
    ------
    ExtentOverflow, TooFewPoints
        As for TOPS.
    """
    pts = check_points(points)
    cols = check_colors(colors, pts.shape[0])
    s = slice_cloud(pts, params.slices)
    col = column_index(s.x, params.diagrams.columns())
    n_keep = s.n_layers if params.max_layers is None else min(s.n_layers, params.max_layers)
    strip = strips_for(s.x, col, params)
    return color_embeddings(s.layer, strip, cols, palette, n_keep, params.n_strips(), params.tops2)


def strips_for(x: np.ndarray, col: np.ndarray, params: DescriptorParams) -> np.ndarray:
    """Strip index per point; reuses the diagram column index when σ2 equals the column width."""
    if params.tops2.strip_width == params.diagrams.column_width:
        return col
    return strip_index(x, strip_grid(params.diagrams, params.tops2))


def tops2_vector(images: np.ndarray, embeddings: np.ndarray, layers: int) -> np.ndarray:
    """TOPS2_L = [vec(PI_0), vec(E_0), vec(PI_1), vec(E_1), …] (A13) with padding (A14) of one object, by
    :func:`thor2exp.descriptors.features.layer_features` (the one X_L assembly).

    Parameters
    ----------
    images:
        (n_img, nb, np) persistence images (TOPS).
    embeddings:
        (n_emb, n_c, n_s) colour embeddings.
    layers:
        L, 1-based: the number of layer blocks wanted (THOR test: 7).

    Returns
    -------
    (L · (nb·np + n_c·n_s),) float64. Block i holds vec(PI_i) (row-major, birth-major) then vec(E_i)
    (row-major over (n_c, n_s), region-major); a missing PI is all ONES (THOR's flag), a missing E all ZEROS
    (an absent slice has an all-zero C). Layers beyond L are dropped; ``nan_to_num`` is applied.
    """
    from .features import layer_features

    images = np.asarray(images, dtype=np.float64)
    embeddings = np.asarray(embeddings, dtype=np.float64)
    if images.ndim != 3 or embeddings.ndim != 3:
        raise ValueError(f"images must be (n, nb, np) and embeddings (n, n_c, n_s); got {images.shape}, "
                         f"{embeddings.shape}.")
    return layer_features(images, layers, embeddings, "tops2", dtype=np.float64)
