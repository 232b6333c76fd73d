"""Per-slice "persistence diagrams" (spec §4.3) and a true 0-dimensional PH variant (ablation).

``construction="thor"`` reproduces THOR's hand-made encoding: no homology is computed. For a slice, each
rounded x is ceiling-binned to the column grid B; every occupied column x̂ (ascending) gives one pair
(birth = x̂, death = x̂ + (max y − min y) of the slice's points in that column). Persistence is therefore the
column's y-extent (a multiple of 0.01 up to float noise); a single-point or flat column gives 0.

``construction="ph0"`` is real persistent homology: the 0-dimensional persistence of the slice's rounded
(x, y) points under the Vietoris-Rips filtration (filtration value of an edge = its Euclidean length, as in
``gudhi.RipsComplex``). Every point is born at 0; components die at the edge lengths of a Euclidean minimum
spanning tree (Kruskal = single linkage), which is what Rips H0 computes. Duplicate points are merged first
(their pairs would be (0, 0), zero weight in any image). The essential class (the component that never
dies) is dropped (``ph0_essential="drop"``) or closed at the diagonal of the slice's xy bounding box
(``"bbox_diagonal"``, ≥ every finite death). Births are 0, so the birth axis of the image carries no
information; this is an ablation of THOR's encoding, not a drop-in equivalent.

Test time (``test_time=True``, spec §4.3/§6.3 step 14): only the pairs with death − birth ≤ max_persistence
(0.75) are kept; if a slice had pairs and loses all of them, :class:`~thor2exp.errors.EmptyDiagram` is raised
(THOR skips such objects). The filter and the extent check look at every slice.
"""

from __future__ import annotations

import numpy as np

from ..errors import EmptyDiagram
from .params import DiagramParams
from .slicing import Slices, column_index

# Above this many distinct points per slice, ph0 takes the MST of the Delaunay graph instead of the dense one.
_PH0_DENSE_MAX = 768


def slice_diagrams(slices: Slices, params: DiagramParams, test_time: bool) -> list[np.ndarray]:
    """One diagram per slice, in slice order (spec §4.3).

    Parameters
    ----------
    slices:
        The output of :func:`~thor2exp.descriptors.slice_cloud`.
    params:
        :class:`DiagramParams` (column grid, filter threshold, construction).
    test_time:
        Apply THOR's test-time persistence filter (training does not).

    Returns
    -------
    list of ``slices.n_layers`` arrays of shape (k_i, 2) float64, columns (birth, death) in scaled units,
    sorted by birth for ``"thor"`` and by death for ``"ph0"``.

    Raises
    ------
    ExtentOverflow
        An x lies beyond the last column (checked for both constructions: the image and TOPS2 strips need it).
    EmptyDiagram
        ``test_time`` and the filter removed every pair of a slice.
    """
    columns = params.columns()
    col = column_index(slices.x, columns)
    if params.construction == "thor":
        pair_layer, birth, death = thor_pairs(slices.layer, col, slices.y, slices.n_layers, columns)
        if test_time:
            pair_layer, birth, death = filter_pairs(pair_layer, birth, death, slices.n_layers, params)
        return split_pairs(pair_layer, birth, death, slices.n_layers)
    return ph0_diagrams(slices, params, test_time, slices.n_layers)


