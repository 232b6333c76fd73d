"""The build steps of the Mapper colour network (THOR2 §III-A; spec A4–A7, A9), each a pure function.

Cover of the (chroma, hue) lens (:func:`fit_cover`, A4), DBSCAN per cube on exact HyAB distances
(:func:`cluster_cube`, :func:`cluster_cover`, A5), redundant-node removal (:func:`make_nodes`, A6), the nerve and
the cyclic edges (:func:`nerve_edges`, :func:`cyclic_edges`, A7) and the similarity matrix Δ
(:func:`similarity_matrix`, A9). :meth:`thor2exp.color.network.ColorNetwork.build` runs them in order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import ColorNetworkParams, Progress

__all__ = ["Cover", "CubeClusters", "Nodes", "fit_cover", "cluster_cube", "cluster_cover", "make_nodes",
           "nerve_edges", "cyclic_edges", "similarity_matrix"]


@dataclass(frozen=True)
class Cover:
    """A fitted Kepler-Mapper cover of the 2-D lens (spec A4).

    centers: (n_cubes_total, 2) float64 cube centres in kmapper order (chroma-major).
    radius: (2,) float64 half-widths; a lens value v is in cube c iff ``centers[c] - radius <= v <= centers[c] +
        radius`` in both dimensions (closed).
    bounds: (2, 2) float64 [[min chroma, min hue], [max chroma, max hue]] of the lens over the grid.
    grid_shape: (n_chroma, n_hue).
    """

    centers: np.ndarray
    radius: np.ndarray
    bounds: np.ndarray
    grid_shape: tuple[int, int]

    @property
    def n_total(self) -> int:
        return int(self.centers.shape[0])

    def cube_index(self, c: int) -> tuple[int, int]:
        """(chroma interval, hue interval) of cube ``c``."""
        return divmod(int(c), self.grid_shape[1])

    def interval_masks(self, lens_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) lens values -> ((n_chroma, N) bool, (n_hue, N) bool): membership in each closed interval.
        Cube c = (i, j) contains a value iff both ``[0][i]`` and ``[1][j]`` hold (kmapper's rule)."""
        lens_values = np.asarray(lens_values, dtype=np.float64)
        lo = self.centers - self.radius
        hi = self.centers + self.radius
        nc, nh = self.grid_shape
        ch = np.ascontiguousarray(lens_values[:, 0])
        hu = np.ascontiguousarray(lens_values[:, 1])
        in_c = np.stack([(ch >= lo[i * nh, 0]) & (ch <= hi[i * nh, 0]) for i in range(nc)])
        in_h = np.stack([(hu >= lo[j, 1]) & (hu <= hi[j, 1]) for j in range(nh)])
        return in_c, in_h

    def contains(self, lens_values: np.ndarray) -> np.ndarray:
        """(N, 2) lens values -> (N, n_cubes_total) bool cube membership (kmapper ``transform_single`` rule)."""
        in_c, in_h = self.interval_masks(lens_values)
        nc, nh = self.grid_shape
        return (in_c[:, None, :] & in_h[None, :, :]).reshape(nc * nh, -1).T


def fit_cover(grid_lens: np.ndarray, params: ColorNetworkParams) -> Cover:
    """Fit kmapper's ``Cover(n_cubes, perc_overlap)`` on the (N, 2) grid lens (spec A4); bounds = lens min/max."""
    from kmapper import Cover as KmCover

    km = KmCover(n_cubes=list(params.n_cubes), perc_overlap=list(params.perc_overlap))
    ids = np.arange(grid_lens.shape[0], dtype=np.float64)
    centers = np.asarray(km.fit(np.c_[ids, grid_lens]), dtype=np.float64)
    bounds = np.stack([np.asarray(km.bounds_[0], dtype=np.float64), np.asarray(km.bounds_[1], dtype=np.float64)])
    cover = Cover(centers=centers, radius=np.asarray(km.radius_, dtype=np.float64), bounds=bounds,
                  grid_shape=(int(params.n_cubes[0]), int(params.n_cubes[1])))
    # the per-dimension factorisation in Cover.contains relies on kmapper's product order; check it
    nc, nh = cover.grid_shape
    cc = centers.reshape(nc, nh, 2)
    if not (np.all(cc[:, :, 0] == cc[:, :1, 0]) and np.all(cc[:, :, 1] == cc[:1, :, 1])):
        raise RuntimeError("kmapper Cover centres are not in chroma-major product order; update fit_cover")
    return cover


@dataclass(frozen=True)
class CubeClusters:
    """DBSCAN result of one cube. ``points``: (m,) grid indices in the cube (ascending); ``labels``: (m,) int
    DBSCAN labels (-1 noise; all -1 when the cube had fewer than min_samples points); ``core``: (m,) bool."""

    points: np.ndarray
    labels: np.ndarray
    core: np.ndarray


