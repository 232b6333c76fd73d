"""Persistence images with THOR's exact geometry (spec §4.4), table-driven.

Pixel (i, j) of a diagram's image is

    Σ_pairs  p · [Φ((b₁ − b)/σ) − Φ((b₀ − b)/σ)] · [Φ((p₁ − p)/σ) − Φ((p₀ − p)/σ)],

with p = death − birth, [b₀, b₁] × [p₀, p₁] the pixel, σ² = ``variance`` and Φ(x) = erfc(−x/√2)/2 (persim's
formula). The kernel is separable, so the image of a slice is ``Bᵀ diag(p) P`` where row k of B (P) is the
1-D CDF-difference vector of pair k's birth (persistence). Those vectors are computed once per *distinct*
value in the call: THOR births lie on the 0.025 column lattice (≤ 31 distinct values, the birth table) and
persistences are y-extents (a few dozen distinct values), so each object needs a few thousand erfc calls and
one small matrix product per slice, instead of one persim call per slice. Values are exact per value (no
lattice snapping), so off-lattice persistences such as 0.1 + 0.2 − 0.1 are handled as persim handles them.
The fused path (:func:`column_pair_images`) keeps the rows across calls: the birth rows per column grid, the
persistence rows per value (each row depends on its own value only, so it is the row the call would compute).

The array is indexed [birth_pixel, pers_pixel] and flattens row-major (birth-major) to THOR's 1024 values.
Births on pixel edges split their mass between two birth columns, exactly as in THOR.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Sequence

import numpy as np
from scipy.special import erfc

from ..errors import ConfigError
from .params import ImageGrid

_SQRT2 = np.sqrt(2.0)


def _as_diagrams(diagrams: Sequence[np.ndarray]) -> list[np.ndarray]:
    out = []
    for i, d in enumerate(diagrams):
        a = np.asarray(d, dtype=np.float64)
        if a.size == 0:
            a = a.reshape(0, 2)
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"diagram {i} must have shape (k, 2) (birth, death), got {a.shape}.")
        out.append(a)
    return out


def axis_factors(values: np.ndarray, edges: np.ndarray, sigma: float) -> np.ndarray:
    """1-D Gaussian CDF differences: (n_values, n_edges − 1) float64.

    ``out[k, i] = Φ((edges[i+1] − v_k)/σ) − Φ((edges[i] − v_k)/σ)``, Φ(x) = erfc(−x/√2)/2 (persim's
    expression, evaluated the same way so values agree to rounding).
    """
    cdf = erfc(-((edges[None, :] - values[:, None]) / sigma) / _SQRT2) / 2.0
    return cdf[:, 1:] - cdf[:, :-1]


def persistence_images(diagrams: Sequence[np.ndarray], grid: ImageGrid) -> np.ndarray:
    """Rasterise per-slice diagrams into persistence images (spec §4.4; THOR2 §II-B).

    Parameters
    ----------
    diagrams:
        L arrays of shape (k_i, 2) float64 (birth, death) in scaled units; an empty array gives a zero image.
    grid:
        :class:`ImageGrid`; ``grid.backend`` picks the implementation: ``"table"`` (exact, separable, default),
        ``"persim"`` (persim.PersistenceImager with the same settings, one call per diagram: the oracle) or
        ``"gudhi"`` (gudhi.representations.PersistenceImage, Gaussian *evaluated* at pixel centres and multiplied
        by the pixel area: approximate, see docs/DEVIATIONS.md).

    Returns
    -------
    (L, n_birth, n_pers) float64 images (THOR: (L, 32, 32)), indexed [birth_pixel, pers_pixel]; flatten each
    row-major for THOR's birth-major 1024-vector.
    """
    dgms = _as_diagrams(diagrams)
    if grid.backend == "persim":
        return _persim_images(dgms, grid)
    if grid.backend == "gudhi":
        return _gudhi_images(dgms, grid)
    return _table_images(dgms, grid)


@lru_cache(maxsize=64)
def _grid_geometry(grid: ImageGrid) -> tuple[tuple[int, int], np.ndarray, np.ndarray, float]:
    """(shape, birth edges, persistence edges, sigma) of a grid, computed once per grid (read-only arrays)."""
    eb, ep = grid.birth_edges(), grid.pers_edges()
    eb.setflags(write=False)
    ep.setflags(write=False)
    return grid.shape, eb, ep, math.sqrt(grid.variance)


def _birth_table(columns: np.ndarray, grid: ImageGrid) -> np.ndarray:
    """``axis_factors(columns, birth edges, sigma)``, computed once per (column grid, image grid): row j is the
    birth factor row of every pair born at ``columns[j]`` (axis_factors works value by value, so a row does not
    depend on the other values it is computed with)."""
    return _birth_table_of(np.ascontiguousarray(columns, dtype=np.float64).tobytes(), grid)


@lru_cache(maxsize=16)
def _birth_table_of(columns: bytes, grid: ImageGrid) -> np.ndarray:
    _, eb, _, sigma = _grid_geometry(grid)
    t = axis_factors(np.frombuffer(columns, dtype=np.float64), eb, sigma)
    t.setflags(write=False)
    return t


def _unique_inverse(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(v, return_inverse=True)`` of a finite 1-D float array, with less overhead: the sorted distinct
    values (a run of zeros may keep the other sign of 0.0, which :func:`axis_factors` maps to the same row) and
    each value's index among them by binary search (exact match)."""
    s = np.sort(v)
    keep = np.empty(s.shape[0], dtype=bool)
    keep[:1] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    u = s[keep]
    return u, np.searchsorted(u, v)