def thor_pairs(layer: np.ndarray, col: np.ndarray, y: np.ndarray, n_layers: int,
               columns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """THOR's column pairs for all slices at once, vectorised (spec §4.3, §9.2).

    Parameters
    ----------
    layer, col:
        (N,) int64 slice and column index per point.
    y:
        (N,) float64 rounded y.
    n_layers:
        Number of slices.
    columns:
        (n_columns,) the column grid B.

    Returns
    -------
    pair_layer (K,) int64, birth (K,) float64, death (K,) float64, sorted by (slice, birth). Every slice has
    at least one pair (each occupied column gives one).
    """
    n_cols = columns.shape[0]
    cells, ymin, ymax = _cell_extrema(layer * n_cols + col, y, n_layers * n_cols)
    birth = columns[cells % n_cols]
    death = birth + (ymax - ymin)
    return cells // n_cols, birth, death


def _cell_extrema(key: np.ndarray, values: np.ndarray, n_cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The occupied cells (ascending) of ``key`` in [0, n_cells) and the min / max of ``values`` in each."""
    vmin = np.full(n_cells, np.inf)
    vmax = np.full(n_cells, -np.inf)
    np.minimum.at(vmin, key, values)
    np.maximum.at(vmax, key, values)
    cells = np.flatnonzero(vmax >= vmin)
    return cells, vmin[cells], vmax[cells]


def thor_pairs_keys(key: np.ndarray, ky: np.ndarray, f: float, n_layers: int,
                    columns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`thor_pairs` with y = ``ky / f`` given as rounding integers ``ky`` (``slicing.round_keys``) and the
    cell ``key = layer * n_columns + col`` of each point.

    The per-column extrema are taken over the integers and divided afterwards, which gives the same floats
    (x -> x / f is monotonic, so min(ky / f) = min(ky) / f). Returns (pair_layer, pair_column, birth, death):
    ``thor_pairs``' arrays, bit for bit, plus each pair's column index (birth = columns[pair_column]).
    """
    n_cols = columns.shape[0]
    cells, kmin, kmax = _cell_extrema(key, ky, n_layers * n_cols)
    pair_col = cells % n_cols
    birth = columns[pair_col]
    death = birth + (kmax / f - kmin / f)
    return cells // n_cols, pair_col, birth, death


def filter_pairs(pair_layer: np.ndarray, birth: np.ndarray, death: np.ndarray, n_layers: int,
                 params: DiagramParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """THOR's test-time filter on all slices' pairs: keep death − birth ≤ max_persistence (spec §4.3).

    Raises :class:`EmptyDiagram` naming the first slice that had pairs and lost all of them.
    """
    keep = (death - birth) <= params.max_persistence
    if keep.all():
        return pair_layer, birth, death
    before = np.bincount(pair_layer, minlength=n_layers)
    after = np.bincount(pair_layer[keep], minlength=n_layers)
    lost = np.flatnonzero((before > 0) & (after == 0))
    if lost.size:
        i = int(lost[0])
        raise EmptyDiagram(
            "test-time persistence filter removed every pair of a slice",
            slice=i, n_pairs=int(before[i]), max_persistence=params.max_persistence)
    return pair_layer[keep], birth[keep], death[keep]


def split_pairs(pair_layer: np.ndarray, birth: np.ndarray, death: np.ndarray, n_layers: int) -> list[np.ndarray]:
    """Group pairs sorted by slice into a list of ``n_layers`` (k_i, 2) arrays."""
    counts = np.bincount(pair_layer, minlength=n_layers)
    stacked = np.stack([birth, death], axis=1)
    return np.split(stacked, np.cumsum(counts)[:-1])


def _filter_one(d: np.ndarray, i: int, params: DiagramParams) -> np.ndarray:
    if d.shape[0] == 0:
        return d
    keep = (d[:, 1] - d[:, 0]) <= params.max_persistence
    if not keep.any():
        raise EmptyDiagram("test-time persistence filter removed every pair of a slice",
                           slice=i, n_pairs=int(d.shape[0]), max_persistence=params.max_persistence)
    return d[keep]


def ph0_diagrams(slices: Slices, params: DiagramParams, test_time: bool, n_keep: int) -> list[np.ndarray]:
    """``"ph0"`` diagrams of slices 0 … n_keep − 1 (every slice is computed and filtered at test time)."""
    order = np.argsort(slices.layer, kind="stable")
    counts = np.bincount(slices.layer, minlength=slices.n_layers)
    xy = np.split(np.stack([slices.x, slices.y], axis=1)[order], np.cumsum(counts)[:-1])
    n = slices.n_layers if test_time else n_keep
    diagrams = [ph0_diagram(xy[i], params.ph0_essential) for i in range(n)]
    if test_time:
        diagrams = [_filter_one(d, i, params) for i, d in enumerate(diagrams)]
    return diagrams[:n_keep]


def ph0_diagram(xy: np.ndarray, essential: str = "drop") -> np.ndarray:
    """0-dimensional Rips persistence of a planar point set (the ``"ph0"`` construction).

    Parameters
    ----------
    xy:
        (n, 2) float64 points (scaled units).
    essential:
        ``"drop"`` or ``"bbox_diagonal"`` (see the module docstring).

    Returns
    -------
    (k, 2) float64 pairs (0, death), deaths ascending: the Euclidean MST edge lengths of the distinct points
    (k = n_distinct − 1), plus the closed essential pair if requested.
    """
    from scipy.sparse.csgraph import minimum_spanning_tree

    pts = np.unique(np.asarray(xy, dtype=np.float64).reshape(-1, 2), axis=0)
    n = pts.shape[0]
    deaths = np.empty(0)
    if n >= 2:
        mst = None
        if n > _PH0_DENSE_MAX:
            graph = _delaunay_graph(pts)
            if graph is not None:
                mst = minimum_spanning_tree(graph)
                if mst.nnz != n - 1:  # not spanning (not expected for a valid triangulation): go dense
                    mst = None
        if mst is None:
            mst = minimum_spanning_tree(_dense_graph(pts))
        deaths = np.sort(mst.data)
    out = [np.column_stack([np.zeros_like(deaths), deaths])]
    if essential == "bbox_diagonal" and n >= 1:
        ext = pts.max(axis=0) - pts.min(axis=0)
        out.append(np.array([[0.0, float(np.hypot(ext[0], ext[1]))]]))
    return np.concatenate(out, axis=0)


def _dense_graph(pts: np.ndarray) -> np.ndarray:
    """Upper-triangular (n, n) Euclidean distances; distinct points, so every off-diagonal entry is an edge."""
    diff = pts[:, None, :] - pts[None, :, :]
    return np.triu(np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)))


def _delaunay_graph(pts: np.ndarray):
    """Sparse (n, n) graph of Delaunay edge lengths (it contains a Euclidean MST); None if degenerate."""
    from scipy.sparse import coo_matrix
    from scipy.spatial import Delaunay, QhullError

    try:
        tri = Delaunay(pts)
    except QhullError:
        return None  # collinear: fall back to the dense graph
    if tri.coplanar.size:
        return None  # some point left out of the triangulation: the graph would not span
    s = tri.simplices
    e = np.concatenate([s[:, [0, 1]], s[:, [1, 2]], s[:, [0, 2]]], axis=0)
    e.sort(axis=1)
    e = np.unique(e, axis=0)
    w = np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1)
    return coo_matrix((w, (e[:, 0], e[:, 1])), shape=(pts.shape[0], pts.shape[0])).tocsr()
