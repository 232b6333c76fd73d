"""Point-cloud filters of the test path: voxel down-sampling and radius outlier removal (spec §6.2 step 7).

Both reproduce Open3D 0.20's semantics exactly (verified in ``tests/test_geometry_filters.py``) but are
deterministic and vectorised:

* :func:`voxel_down_sample` anchors the grid at ``min_bound - voxel/2`` (voxel index
  ``floor((p - (p_min - v/2)) / v)``, Appendix D), averages points and colours per voxel in input order, and
  emits the voxels sorted lexicographically by their integer index (Open3D's order is hash order).
* :func:`radius_outlier_mask` keeps a point iff its radius neighbourhood INCLUDING itself holds more than
  ``nb_points`` points, with Open3D/nanoflann's strict ``|p - q|^2 < r^2`` test. Instead of one ball query per
  point (THOR spends ~130 ms per object there) it bounds every point's count from a voxel grid of cell size
  ``r / 6`` (whole cells inside / possibly touching the ball, summed with z-prefix sums), tightens the bounds of
  the few undecided points with their position inside the cell (sub-cells of ``r / 24``), and counts exactly,
  with nanoflann's distance expression, only the points of the cells that straddle the sphere.

Speed notes (results unchanged, bit for bit): the work is done on the three coordinate columns as separate 1-D
arrays (NumPy runs ``(N, 3) - (3,)`` with an inner loop of length 3, ~10x slower); stencils are cached per
cell resolution; integer sums (counts, uint8 colour sums) may be regrouped freely, float sums of coordinates
keep their input-order accumulation (``np.bincount``).
"""

from __future__ import annotations

import functools

import numpy as np

from .checks import check_outlier_params, check_points, check_voxel
from .reductions import col_max, col_min

__all__ = ["voxel_down_sample", "voxel_indices", "open3d_voxel_rank", "radius_outlier_mask", "radius_counts_exact"]

# Cells per radius of the bounding grid: 6 gives 69 z-columns for the lower bound (169 for the upper one, only
# evaluated where the lower bound does not keep the cell); the bounds then decide ~97-99 % of the points of a
# typical object (4 left 10-20 % undecided, 8 makes the stencils 3x larger).
_CELLS_PER_RADIUS = 6
# Sub-cells per cell edge for the undecided points' own bounds (4: 64 stencils of ~85 inner z-columns and ~230
# shell z-ranges; they decide ~70 % of those points, the rest is counted exactly over the shell cells only).
_SUBCELLS = 4
# voxel_down_sample uses a direct-address table instead of a sort while the packed key range is at most this many
# voxels (4 bytes each, neither zeroed nor scanned: a few MB for an object's bounding box at 3 mm).
_MAX_DENSE_VOXELS = 1 << 22
# A dense count grid larger than this falls back to k-d tree counts (exact on ties, coarse-grid exact counts).
_MAX_DENSE_CELLS = 1 << 22
# Memory bound of one vectorised block (elements of the largest temporary) in the radius filter.
_BLOCK = 1 << 21
# uint8 colour sums are accumulated packed into one float64 (17 bits per channel) while no voxel holds more
# than this many points (514 * 255 < 2^17: the channel sums cannot carry into each other, and the packed sum
# stays below 2^53, so every partial sum is an exact integer).
_MAX_PACKED_COUNT = (1 << 17) // 255


def voxel_indices(points: np.ndarray, voxel: float) -> np.ndarray:
    """Open3D's integer voxel index of every point, (N, 3) int64 (spec §3.1 step 2, Appendix D).

    ``floor((p - (p_min - voxel/2)) / voxel)`` evaluated in the same order as Open3D's
    ``VoxelDownSample`` (the anchor ``p_min - 0.5 voxel`` is formed first).
    """
    points = check_points(points)
    check_voxel(voxel)
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    return np.stack([_axis_voxel_index(points[:, d], voxel) for d in range(3)], axis=1)


def _axis_voxel_index(a: np.ndarray, voxel: float) -> np.ndarray:
    """One coordinate column (N,) -> its voxel index (N,) int64: ``floor((a - (min(a) - voxel/2)) / voxel)``.

    The same IEEE operations per element as the (N, 3) form, on a 1-D array (in place, no extra temporaries).
    """
    t = a - (a.min() - voxel * 0.5)  # >= +0: the anchor rounds to <= min(a)
    t /= voxel
    return t.astype(np.int64)  # truncation == floor for t >= 0