def cluster_cube(lab: np.ndarray, eps: float, min_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """DBSCAN with the exact HyAB metric on (m, 3) CIELAB points (spec A5).

    The HyAB matrix is passed to sklearn as a sparse precomputed graph holding exactly the pairs with
    HyAB <= eps (found by a Euclidean radius search, valid since Euclidean <= HyAB); DBSCAN's result depends
    only on those neighbourhoods, so it equals DBSCAN on the dense HyAB matrix. Returns (labels (m,) intp,
    core (m,) bool).
    """
    import scipy.sparse as sp
    from sklearn.cluster import DBSCAN
    from sklearn.neighbors import sort_graph_by_row_values

    from .search import hyab_radius_pairs

    m = lab.shape[0]
    i, j, d = hyab_radius_pairs(lab, eps)
    rows = np.concatenate([i, j])
    cols = np.concatenate([j, i])
    graph = sp.csr_matrix((np.concatenate([d, d]), (rows, cols)), shape=(m, m))
    graph = sort_graph_by_row_values(graph, warn_when_not_sorted=False)
    db = DBSCAN(eps=eps, min_samples=min_samples, metric="precomputed").fit(graph)
    core = np.zeros(m, dtype=bool)
    core[db.core_sample_indices_] = True
    return db.labels_.astype(np.intp), core


def cluster_cover(grid_lab: np.ndarray, in_cube: np.ndarray, eps: float, min_samples: int,
                  progress: Progress | None = None) -> list[CubeClusters]:
    """Run :func:`cluster_cube` on every cube (kmapper: cubes with < min_samples points are not clustered)."""
    out = []
    n_total = in_cube.shape[1]
    for c in range(n_total):
        pts = np.flatnonzero(in_cube[:, c])
        if pts.size >= min_samples and pts.size > 0:
            labels, core = cluster_cube(grid_lab[pts], eps, min_samples)
        else:
            labels, core = np.full(pts.size, -1, dtype=np.intp), np.zeros(pts.size, dtype=bool)
        out.append(CubeClusters(points=pts, labels=labels, core=core))
        if progress is not None:
            progress("cluster", c + 1, n_total)
    return out


@dataclass(frozen=True)
class Nodes:
    """Final vertices of the network.

    members: list of n_c (k,) intp arrays of grid indices (ascending).
    cubes: (n_c, n_cubes_total) bool, the cubes whose clusters produced the node (several after merging).
    raw_to_node: (n_raw,) intp final node per raw DBSCAN cluster (raw order = cube, then label).
    raw_cube, raw_label: (n_raw,) intp.
    """

    members: list[np.ndarray]
    cubes: np.ndarray
    raw_to_node: np.ndarray
    raw_cube: np.ndarray
    raw_label: np.ndarray


def make_nodes(clusters: list[CubeClusters], n_grid: int, redundant: str) -> Nodes:
    """Collect DBSCAN clusters as raw nodes and remove redundant ones (spec A6). Node order: first occurrence."""
    raw_members, raw_cube, raw_label = [], [], []
    for c, cc in enumerate(clusters):
        for lab_ in np.unique(cc.labels[cc.labels >= 0]):
            raw_members.append(cc.points[cc.labels == lab_])
            raw_cube.append(c)
            raw_label.append(int(lab_))
    n_raw = len(raw_members)
    raw_to_node = np.full(n_raw, -1, dtype=np.intp)
    members: list[np.ndarray] = []
    if redundant == "none":
        members = list(raw_members)
        raw_to_node[:] = np.arange(n_raw)
    else:
        seen: dict[bytes, int] = {}
        for r, mem in enumerate(raw_members):
            key = mem.astype(np.int64).tobytes()
            if key not in seen:
                seen[key] = len(members)
                members.append(mem)
            raw_to_node[r] = seen[key]
    if redundant == "subsets" and members:
        inc = _incidence(members, n_grid)
        sizes = np.array([m.size for m in members])
        overlap = (inc @ inc.T).tocoo()
        # i is a strict subset of j iff |i ∩ j| == |i| < |j|
        sub = (overlap.data == sizes[overlap.row]) & (sizes[overlap.col] > sizes[overlap.row])
        parent = np.full(len(members), -1, dtype=np.intp)
        for i_, j_ in sorted(zip(overlap.row[sub], overlap.col[sub]), key=lambda t: (t[0], sizes[t[1]], t[1])):
            if parent[i_] < 0:
                parent[i_] = j_  # the smallest superset (ties: lowest index)
        # follow chains to a maximal node
        root = np.arange(len(members))
        for i_ in range(len(members)):
            r_ = i_
            while parent[r_] >= 0:
                r_ = parent[r_]
            root[i_] = r_
        keep = np.flatnonzero(parent < 0)
        new_id = np.full(len(members), -1, dtype=np.intp)
        new_id[keep] = np.arange(keep.size)
        members = [members[k] for k in keep]
        raw_to_node = new_id[root[raw_to_node]]
    n_c = len(members)
    cubes = np.zeros((n_c, len(clusters)), dtype=bool)
    cubes[raw_to_node, np.asarray(raw_cube, dtype=np.intp)] = True
    return Nodes(members=members, cubes=cubes, raw_to_node=raw_to_node,
                 raw_cube=np.asarray(raw_cube, dtype=np.intp), raw_label=np.asarray(raw_label, dtype=np.intp))


def _incidence(members: list[np.ndarray], n_grid: int):
    import scipy.sparse as sp

    rows = np.concatenate([np.full(m.size, i, dtype=np.intp) for i, m in enumerate(members)]) if members \
        else np.zeros(0, dtype=np.intp)
    cols = np.concatenate(members) if members else np.zeros(0, dtype=np.intp)
    return sp.csr_matrix((np.ones(rows.size, dtype=np.int32), (rows, cols)), shape=(len(members), n_grid))


def nerve_edges(members: list[np.ndarray], n_grid: int) -> np.ndarray:
    """1-skeleton of the nerve: (n_e, 2) intp pairs (u < v) of nodes sharing >= 1 grid colour, sorted."""
    if len(members) < 2:
        return np.zeros((0, 2), dtype=np.intp)
    inc = _incidence(members, n_grid)
    co = (inc @ inc.T).tocoo()
    sel = co.row < co.col
    e = np.stack([co.row[sel], co.col[sel]], axis=1).astype(np.intp)
    return e[np.lexsort((e[:, 1], e[:, 0]))] if e.size else np.zeros((0, 2), dtype=np.intp)


def cyclic_edges(nodes: Nodes, grid_lab: np.ndarray, cover: Cover, eps: float,
                 existing: np.ndarray) -> np.ndarray:
    """Spec A7: edges u–v with u from the first and v from the last hue interval, chroma intervals differing by
    <= 1, and min HyAB between their member colours <= eps; excluding pairs already in ``existing``.
    Returns (n, 2) intp (u < v), sorted."""
    from scipy.spatial import cKDTree

    from .search import nearest_hyab

    nc, nh = cover.grid_shape
    if nh < 2:
        return np.zeros((0, 2), dtype=np.intp)
    have = {(int(a), int(b)) for a, b in existing}
    cube_c = np.arange(cover.n_total) // nh
    cube_h = np.arange(cover.n_total) % nh
    first = [u for u in range(len(nodes.members)) if nodes.cubes[u, cube_h == 0].any()]
    last = [v for v in range(len(nodes.members)) if nodes.cubes[v, cube_h == nh - 1].any()]
    trees: dict[int, cKDTree] = {}
    out = set()
    for u in first:
        cu = set(cube_c[nodes.cubes[u] & (cube_h == 0)].tolist())
        for v in last:
            if u == v:
                continue
            a, b = min(u, v), max(u, v)
            if (a, b) in have or (a, b) in out:
                continue
            cv = set(cube_c[nodes.cubes[v] & (cube_h == nh - 1)].tolist())
            if not any(abs(x - y) <= 1 for x in cu for y in cv):
                continue
            if v not in trees:
                trees[v] = cKDTree(grid_lab[nodes.members[v]])
            d, _ = nearest_hyab(grid_lab[nodes.members[v]], grid_lab[nodes.members[u]], max_dist=eps,
                                tree=trees[v])
            if np.isfinite(d).any():
                out.add((a, b))
    e = np.array(sorted(out), dtype=np.intp).reshape(-1, 2)
    return e


def similarity_matrix(n_c: int, edges: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Δ (THOR2 eq. 3, spec A9): δ_ij = 1 / (1 + l_ij), l_ij = minimum path weight (Dijkstra), 0 when i and j
    are disconnected, δ_ii = 1. ``edges``: (n_e, 2), ``weights``: (n_e,) >= 0. Returns (n_c, n_c) float64,
    exactly symmetric."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import shortest_path

    if n_c == 0:
        return np.zeros((0, 0), dtype=np.float64)
    w = sp.csr_matrix((np.asarray(weights, dtype=np.float64), (edges[:, 0], edges[:, 1])), shape=(n_c, n_c))
    dist = shortest_path(w, method="D", directed=False)
    dist = np.minimum(dist, dist.T)  # exact symmetry regardless of summation order
    with np.errstate(divide="ignore"):
        delta = np.where(np.isfinite(dist), 1.0 / (1.0 + dist), 0.0)
    np.fill_diagonal(delta, 1.0)
    return delta