def _accumulate_images(out: np.ndarray, counts, weighted_b: np.ndarray, fpk: np.ndarray) -> np.ndarray:
    """out[i] = Σ over slice i's pairs (rows start..start+k) of weighted_b ⊗ fpk, as one matrix product each."""
    start = 0
    for i, k in enumerate(counts):
        if k:
            np.matmul(weighted_b[start:start + k].T, fpk[start:start + k], out=out[i])
        start += k
    return out


def _table_images(dgms: list[np.ndarray], grid: ImageGrid) -> np.ndarray:
    (nb, npx), eb, ep, sigma = _grid_geometry(grid)
    out = np.zeros((len(dgms), nb, npx))
    counts = [d.shape[0] for d in dgms]
    if not dgms or sum(counts) == 0:
        return out
    pairs = np.concatenate(dgms, axis=0)
    birth = pairs[:, 0]
    pers = pairs[:, 1] - pairs[:, 0]
    if np.isfinite(pers).all() and np.isfinite(birth).all():
        ub, ib = _unique_inverse(birth)
        up, ip = _unique_inverse(pers)
    else:  # NaN / inf: np.unique's own handling
        ub, ib = np.unique(birth, return_inverse=True)
        up, ip = np.unique(pers, return_inverse=True)
    fb = axis_factors(ub, eb, sigma)
    fp = axis_factors(up, ep, sigma)
    weighted_b = fb[ib] * pers[:, None]  # weight = persistence¹ (persim's default "persistence", n = 1)
    return _accumulate_images(out, counts, weighted_b, fp[ip])


def column_pair_images(pair_layer: np.ndarray, pair_col: np.ndarray, birth: np.ndarray, death: np.ndarray,
                       n_out: int, columns: np.ndarray, grid: ImageGrid) -> np.ndarray:
    """Table-driven images of THOR column pairs sorted by slice (``birth = columns[pair_col]``), (n_out, nb, np).

    Equal to ``persistence_images(split_pairs(pair_layer, birth, death, n_out), grid)`` with the table backend,
    bit for bit: the same persistence values and weights, the birth rows taken from the cached per-column table
    instead of the distinct births of the call (the same rows, see :func:`_birth_table`), and the same
    per-slice matrix products; the split into per-slice arrays and their concatenation are skipped.
    """
    nb, npx = _grid_geometry(grid)[0]
    out = np.zeros((n_out, nb, npx))
    if birth.shape[0] == 0:
        return out
    pers = death - birth
    up, ip = _unique_inverse(pers)
    weighted_b = _birth_table(columns, grid)[pair_col] * pers[:, None]
    counts = np.bincount(pair_layer, minlength=n_out).tolist()
    _, _, ep, sigma = _grid_geometry(grid)
    return _accumulate_images(out, counts, weighted_b, axis_factors(up, ep, sigma)[ip])


def _persim_images(dgms: list[np.ndarray], grid: ImageGrid) -> np.ndarray:
    from persim import PersistenceImager

    nb, npx = grid.shape
    imgr = PersistenceImager(
        birth_range=tuple(float(v) for v in grid.birth_range),
        pers_range=tuple(float(v) for v in grid.pers_range),
        pixel_size=float(grid.pixel),
        weight="persistence", weight_params={"n": 1.0},
        kernel="gaussian", kernel_params={"sigma": [[grid.variance, 0.0], [0.0, grid.variance]]},
    )
    if tuple(imgr.resolution) != (nb, npx):
        raise ConfigError(f"image: persim resolution {imgr.resolution} differs from the grid shape {(nb, npx)}; "
                          "use ranges that are multiples of image.pixel.")
    out = np.zeros((len(dgms), nb, npx))
    for i, d in enumerate(dgms):
        if d.shape[0]:
            out[i] = imgr.transform(d, skew=True)
    return out


def _gudhi_images(dgms: list[np.ndarray], grid: ImageGrid) -> np.ndarray:
    from gudhi.representations import PersistenceImage

    nb, npx = grid.shape
    eb, ep = grid.birth_edges(), grid.pers_edges()
    cb = (eb[:-1] + eb[1:]) / 2.0
    cp = (ep[:-1] + ep[1:]) / 2.0
    pi = PersistenceImage(bandwidth=math.sqrt(grid.variance), weight=lambda bp: bp[1],
                          resolution=[nb, npx], im_range=[cb[0], cb[-1], cp[0], cp[-1]])
    out = np.zeros((len(dgms), nb, npx))
    todo = [i for i, d in enumerate(dgms) if d.shape[0]]
    if todo:
        flat = pi.fit_transform([dgms[i] for i in todo])  # (n, npx * nb), persistence-major
        imgs = flat.reshape(len(todo), npx, nb).transpose(0, 2, 1)
        out[todo] = imgs * (grid.pixel * grid.pixel)  # density at the centre × pixel area ≈ pixel integral
    return out