def voxel_down_sample(points: np.ndarray, voxel: float, colors: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """Average points (and colours) per voxel, Open3D 0.20 semantics, deterministic output order.

    Parameters
    ----------
    points:
        (N, 3) float, any unit (the voxel size is in the same unit).
    voxel:
        Edge length of the cubic voxels (THOR: 0.003 m at test time, 0.01 scaled units in training).
    colors:
        Optional (N, 3) per-point values (uint8 sRGB or float); averaged like the points.

    Returns
    -------
    (M, 3) float64 voxel means, sorted lexicographically by integer voxel index (x, then y, then z), and the
    (M, 3) float64 mean colours (``None`` when no colours were given). Rounding averaged uint8 colours back to
    integers is the caller's choice (:func:`thor2exp.geometry.cloud.round_colors`).
    """
    points = check_points(points)
    n = len(points)
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (n, 3):
            raise ValueError(f"colors must have shape ({n}, 3) like points, got {colors.shape}")
    if n == 0:
        return np.zeros((0, 3)), (None if colors is None else np.zeros((0, 3)))
    check_voxel(voxel)
    means, counts, csums = voxel_columns(points[:, 0], points[:, 1], points[:, 2], voxel, colors)
    out = np.stack(means, axis=1)
    out_c = None if csums is None else np.stack([s / counts for s in csums], axis=1)
    return out, out_c


def voxel_columns(x: np.ndarray, y: np.ndarray, z: np.ndarray, voxel: float, colors: np.ndarray | None = None
                  ) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray] | None]:
    """:func:`voxel_down_sample` on coordinate columns: ``([mx, my, mz], counts, colour_sums)``.

    ``x``, ``y``, ``z``: (N,) float64, N >= 1, finite (not checked); ``colors``: (N, 3) or None; ``voxel`` checked
    by the caller. Returns the (M,) voxel means per axis (sorted by voxel index, bit-identical to
    :func:`voxel_down_sample`), the (M,) float64 point counts and the (M,) float64 per-channel colour SUMS
    (``None`` without colours); mean colours are ``sums / counts``.
    """
    idx = [_axis_voxel_index(a, voxel) for a in (x, y, z)]
    span = [int(i.max()) + 1 for i in idx]  # indices are >= 0: x - (min(x) - v/2) >= 0 (monotone rounding)
    n_keys = float(span[0]) * float(span[1]) * float(span[2])
    if n_keys < 2.0 ** 62:
        key = idx[0]  # packed in place: ((ix * span_y + iy) * span_z + iz), lexicographic order
        key *= span[1]
        key += idx[1]
        key *= span[2]
        key += idx[2]
        if n_keys <= _MAX_DENSE_VOXELS:
            uniq, inverse = _dense_unique(key, int(n_keys))
        else:
            uniq, inverse = np.unique(key, return_inverse=True)
    else:  # astronomically many voxels: unique rows instead of a packed key
        uniq, inverse = np.unique(np.stack(idx, axis=1), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    m = len(uniq)
    counts_i = np.bincount(inverse, minlength=m)
    counts = counts_i.astype(np.float64)
    # bincount accumulates in input order, as Open3D's AccumulatedPoint does, so the sums are identical.
    means = []
    for a in (x, y, z):
        s = np.bincount(inverse, weights=a, minlength=m)
        s /= counts
        means.append(s)
    csums = None
    if colors is not None:
        csums = _color_sums(inverse, colors, m, int(counts_i.max()))
    return means, counts, csums


def open3d_voxel_rank(x: np.ndarray, y: np.ndarray, z: np.ndarray, voxel: float, means: list[np.ndarray]
                      ) -> np.ndarray:
    """Position (M,) int64 of each voxel of :func:`voxel_columns` (voxel-index order) in the output of Open3D's own
    ``PointCloud.voxel_down_sample`` on the same points: THOR's point order (spec §6.2 step 7), which is the
    iteration order of Open3D's hash map and cannot be derived from the voxel indices alone.

    ``x``, ``y``, ``z``: the (N,) input columns in input order (THOR: row-major pixel order); ``means``: their
    voxel means ``[mx, my, mz]`` from :func:`voxel_columns`. Open3D's means are the same floats (same anchoring,
    input-order sums), so the two outputs are matched exactly; a mismatch (another Open3D build) raises
    ``RuntimeError`` rather than returning a guessed order.
    """
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.stack([x, y, z], axis=1)))
    theirs = np.asarray(pc.voxel_down_sample(float(voxel)).points)
    mine = np.stack(means, axis=1)
    if theirs.shape != mine.shape:
        raise RuntimeError(f"Open3D's voxel_down_sample gave {len(theirs)} voxels, this implementation {len(mine)}; "
                           f"the Open3D point order cannot be reproduced with Open3D {o3d.__version__}")
    a = np.lexsort((mine[:, 2], mine[:, 1], mine[:, 0]))
    b = np.lexsort((theirs[:, 2], theirs[:, 1], theirs[:, 0]))
    if not np.array_equal(mine[a], theirs[b]):
        raise RuntimeError("Open3D's voxel means differ from this implementation's; the Open3D point order cannot "
                           f"be matched with Open3D {o3d.__version__} (THOR's parity set used 0.20.0)")
    rank = np.empty(len(a), dtype=np.int64)
    rank[a] = b
    return rank


