"""Literal copies of the view-normalisation and descriptor code before its speed work (the references that the
bit-identity tests in test_geometry_normalize_fast.py and test_descriptors_fast.py compare against).

Only the arithmetic that feeds the outputs is kept, in its original evaluation order; do not "improve" it.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.special import erfc

from thor2exp.descriptors.diagrams import filter_pairs, split_pairs, thor_pairs
from thor2exp.descriptors.slicing import column_index
from thor2exp.descriptors.tops2 import _MAX_COUNT_CELLS, strips_for
from thor2exp.errors import DegenerateGeometry, RasterOverflow, TooFewPoints
from thor2exp.geometry.reductions import col_min
from thor2exp.geometry.normalize import AlignedObject, ViewParams
from thor2exp.geometry.transforms import append_markers, rot_x, rot_y, rot_z


# ---- geometry ------------------------------------------------------------------------------------------------------

def rotate_about_centroid(rows, R):
    c = rows.mean(axis=0)
    return (rows - c) @ R.T + c


def translate_to_origin(rows, n_measure=None):
    n = len(rows) - 2 if n_measure is None else n_measure
    return rows - col_min(rows[:n])


def obb_axes(points):
    from scipy.spatial import ConvexHull, QhullError

    if len(points) < 4:
        raise TooFewPoints("too few")
    try:
        vertices = ConvexHull(points).vertices
    except QhullError:
        vertices = planar_hull_vertices(points)
        if vertices is None:
            raise DegenerateGeometry("collinear") from None
    v = points[vertices]
    d = v - v.mean(axis=0)
    cov = d.T @ d / len(v)
    w, u = np.linalg.eigh(cov)
    u = u[:, np.argsort(-w, kind="stable")]
    for j in (0, 1):
        i = int(np.argmax(np.abs(u[:, j])))
        if u[i, j] < 0:
            u[:, j] = -u[:, j]
    u[:, 2] = np.cross(u[:, 0], u[:, 1])
    return u


def planar_hull_vertices(points):
    from scipy.spatial import ConvexHull, QhullError

    d = points - points.mean(axis=0)
    w, u = np.linalg.eigh(d.T @ d)
    if w[-1] <= 0 or w[-2] <= 1e-12 * w[-1]:
        return None
    try:
        return ConvexHull(d @ u[:, [2, 1]]).vertices
    except QhullError:
        return None


def footprint_angle(u, v, params=ViewParams()):
    n = params.raster_size
    ug = np.linspace(u.min() - params.raster_below, u.min() + params.raster_above, n)
    vg = np.linspace(v.min() - params.raster_below, v.min() + params.raster_above, n)
    col = np.digitize(u, ug).astype(np.int64)
    if col.max() >= n:
        raise RasterOverflow("overflow", extent=float(u.max() - u.min()))
    row = n - np.digitize(v, vg).astype(np.int64)
    img = np.full((n, n), 255, dtype=np.uint8)
    img[row, col] = 0
    img = cv2.erode(img, np.ones((params.erode_size, params.erode_size), dtype=np.uint8))
    _, img = cv2.threshold(img, params.threshold, 255, cv2.THRESH_BINARY_INV)
    contours, _ = cv2.findContours(img, cv2.RETR_TREE, cv2.CHAIN_APPROX_NONE)
    areas = [cv2.contourArea(c) for c in contours]
    (_, _), (w, h), angle = cv2.minAreaRect(contours[int(np.argmax(areas))])
    return float(angle) if h < w else -(90.0 - float(angle))


def vn_rotation(rows, params):
    c = rows.mean(axis=0)
    d = rows - c
    r = obb_axes(rows[:-2]).T
    xy = d[:-2] @ r[:2].T + c[:2]
    theta = footprint_angle(xy[:, 0], xy[:, 1], params)
    r = rot_z(theta * math.pi / 180.0) @ r
    yz = d[:-2] @ r[1:].T + c[1:]
    theta = footprint_angle(yz[:, 0], yz[:, 1], params)
    r = rot_x(theta * math.pi / 180.0) @ r
    if float(d[-1] @ r[2] + c[2]) > 0:
        r = rot_x(math.pi) @ r
    return r, c


def normalize_view(rows, params=ViewParams()):
    rows = np.asarray(rows, dtype=np.float64)
    r, c = vn_rotation(rows, params)
    return (rows - c) @ r.T + c


def need_to_flip(points, boundary, step=0.01):
    x = points[:, 0] - points[:, 0].min()
    g = np.arange(0, x.max() + 1.5 * step, step)
    idx = np.digitize(x, g, right=True)
    b = np.asarray(boundary, dtype=bool)
    low = int(np.count_nonzero(b & (idx <= 1)))
    high = int(np.count_nonzero(b & (idx >= len(g) - 2)))
    return low > high, low, high


def align_object(cloud, params=ViewParams()):
    rows = append_markers(cloud.points)
    pre = params.scale if params.order == "scale_first" else 1.0
    post = params.scale if params.order == "code" else 1.0
    if pre != 1.0:
        rows = rows * pre
    r, c = vn_rotation(rows, params)
    d = rows - c
    x = post * (d[:-2] @ r[0] + c[0])
    flip, low, high = need_to_flip(x[:, None], cloud.boundary, params.flip_step)
    if flip:
        r = rot_z(math.pi) @ r
    z = post * (d @ r[2] + c[2])
    if z[-1] - z[:-2].min() > 0:
        r = rot_x(math.pi) @ r
    flat = post * (d @ r.T + c)
    flat = flat - col_min(flat[:-2])
    final = flat[:-2] @ rot_y(params.tilt).T
    final = final - col_min(final)
    return AlignedObject(points=final, colors=cloud.colors, boundary=cloud.boundary, need_to_flip=flip,
                         flip_counts=(low, high), flat=flat)


# ---- descriptors ---------------------------------------------------------------------------------------------------

def layers(z, decimals):
    k = np.round(z, decimals)
    uk, layer = np.unique(k + 0.0, return_inverse=True)
    return layer.astype(np.int64), uk + 0.0


def axis_factors(values, edges, sigma):
    cdf = erfc(-((edges[None, :] - values[:, None]) / sigma) / np.sqrt(2.0)) / 2.0
    return cdf[:, 1:] - cdf[:, :-1]


def table_images(dgms, grid):
    nb, npx = grid.shape
    out = np.zeros((len(dgms), nb, npx))
    counts = [d.shape[0] for d in dgms]
    if not dgms or sum(counts) == 0:
        return out
    pairs = np.concatenate(dgms, axis=0)
    birth = pairs[:, 0]
    pers = pairs[:, 1] - pairs[:, 0]
    sigma = math.sqrt(grid.variance)
    ub, ib = np.unique(birth, return_inverse=True)
    up, ip = np.unique(pers, return_inverse=True)
    fb = axis_factors(ub, grid.birth_edges(), sigma)
    fp = axis_factors(up, grid.pers_edges(), sigma)
    weighted_b = fb[ib] * pers[:, None]
    fpk = fp[ip]
    start = 0
    for i, k in enumerate(counts):
        if k:
            np.matmul(weighted_b[start:start + k].T, fpk[start:start + k], out=out[i])
        start += k
    return out


def compute_descriptors(points, colors, palette, params, test_time):
    """(images, embeddings or None, n_layers) of the generic THOR / table path, before the fast path."""
    pts = np.asarray(points, dtype=np.float64)
    x = np.round(pts[:, 0], params.slices.xy_decimals)
    y = np.round(pts[:, 1], params.slices.xy_decimals)
    layer, levels = layers(pts[:, 2], params.slices.z_decimals)
    n_layers = len(levels)
    dp = params.diagrams
    columns = dp.columns()
    col = column_index(x, columns)
    n_keep = n_layers if params.max_layers is None else min(n_layers, params.max_layers)
    pl, birth, death = thor_pairs(layer, col, y, n_layers, columns)
    if test_time:
        pl, birth, death = filter_pairs(pl, birth, death, n_layers, dp)
    if n_keep < n_layers:
        k = np.searchsorted(pl, n_keep)
        pl, birth, death = pl[:k], birth[:k], death[:k]
    images = table_images(split_pairs(pl, birth, death, n_keep), params.image)
    embeddings = None
    if palette is not None:
        strip = strips_for(x, col, params)
        delta = np.asarray(palette.delta, dtype=np.float64)
        m = strip_rows(layer, strip, colors, palette, n_keep, params.n_strips(), delta, params.tops2)
        embeddings = np.ascontiguousarray(np.swapaxes(m, 1, 2))
    return images, embeddings, n_layers


def strip_rows(layer: np.ndarray, strip: np.ndarray, colors: np.ndarray, palette: Palette, n_layers: int,
                n_strips: int, right: np.ndarray | None, params: Tops2Params) -> np.ndarray:
    """Σ over each (slice, strip) cell of the points' φ rows, times ``right`` when given, normalised and placed.

    Returns (n_layers, n_strips, k) float64 with k = n_c (``right`` None: the colour matrices C^i) or
    k = right.shape[1] (C^i · right). Row scaling (phi_norm) and row shifts (placement) commute with the right
    product, so C Δ is formed as counts · (φ_sets · Δ) when there are fewer present colour sets than cells.
    """
    _, set_phi = (np.asarray(palette.delta, dtype=np.float64), np.asarray(palette.set_phi, dtype=np.float64))
    keep = layer < n_layers
    if not keep.all():
        layer, strip, colors = layer[keep], strip[keep], colors[keep]
    n_cells = n_layers * n_strips
    cell = layer * n_strips + strip
    ids = np.asarray(palette.set_ids(colors))
    if ids.shape != (cell.shape[0],) or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"palette.set_ids must return ({cell.shape[0]},) integers, got {ids.shape} {ids.dtype}.")
    ids = ids.astype(np.int64, copy=False)
    if ids.size and (ids.min() < 0 or ids.max() >= set_phi.shape[0]):
        raise ValueError(f"palette.set_ids returned ids outside [0, {set_phi.shape[0]}).")
    present = np.flatnonzero(np.bincount(ids, minlength=set_phi.shape[0]))
    n_u = present.size
    if n_cells * n_u <= _MAX_COUNT_CELLS:
        remap = np.zeros(set_phi.shape[0], dtype=np.int64)
        remap[present] = np.arange(n_u)
        counts = np.bincount(cell * n_u + remap[ids], minlength=n_cells * n_u).reshape(n_cells, n_u)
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