def _color_sums(inverse: np.ndarray, colors: np.ndarray, m: int, max_count: int) -> list[np.ndarray]:
    """Per-voxel sums (M,) float64 of each colour channel, equal to ``np.bincount(inverse, weights=c[:, d])``."""
    if colors.dtype == np.uint8 and max_count <= _MAX_PACKED_COUNT:
        # r * 2^34 + g * 2^17 + b per point, summed once: every term and partial sum is an integer < 2^52, so the
        # float sum is exact in any order and each channel's 17-bit field holds its exact sum (< 2^17, no carry).
        # The float per-channel sums of the generic path are exact integers too, hence the results are equal.
        packed = colors.astype(np.float64) @ np.array([2.0 ** 34, 2.0 ** 17, 1.0])
        s = np.bincount(inverse, weights=packed, minlength=m).astype(np.int64)
        mask = (1 << 17) - 1
        return [(s >> 34).astype(np.float64), ((s >> 17) & mask).astype(np.float64), (s & mask).astype(np.float64)]
    c = colors.astype(np.float64)
    return [np.bincount(inverse, weights=c[:, d], minlength=m) for d in range(3)]


def _dense_unique(key: np.ndarray, n_keys: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(key, return_inverse=True)`` for (N,) int64 keys in ``[0, n_keys)``, by a direct-address table.

    O(N + M log M) instead of a sort of N; the same sorted unique keys (M,) int64 and inverse (N,) int64 (tested).
    """
    n = len(key)
    dtype = np.int32 if max(n, n_keys) < 2 ** 31 else np.int64
    # The table is never scanned (nor zeroed): each distinct key's slot receives the index of one of its points
    # (whichever write lands last); exactly that point then reads its own index back, one representative per key.
    table = np.empty(n_keys, dtype=dtype)
    idx = np.arange(n, dtype=dtype)
    table[key] = idx
    uniq = np.sort(key[table[key] == idx])
    table[uniq] = np.arange(len(uniq), dtype=dtype)  # slot -> rank of the key among the unique keys
    return uniq, table[key].astype(np.int64)


def radius_counts_exact(points: np.ndarray, radius: float, queries: np.ndarray | None = None) -> np.ndarray:
    """Exact neighbour counts ``#{q : |p - q|^2 < r^2}`` (self included) by brute force on a cell grid.

    The reference implementation for tests and the fallback of :func:`radius_outlier_mask`. (N,) int64 for
    ``queries`` (indices into ``points``; all points when ``None``).
    """
    points = check_points(points)
    n = len(points)
    if queries is None:
        queries = np.arange(n)
    queries = np.asarray(queries, dtype=np.int64)
    if n == 0 or len(queries) == 0:
        return np.zeros(len(queries), dtype=np.int64)
    grid = _CellGrid(points, radius, 1)
    return grid.exact_counts(queries)


def radius_outlier_mask(points: np.ndarray, nb_points: int, radius: float) -> np.ndarray:
    """Open3D ``remove_radius_outlier(nb_points, radius)`` as a keep-mask, exactly (spec §6.2 step 7).

    A point is kept iff ``#{q : |p - q|^2 < radius^2} > nb_points``, the count including the point itself
    (Open3D 0.20 / nanoflann semantics; THOR: ``nb_points=220``, ``radius=0.05`` m).

    Algorithm (:func:`radius_keep_columns`): cells of size ``radius / 6``; per occupied cell a lower bound (cells
    wholly inside the ball of every point of the cell) and, where that does not keep the cell, an upper bound
    (cells that can touch it), both from z-prefix sums, decide most points. An undecided point gets the same
    two bounds for its sub-cell (``radius / 24``); if they still straddle the threshold, the points of its
    shell cells (touching the ball but not wholly inside) are counted with the exact nanoflann distance
    expression ``(dx*dx + dy*dy) + dz*dz < r*r``. Grids too large to be dense fall back to ``cKDTree`` ball
    counts at ``radius (1 -+ 1e-9)`` with exact counts for the straddling points.

    Parameters
    ----------
    points:
        (N, 3) float, same unit as ``radius``.

    Returns
    -------
    (N,) bool keep-mask, in input order.
    """
    points = check_points(points)
    check_outlier_params(nb_points, radius)
    return radius_keep_columns(points[:, 0], points[:, 1], points[:, 2], nb_points, radius)


def radius_keep_columns(x: np.ndarray, y: np.ndarray, z: np.ndarray, nb_points: int, radius: float) -> np.ndarray:
    """:func:`radius_outlier_mask` of the points ``(x[i], y[i], z[i])`` given as (N,) float64 columns (finite,
    not checked; ``nb_points`` and ``radius`` checked by the caller). (N,) bool keep-mask."""
    n = len(x)
    if n <= nb_points:  # nobody can have more than nb_points neighbours
        return np.zeros(n, dtype=bool)
    r = float(radius)
    k = _CELLS_PER_RADIUS
    h = r / k
    pad = k + 1  # every stencil offset is within k + 1 cells: the padded grid is never left
    # Cell coordinates u = (p - p_min) / h (the same operations as the (N, 3) form) and cells floor(u).
    u = []
    cells = []
    for a in (x, y, z):
        t = a - a.min()
        t /= h
        u.append(t)
        cells.append(t.astype(np.int64))  # truncation == floor: t >= 0
    ext = [int(c.max()) + 1 for c in cells]
    dims = [e + 2 * pad for e in ext]
    if float(dims[0]) * float(dims[1]) * float(dims[2]) > _MAX_DENSE_CELLS:
        # Too large for a dense grid at this resolution: k-d tree counts, exact on ties (coarse-grid fallback).
        points = np.stack([x, y, z], axis=1)
        return _exact_above(points, _CellGrid(points, r, 1), np.arange(n), r, nb_points)
    d1, d2 = dims[1], dims[2]
    n_cells = dims[0] * d1 * d2
    flat = cells[0] + pad  # flat cell index ((cx + pad) * d1 + cy + pad) * d2 + cz + pad, z fastest
    flat *= d1
    flat += cells[1]
    flat += pad
    flat *= d2
    flat += cells[2]
    flat += pad
    # Exclusive prefix sums over the flat grid: the count of cells [f0, f1) of one z-column is S[f1] - S[f0] (the
    # y / z padding keeps every queried z-range inside its own column). The pad x-planes hold no point: their
    # prefix sums are constants (0 before, n after), so only the ex occupied planes are counted and summed.
    front = pad * d1 * d2
    n_core = ext[0] * d1 * d2
    counts = np.bincount(flat - front, minlength=n_core)
    S = np.empty(n_cells + 1, dtype=np.int64)
    S[:front + 1] = 0
    np.cumsum(counts, out=S[front + 1:front + 1 + n_core])
    S[front + 1 + n_core:] = n
    occ = np.flatnonzero(counts > 0)
    occ += front
    # Lower bound, in two steps: the central z-columns (|dx|, |dy| <= k / 3) alone keep most cells of a surface;
    # the other columns are added only where that partial count (itself a lower bound) does not decide.
    (core_lo, core_hi), (rest_lo, rest_hi) = (_ball_ranges(k, part, d1, d2) for part in ("core", "rest"))
    lower = _column_sums(S, occ, core_lo, core_hi)
    todo = np.flatnonzero(lower <= nb_points)
    if len(todo):
        lower[todo] += _column_sums(S, occ[todo], rest_lo, rest_hi)
    keep_cell = lower > nb_points
    maybe = occ[~keep_cell]  # the upper bound only matters where the lower one did not decide
    state = np.zeros(n_cells, dtype=np.int8)  # per cell: 0 drop, 1 keep, 2 undecided
    state[occ[keep_cell]] = 1
    if len(maybe):
        state[maybe[_column_sums(S, maybe, *_ball_ranges(k, "outer", d1, d2)) > nb_points]] = 2
    st = state[flat]
    keep = st == 1
    und = np.flatnonzero(st == 2)
    if len(und):
        keep[und] = _subcell_decide(x, y, z, u, cells, flat, S, und, d1, d2, r, nb_points)
    return keep


def _column_sums(S: np.ndarray, cells: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per cell f of ``cells``: ``sum_j S[f + hi_j] - S[f + lo_j]`` (the count of a stencil of z-ranges), (M,) int64.

    Computed in blocks of bounded memory; one gather of the concatenated offsets per block."""
    offs = np.concatenate([hi, lo])
    nj = len(hi)
    out = np.empty(len(cells), dtype=np.int64)
    step = max(1, _BLOCK // len(offs))
    for s in range(0, len(cells), step):
        v = S[cells[s:s + step, None] + offs]
        out[s:s + step] = v[:, :nj].sum(axis=1) - v[:, nj:].sum(axis=1)
    return out


@functools.lru_cache(maxsize=None)
def _ball_columns(k: int, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(dx, dy, m) of the z-columns of a ball stencil in cell units (cached, read-only).

    ``inner``: offsets whose whole cell lies within r of every point of the centre cell,
    ((|dx|+1)^2 + (|dy|+1)^2 + (|dz|+1)^2) <= k^2. ``outer``: offsets whose cell can hold a point within r
    of some point of the centre cell, (g(dx)^2 + g(dy)^2 + g(dz)^2) <= k^2 with g(d) = max(|d| - 1, 0)
    (inclusive bounds, so the lower bound never over-counts and the upper bound never under-counts).
    ``core`` / ``rest``: the inner columns with max(|dx|, |dy|) <= k // 3 / the others (a partition).
    """
    if kind in ("core", "rest"):
        dx, dy, m = _ball_columns(k, "inner")
        sel = np.maximum(np.abs(dx), np.abs(dy)) <= k // 3
        if kind == "rest":
            sel = ~sel
        out = (dx[sel], dy[sel], m[sel])
    else:
        rng = np.arange(-(k + 1), k + 2)
        dx, dy = np.meshgrid(rng, rng, indexing="ij")
        dx, dy = dx.ravel(), dy.ravel()
        if kind == "inner":
            rest = k * k - (np.abs(dx) + 1) ** 2 - (np.abs(dy) + 1) ** 2
            ok = rest >= 1
            m = np.floor(np.sqrt(np.maximum(rest, 0))).astype(np.int64) - 1
        else:
            gx, gy = np.maximum(np.abs(dx) - 1, 0), np.maximum(np.abs(dy) - 1, 0)
            rest = k * k - gx ** 2 - gy ** 2
            ok = rest >= 0
            m = np.floor(np.sqrt(np.maximum(rest, 0))).astype(np.int64) + 1
        # Guard against sqrt rounding: enforce the defining inequality on the integer m.
        if kind == "inner":
            while True:
                bad = ok & (m >= 0) & ((np.abs(dx) + 1) ** 2 + (np.abs(dy) + 1) ** 2 + (m + 1) ** 2 > k * k)
                if not bad.any():
                    break
                m[bad] -= 1
            ok &= m >= 0
        out = (dx[ok], dy[ok], m[ok])
    for a in out:
        a.setflags(write=False)
    return out


def _ball_ranges(k: int, kind: str, d1: int, d2: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat offsets (lo, hi) of the z-ranges ``[dz = -m, m]`` of :func:`_ball_columns` for a grid with y / z
    sizes ``d1`` / ``d2``: the stencil count of cell f is ``sum S[f + hi] - S[f + lo]``."""
    dx, dy, m = _ball_columns(k, kind)
    off = (dx * d1 + dy) * d2
    return off - m, off + m + 1


@functools.lru_cache(maxsize=None)
def _subcell_stencils(k: int, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per sub-cell sigma = (sx * s + sy) * s + sz of a cell split s x s x s: the cells wholly inside the ball of
    every point of the sub-cell (``inner``) and the other cells that can touch it (``shell``), as z-ranges.

    Returns ``(dx, dy, inner, shell)``: the (nd^2,) column offsets (dx, dy) of the grid [-(k+1), k+1]^2 and, for
    inner / shell, a tuple ``(col, zlo, zhi)`` of (s^3, C) int64 arrays: row sigma lists z-ranges
    ``dz in [zlo, zhi]`` of column ``(dx[col], dy[col])``, padded with empty ranges (column 0, zlo 0, zhi -1).
    Cached, read-only.

    In units of 1/s of a cell, along one axis a point of sub-cell index t lies in [t, t + 1] and cell offset d
    spans [s d, s (d + 1)]: the largest separation is MX = max(s (d + 1) - t, t + 1 - s d), the smallest
    MN = max(0, s d - t - 1, t - s (d + 1)). Inner: sum MX^2 < (s k)^2; touching: sum MN^2 <= (s k)^2. Being
    integer, the two tests keep a relative margin >= 1 / (s k)^2 on the squared radius, far beyond the rounding
    of the cell coordinates and of the distance expression, so a wholly inside cell only holds neighbours and
    a cell not touching holds none (exact counts in Open3D's strict semantics).
    """
    d = np.arange(-(k + 1), k + 2)
    nd = len(d)
    t = np.arange(s)[:, None]
    mx2 = np.maximum(s * (d + 1) - t, t + 1 - s * d) ** 2  # (s, nd)
    mn2 = np.maximum(0, np.maximum(s * d - t - 1, t - s * (d + 1))) ** 2
    lim = (s * k) ** 2

    def table(a2, test):  # (s^3, nd^2, nd): sigma = (sx, sy, sz), column = (dx, dy), dz
        tot = (a2[:, None, None, :, None, None] + a2[None, :, None, None, :, None]
               + a2[None, None, :, None, None, :])
        return test(tot, lim).reshape(s ** 3, nd * nd, nd)

    def interval(mask):  # per (sigma, column): has any, first and last dz (the tests are convex in dz)
        has = mask.any(axis=2)
        lo = d[np.argmax(mask, axis=2)]
        hi = d[nd - 1 - np.argmax(mask[:, :, ::-1], axis=2)]
        if not ((hi - lo + 1) * has == mask.sum(axis=2)).all():
            raise AssertionError("sub-cell stencil z-ranges must be contiguous")
        return has, lo, hi

    ih, ilo, ihi = interval(table(mx2, np.less))
    th, tlo, thi = interval(table(mn2, np.less_equal))
    col = np.broadcast_to(np.arange(nd * nd), ih.shape)
    # shell = the touching z-interval minus the inner one: below it and above it (all of it without inner cells)
    below = th & (~ih | (tlo < ilo))
    below_hi = np.where(ih, ilo - 1, thi)
    above = th & ih & (ihi < thi)

    def pack(parts):  # [(mask, col, zlo, zhi)] -> per-sigma rows of the selected (col, zlo, zhi), padded
        mask = np.concatenate([p[0] for p in parts], axis=1)
        vals = [np.concatenate([np.broadcast_to(p[j], mask.shape[:1] + p[0].shape[1:]) for p in parts], axis=1)
                for j in range(1, 4)]
        width = int(mask.sum(axis=1).max())
        out = [np.zeros((s ** 3, width), dtype=np.int64) for _ in range(3)]
        out[2][:] = -1
        for sg in range(s ** 3):
            sel = mask[sg]
            for o, v in zip(out, vals):
                o[sg, :sel.sum()] = v[sg, sel]
        for o in out:
            o.setflags(write=False)
        return tuple(out)

    gx, gy = (g.ravel() for g in np.meshgrid(d, d, indexing="ij"))
    inner = pack([(ih, col, ilo, ihi)])
    shell = pack([(below, col, tlo, below_hi), (above, col, ihi + 1, thi)])
    for a in (gx, gy):
        a.setflags(write=False)
    return gx, gy, inner, shell


@functools.lru_cache(maxsize=None)
def _subcell_layout(k: int, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int]:
    """:func:`_subcell_stencils` as one gather table per sub-cell: ``(dx, dy, col, dz, ni, ns)`` where the flat
    offsets of row sigma are ``colbase[col[sigma]] + dz[sigma]`` (colbase: flat offset of column (dx, dy)), laid
    out as [inner range ends (ni) | inner range starts (ni) | shell starts (ns) | shell ends (ns)], ends exclusive.
    Cached, read-only."""
    gx, gy, (icol, ilo, ihi), (scol, slo, shi) = _subcell_stencils(k, s)
    col = np.concatenate([icol, icol, scol, scol], axis=1)
    dz = np.concatenate([ihi + 1, ilo, slo, shi + 1], axis=1)
    for a in (col, dz):
        a.setflags(write=False)
    return gx, gy, col, dz, icol.shape[1], scol.shape[1]


def _subcell_decide(x: np.ndarray, y: np.ndarray, z: np.ndarray, u: list[np.ndarray], cells: list[np.ndarray],
                    flat: np.ndarray, S: np.ndarray, und: np.ndarray, d1: int, d2: int, r: float,
                    nb_points: int) -> np.ndarray:
    """``count(p) > nb_points`` for the points ``und`` that the cell bounds left undecided, exactly.

    count(p) = (points of the cells wholly inside p's ball, from p's sub-cell stencil) + (points q of the shell
    cells with ``(dx*dx + dy*dy) + dz*dz < r*r``, dx = q_x - p_x, ...: nanoflann's expression, the same as
    :meth:`_CellGrid.exact_counts`). The shell pass runs only for points whose sub-cell bounds straddle.
    """
    s = _SUBCELLS
    gx, gy, col, dz, ni, ns = _subcell_layout(_CELLS_PER_RADIUS, s)
    # Flat offsets of all z-range bounds of every sub-cell (s^3, 2 ni + 2 ns), gathered once per point.
    offs = ((gx * d1 + gy) * d2)[col]
    offs += dz
    out = np.empty(len(und), dtype=bool)
    order = None
    step = max(1, _BLOCK // offs.shape[1])
    for b0 in range(0, len(und), step):
        q = und[b0:b0 + step]
        sigma = 0
        for ua, ca in zip(u, cells):
            # Sub-cell index along this axis: floor(s * frac), frac = u - floor(u) in [0, 1) (exact: Sterbenz);
            # clipped to s - 1 where s * frac rounds up to s (the margin of the stencils covers that rounding).
            t = ((ua[q] - ca[q]) * s).astype(np.int64)
            np.minimum(t, s - 1, out=t)
            sigma = sigma * s + t
        v = offs[sigma]
        v += flat[q][:, None]
        v = S[v]
        lower = v[:, :ni].sum(axis=1) - v[:, ni:2 * ni].sum(axis=1)
        a = v[:, 2 * ni:2 * ni + ns]
        lens = v[:, 2 * ni + ns:] - a  # points per shell z-range: the range [a, a + len) of the cell-sorted order
        upper = lower + lens.sum(axis=1)
        res = lower > nb_points
        rest = np.flatnonzero(~res & (upper > nb_points))
        if len(rest):
            if order is None:
                order = _cell_sorted_order(flat)
            cnt = lower[rest] + _shell_counts(x, y, z, order, q[rest], a[rest], lens[rest], r * r)
            res[rest] = cnt > nb_points
        out[b0:b0 + step] = res
    return out


def _cell_sorted_order(flat: np.ndarray) -> np.ndarray:
    """The point indices grouped by cell, ascending flat cell index (the order the prefix sums S count in).

    One sort of ``flat << b | i`` (b bits for the point index; flat < 2^22): a plain integer sort instead of an
    argsort. Within a cell the order is by index; the counts do not depend on it."""
    n = len(flat)
    b = max(1, (n - 1).bit_length())
    packed = flat << b
    packed |= np.arange(n)
    packed.sort()
    packed &= (1 << b) - 1
    return packed


def _shell_counts(x: np.ndarray, y: np.ndarray, z: np.ndarray, order: np.ndarray, q: np.ndarray, a: np.ndarray,
                  lens: np.ndarray, r2: float) -> np.ndarray:
    """Per query point q[i]: the number of points ``order[a[i, j] : a[i, j] + lens[i, j]]`` (all j) strictly within
    the radius by nanoflann's expression, (Q,) int64. Ragged, in blocks of bounded memory."""
    per = lens.sum(axis=1)
    out = np.empty(len(q), dtype=np.int64)
    cum = np.cumsum(per)
    i0 = 0
    while i0 < len(q):
        # as many queries as fit in one block of pairs (at least one)
        done = cum[i0 - 1] if i0 else 0
        i1 = max(i0 + 1, int(np.searchsorted(cum, done + _BLOCK, side="right")))
        ln = lens[i0:i1].ravel()
        st = a[i0:i1].ravel()
        total = int(cum[i1 - 1] - done)
        # ragged arange: positions st..st+ln-1 of every range (empty ranges add nothing), query of each position
        pos = np.repeat(st - (np.cumsum(ln) - ln), ln) + np.arange(total)
        cand = order[pos]
        owner = np.repeat(np.arange(i1 - i0), per[i0:i1])
        p = q[i0:i1]
        dx = x[cand] - np.repeat(x[p], per[i0:i1])
        dy = y[cand] - np.repeat(y[p], per[i0:i1])
        dz = z[cand] - np.repeat(z[p], per[i0:i1])
        d2 = dx * dx
        d2 += dy * dy
        dz *= dz
        d2 += dz
        out[i0:i1] = np.bincount(owner[d2 < r2], minlength=i1 - i0)
        i0 = i1
    return out


def _exact_above(points: np.ndarray, grid: "_CellGrid", queries: np.ndarray, radius: float,
                 nb_points: int) -> np.ndarray:
    """``count(q) > nb_points`` for the query indices, exact in Open3D's strict semantics (k-d tree path)."""
    from scipy.spatial import cKDTree

    # The tree's shape does not change the decisions: every count that decides is taken at radius (1 -+ 1e-9),
    # far beyond the rounding of a node bound or a distance, and ties go to the exact count. An unbalanced
    # (sliding-midpoint), non-compact tree with 32-point leaves builds about twice as fast.
    tree = cKDTree(points, leafsize=32, balanced_tree=False, compact_nodes=False)
    q = points[queries]
    lo = np.asarray(tree.query_ball_point(q, radius * (1.0 - 1e-9), return_length=True, workers=1))
    out = lo > nb_points
    rest = np.flatnonzero(~out)
    if len(rest):
        hi = np.asarray(tree.query_ball_point(q[rest], radius * (1.0 + 1e-9), return_length=True, workers=1))
        tie = rest[hi > nb_points]  # a neighbour lies within 1e-9 r of the sphere: decide exactly
        if len(tie):
            out[tie] = grid.exact_counts(queries[tie]) > nb_points
    return out


class _CellGrid:
    """Points sorted into a dense, padded grid of cubic cells of size ``radius / k`` (z fastest), for exact counts
    (:func:`radius_counts_exact`, the ties of the k-d tree fallback).

    ``order``: (N,) the point indices sorted by cell; ``cell_flat``: (M,) the occupied cells' flat indices
    (ascending); ``cell_sizes``: (M,) points per occupied cell; ``starts``: prefix offsets into ``order``.
    """

    def __init__(self, points: np.ndarray, radius: float, k: int):
        self.points = points
        self.radius = float(radius)
        self.r2 = self.radius * self.radius
        n = len(points)
        h = self.radius / k
        lo = col_min(points)
        cell = np.floor((points - lo) / h).astype(np.int64)
        pad = k + 2
        dims = col_max(cell) + 1 + 2 * pad
        self.dense = float(np.prod(dims.astype(np.float64))) <= _MAX_DENSE_CELLS
        if not self.dense:
            # Too large for a dense grid at this resolution: a coarse grid with cell = radius suffices for
            # the exact count (candidates are always the 3x3x3 neighbourhood).
            k = 1
            h = self.radius
            cell = np.floor((points - lo) / h).astype(np.int64)
            pad = 2
            dims = col_max(cell) + 1 + 2 * pad
        self.k, self.h, self.pad = k, h, pad
        self.dims = dims
        cell += pad
        flat = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
        self.order = np.argsort(flat, kind="stable")
        flat_sorted = flat[self.order]
        self.cell_flat, first, self.cell_sizes = np.unique(flat_sorted, return_index=True, return_counts=True)
        self.flat_sorted = flat_sorted
        self.sorted_points = points[self.order]
        self.n = n
        # Per-point squared distance is evaluated exactly like nanoflann: ((dx*dx + dy*dy) + dz*dz).

    # -- column stencils ---------------------------------------------------------------------------
    def _columns(self, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dx, dy, m) of the z-columns of a ball stencil in cell units (:func:`_ball_columns`, read-only)."""
        return _ball_columns(self.k, kind)

    def exact_counts(self, queries: np.ndarray) -> np.ndarray:
        """Exact counts for point indices ``queries`` (original indexing), chunked ragged evaluation."""
        if len(queries) == 0:
            return np.zeros(0, dtype=np.int64)
        inv = np.empty(self.n, dtype=np.int64)
        inv[self.order] = np.arange(self.n)
        qs = inv[queries]  # positions in sorted order
        dims = self.dims
        # Candidate z-columns: every (dx, dy) whose column can reach within r (the outer stencil).
        dx, dy, m = self._columns("outer")
        col_off = (dx * dims[1] + dy) * dims[2]
        qflat = self.flat_sorted[qs]
        out = np.empty(len(qs), dtype=np.int64)
        # Bound the memory of one chunk: queries x candidates.
        est = max(1, int(np.mean(self.cell_sizes)) * len(dx) * 3)
        chunk = max(1, int(4_000_000 // est))
        for s in range(0, len(qs), chunk):
            q = qs[s:s + chunk]
            f = qflat[s:s + chunk]
            lo_flat = f[:, None] + (col_off - m)[None, :]
            hi_flat = f[:, None] + (col_off + m + 1)[None, :]
            a = np.searchsorted(self.flat_sorted, lo_flat.ravel(), side="left")
            b = np.searchsorted(self.flat_sorted, hi_flat.ravel(), side="left")
            lens = b - a
            total = int(lens.sum())
            owner = np.repeat(np.repeat(np.arange(len(q)), len(dx)), lens)
            # ragged arange: positions a..b-1 for every (query, column)
            starts = np.repeat(a - np.concatenate(([0], np.cumsum(lens)[:-1])), lens)
            cand = starts + np.arange(total)
            d = self.sorted_points[cand] - self.sorted_points[q][owner]
            d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
            out[s:s + chunk] = np.bincount(owner, weights=(d2 < self.r2), minlength=len(q)).astype(np.int64)
        return out
