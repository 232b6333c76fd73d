"""The Mapper colour network of THOR2 (paper §III-A; spec §8.1, A1–A9): regions, edges, Δ and a 256³ lookup.

Build steps (each a pure function of :class:`ColorNetworkParams`):

1. Colours: the sRGB sub-grid ``round(linspace(0, 255, n))³`` (A1), CIELAB D65 (A2), lens (chroma, hue + ξ) (A3).
2. Cover: Kepler-Mapper's ``Cover(n_cubes=[3, 8], perc_overlap=[0.10, 0.25])`` fitted on the grid's lens (A4);
   cube index = i_chroma · n_hue + i_hue (kmapper's ``product`` order).
3. Clustering: per cube with >= ``min_samples`` points, sklearn DBSCAN on a sparse precomputed matrix of exact
   HyAB distances <= eps (A5). One raw node per DBSCAN cluster, members = grid indices.
4. Redundant vertices (A6): ``duplicates`` (kmapper's ``remove_duplicate_nodes``) by default.
5. Nerve: an edge per pair of nodes sharing a grid colour (kmapper ``GraphNerve(min_intersection=1)``), plus the
   cyclic edges between the first and last hue intervals (A7).
6. Mean colour per node in CIELAB (A9); edge weight = HyAB of the means; Δ = 1 / (1 + shortest path), 0 when
   disconnected, unit diagonal.
7. Membership of all 256³ colours (A8): by lens into cubes, then DBSCAN's border rule against the cube's grid
   colours (see :func:`thor2exp.color.membership.build_lut`), stored as a uint16 LUT of "membership-set ids" and
   a (n_sets, n_c) table of distinct region sets (set 0 = no region).

The artifact is a folder ``<cache>/<key>/`` with ``network.npz`` (arrays, no pickle) and ``meta.json``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
import time
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..config import params_to_dict
from ..errors import ConfigError, DatasetError
from ..hashing import stable_hash
from ..runinfo import atomic_write_text
from .lab import HUE_MODES, N_SRGB, d65_xy, hyab, lens, rgb_index, srgb_grid, srgb_to_lab

log = logging.getLogger(__name__)

#: Bump when the algorithm changes in a way that changes the artifact (part of the cache key).
ALGORITHM_VERSION = 1
FORMAT = "thor2exp.colornet"
FORMAT_VERSION = 1
REDUNDANT_MODES = ("none", "duplicates", "subsets")
EXTEND_RULES = ("core", "clustered")

#: ``progress(stage, done, total)``: optional callback for long build steps.
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class ColorNetworkParams:
    """Parameters of the Mapper colour network. Defaults are THOR2's values and the spec's proposals.

    grid_levels: sRGB levels per channel of the clustering sub-grid (spec A1; 32 -> 32,768 colours).
    eps: DBSCAN radius in HyAB units; ``None`` = ``eps_factor`` × the grid's largest 1-NN HyAB spacing (A5),
        which keeps every cube's slice of the gamut connected (≈ 6.06 for n = 32, ≈ 10.5 for n = 16).
    eps_factor: the factor of the automatic eps (A5: 1.1).
    min_samples: DBSCAN min_samples, counting the point itself (A5: 3, Kepler-Mapper's default). Kepler-Mapper
        also skips cubes with fewer points than this.
    n_cubes: intervals of the (chroma, hue) lens (THOR2: 3 and 8).
    perc_overlap: gains g1, g2 of the cover (THOR2: 10 % and 25 %), each in [0, 1).
    xi: hue offset ξ in radians (THOR2: π/8).
    hue_mode: ``"atan2"`` ((atan2(b*, a*) + ξ) mod 2π, A3) or ``"arctan"`` (the paper's literal ξ + arctan(b*/a*)).
    redundant: ``"duplicates"`` (remove nodes with identical member sets, kmapper), ``"subsets"`` (also remove
        nodes whose members are a strict subset of another node's; their colours go to the smallest superset)
        or ``"none"``.
    cyclic_edges: add the A7 edges between the first and last hue intervals.
    extend_rule: how a colour that is not a grid colour joins a cube's cluster (A8): ``"core"`` = the cluster of
        its HyAB-nearest *core* grid colour of that cube, if within eps (DBSCAN's border-point rule);
        ``"clustered"`` = the cluster of its nearest clustered (core or border) grid colour within eps.
        Grid colours always keep exactly their Mapper clusters.
    """

    grid_levels: int = 32
    eps: float | None = None
    eps_factor: float = 1.1
    min_samples: int = 3
    n_cubes: tuple[int, int] = (3, 8)
    perc_overlap: tuple[float, float] = (0.10, 0.25)
    xi: float = math.pi / 8
    hue_mode: str = "atan2"
    redundant: str = "duplicates"
    cyclic_edges: bool = True
    extend_rule: str = "core"

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"colornet.{name}={getattr(self, name)!r}: {why}")

        if isinstance(self.grid_levels, bool) or not isinstance(self.grid_levels, (int, np.integer)) \
                or not 2 <= self.grid_levels <= 256:
            raise bad("grid_levels", "must be an integer in [2, 256] (spec A1 default 32)")
        if self.eps is not None and (not isinstance(self.eps, (int, float)) or isinstance(self.eps, bool)
                                     or not math.isfinite(self.eps) or self.eps <= 0):
            raise bad("eps", "must be a positive number (HyAB units) or null for the automatic value (spec A5)")
        if not isinstance(self.eps_factor, (int, float)) or not math.isfinite(self.eps_factor) \
                or self.eps_factor <= 0:
            raise bad("eps_factor", "must be a positive number (spec A5 default 1.1)")
        if isinstance(self.min_samples, bool) or not isinstance(self.min_samples, (int, np.integer)) \
                or self.min_samples < 1:
            raise bad("min_samples", "must be an integer >= 1 (spec A5 default 3)")
        if len(self.n_cubes) != 2 or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1
                                         for n in self.n_cubes):
            raise bad("n_cubes", "must be two integers >= 1: (chroma intervals, hue intervals), e.g. [3, 8]")
        if len(self.perc_overlap) != 2 or any(not isinstance(g, (int, float)) or not 0 <= g < 1
                                              for g in self.perc_overlap):
            raise bad("perc_overlap", "must be two fractions in [0, 1), e.g. [0.10, 0.25]")
        if not isinstance(self.xi, (int, float)) or not math.isfinite(self.xi):
            raise bad("xi", "must be a finite angle in radians (THOR2: pi/8 = 0.39269908169872414)")
        if self.hue_mode not in HUE_MODES:
            raise bad("hue_mode", f"must be one of {list(HUE_MODES)}")
        if self.redundant not in REDUNDANT_MODES:
            raise bad("redundant", f"must be one of {list(REDUNDANT_MODES)}")
        if not isinstance(self.cyclic_edges, bool):
            raise bad("cyclic_edges", "must be true or false")
        if self.extend_rule not in EXTEND_RULES:
            raise bad("extend_rule", f"must be one of {list(EXTEND_RULES)}")


def params_key(params: ColorNetworkParams) -> str:
    """Cache / artifact key: a stable hash of the stage name, algorithm version and parameters."""
    return stable_hash("colornet", ALGORITHM_VERSION, params)


def default_cache_dir() -> Path:
    """The default cache folder, ``outputs/colornet`` relative to the working directory."""
    return Path("outputs") / "colornet"


# --------------------------------------------------------------------------------------------------------------
# Build steps (pure functions)
# --------------------------------------------------------------------------------------------------------------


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


def lab_to_srgb_uint8(lab: np.ndarray) -> np.ndarray:
    """(N, 3) CIELAB (D65) -> (N, 3) uint8 sRGB, clipped to the gamut and rounded (for drawing)."""
    from .lab import _colour

    colour = _colour()
    if lab.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    rgb = colour.XYZ_to_sRGB(colour.Lab_to_XYZ(np.asarray(lab, dtype=np.float64), d65_xy()))
    return np.clip(np.rint(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------------------------
# The network object
# --------------------------------------------------------------------------------------------------------------

_ARRAYS = ("eps", "cover_centers", "cover_radius", "cover_bounds", "node_ptr", "node_members", "node_cubes",
           "mean_lab", "mean_rgb", "edges", "edge_kind", "edge_weight", "delta", "lut", "set_table")


class ColorNetwork:
    """A built (or loaded) Mapper colour network. Construct with :meth:`build`, :meth:`load` or
    :func:`get_or_build`; treat the arrays as read-only.

    Attributes (n_c = number of regions, n_sets = number of distinct region sets):

    * ``params`` (:class:`ColorNetworkParams`), ``key`` (str), ``eps`` (resolved DBSCAN radius, HyAB units).
    * ``delta``: (n_c, n_c) float64 Δ; ``mean_lab``: (n_c, 3) float64; ``mean_rgb``: (n_c, 3) uint8.
    * ``edges``: (n_e, 2) intp (u < v); ``edge_kind``: (n_e,) uint8 (0 nerve, 1 cyclic); ``edge_weight``:
      (n_e,) float64 HyAB between the mean colours.
    * ``members(i)``: grid indices of node i; ``grid_rgb``: (n³, 3) uint8.
    * ``lut``: (256³,) uint16 membership-set id per colour (index ``(r << 16) | (g << 8) | b``);
      ``set_table``: (n_sets, n_c) bool; ``set_phi``: (n_sets, n_c) float64 (rows sum to 1, row 0 all zero).
    * ``coverage``: fraction of the 256³ colours in >= 1 region.
    """

    def __init__(self, params: ColorNetworkParams, arrays: dict[str, np.ndarray], meta: dict[str, Any]):
        self._params = params
        self._a = arrays
        self._meta = meta
        table = arrays["set_table"]
        counts = table.sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            self._set_phi = np.where(counts[:, None] > 0, table / np.maximum(counts, 1)[:, None], 0.0)
        self._set_phi.setflags(write=False)
        set_counts = np.asarray(meta["set_counts"], dtype=np.int64)
        self._coverage = float(set_counts[counts > 0].sum() / N_SRGB)

    # ---- construction ----------------------------------------------------------------------------------------
    @classmethod
    def build(cls, params: ColorNetworkParams | None = None, progress: Progress | None = None,
              workers: int = 1) -> "ColorNetwork":
        """Build the network and its 256³ lookup from ``params`` (deterministic; ``workers`` only sets the k-d
        tree threads). The defaults take ~10-25 s on 2 (shared) cores, an 8³ grid ~4 s; ~1 GB peak memory.
        ``progress(stage, done, total)`` is called during the clustering and the membership steps."""
        from .membership import MembershipModel, build_lut

        params = params or ColorNetworkParams()
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        last = [t0]

        def lap(name: str) -> None:
            now = time.perf_counter()
            timings[name] = now - last[0]
            last[0] = now

        grid = srgb_grid(params.grid_levels)
        grid_lab = srgb_to_lab(grid)
        grid_lens = lens(grid_lab, params.xi, params.hue_mode)
        if params.eps is None:
            from .search import max_nn_hyab

            spacing = max_nn_hyab(grid_lab, workers=workers)
            eps = params.eps_factor * spacing
        else:
            spacing = None
            eps = float(params.eps)
        log.info("colornet: grid %d^3 = %d colours, eps = %.4f", params.grid_levels, grid.shape[0], eps)
        lap("grid_lab_eps")
        cover = fit_cover(grid_lens, params)
        in_cube = cover.contains(grid_lens)
        lap("cover")
        clusters = cluster_cover(grid_lab, in_cube, eps, params.min_samples, progress)
        lap("dbscan")
        nodes = make_nodes(clusters, grid.shape[0], params.redundant)
        n_c = len(nodes.members)
        if n_c == 0:
            raise ConfigError(f"colornet: no colour region found (eps={eps:.4g}, min_samples={params.min_samples});"
                              " increase eps or lower min_samples")
        e_nerve = nerve_edges(nodes.members, grid.shape[0])
        e_cyc = cyclic_edges(nodes, grid_lab, cover, eps, e_nerve) if params.cyclic_edges \
            else np.zeros((0, 2), dtype=np.intp)
        edges = np.concatenate([e_nerve, e_cyc]).astype(np.intp)
        kind = np.concatenate([np.zeros(len(e_nerve), np.uint8), np.ones(len(e_cyc), np.uint8)])
        order = np.lexsort((edges[:, 1], edges[:, 0])) if len(edges) else np.zeros(0, dtype=np.intp)
        edges, kind = edges[order].reshape(-1, 2), kind[order]
        mean_lab = np.stack([grid_lab[m].mean(axis=0) for m in nodes.members])
        weights = hyab(mean_lab[edges[:, 0]], mean_lab[edges[:, 1]]) if len(edges) else np.zeros(0)
        delta = similarity_matrix(n_c, edges, weights)
        lap("nerve_delta")
        log.info("colornet: %d regions, %d edges (%d cyclic); building the 256^3 membership", n_c, len(edges),
                 len(e_cyc))
        model = MembershipModel(params, cover, clusters, nodes, grid_lab, eps, workers=workers)
        lut, set_table, set_counts = build_lut(model, grid, nodes, progress=progress)
        lap("membership")
        sizes = np.array([m.size for m in nodes.members], dtype=np.int64)
        arrays = {
            "eps": np.array(eps, dtype=np.float64),
            "cover_centers": cover.centers, "cover_radius": cover.radius, "cover_bounds": cover.bounds,
            "node_ptr": np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
            "node_members": np.concatenate(nodes.members).astype(np.int32),
            "node_cubes": nodes.cubes,
            "mean_lab": mean_lab, "mean_rgb": lab_to_srgb_uint8(mean_lab),
            "edges": edges.astype(np.int32), "edge_kind": kind, "edge_weight": weights.astype(np.float64),
            "delta": delta, "lut": lut, "set_table": set_table,
        }
        seconds = time.perf_counter() - t0
        meta = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "algorithm_version": ALGORITHM_VERSION,
            "key": params_key(params), "params": params_to_dict(params), "eps": eps,
            "grid_max_nn_hyab": spacing, "n_regions": n_c, "n_edges": int(len(edges)),
            "n_cyclic_edges": int(kind.sum()), "n_raw_clusters": int(nodes.raw_to_node.size),
            "n_sets": int(set_table.shape[0]), "set_counts": [int(x) for x in set_counts],
            "n_grid": int(grid.shape[0]),
            "n_grid_clustered": int(np.unique(np.concatenate(nodes.members)).size),
            "build_seconds": seconds, "build_timings": timings,
        }
        net = cls(params, arrays, meta)
        meta["coverage"] = net.coverage
        log.info("colornet: coverage %.4f%% of 256^3, %d membership sets, %.1f s", 100 * net.coverage,
                 set_table.shape[0], seconds)
        return net

    # ---- persistence -----------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write ``network.npz`` + ``meta.json`` into the folder ``path`` atomically (a temporary sibling folder
        renamed into place; an existing folder is replaced). Returns ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
        try:
            np.savez_compressed(tmp / "network.npz", **self._a)
            meta = dict(self._meta, complete=True)
            atomic_write_text(tmp / "meta.json", json.dumps(meta, indent=1, sort_keys=True))
            old = None
            if path.exists():
                old = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".old"))
                os.replace(path, old / "x")
            os.replace(tmp, path)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ColorNetwork":
        """Load a folder written by :meth:`save`. Raises :class:`DatasetError` naming the file when it is
        missing, incomplete, corrupt or of another format version (rebuild it with ``get_or_build``)."""
        path = Path(path)
        meta_path, npz_path = path / "meta.json", path / "network.npz"
        for p in (meta_path, npz_path):
            if not p.is_file():
                raise DatasetError(p, "missing; expected a colour network folder written by ColorNetwork.save")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as e:
            raise DatasetError(meta_path, f"unreadable JSON ({e}); {REBUILD_HINT}") from e
        if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION or not meta.get("complete"):
            raise DatasetError(meta_path, f"not a complete {FORMAT} v{FORMAT_VERSION} artifact; "
                                          f"{REBUILD_HINT}")
        try:
            params = _params_from_dict(meta["params"])
        except (KeyError, TypeError, ConfigError) as e:
            raise DatasetError(meta_path, f"bad 'params' ({e}); {REBUILD_HINT}") from e
        try:
            with np.load(npz_path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in _ARRAYS}
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise DatasetError(npz_path, f"corrupt or incomplete ({e}); {REBUILD_HINT}") from e
        if arrays["lut"].shape != (N_SRGB,) or arrays["set_table"].shape[1] != arrays["delta"].shape[0]:
            raise DatasetError(npz_path, f"inconsistent array shapes; {REBUILD_HINT}")
        return cls(params, arrays, meta)

    # ---- properties ------------------------------------------------------------------------------------------
    @property
    def params(self) -> ColorNetworkParams:
        return self._params

    @property
    def key(self) -> str:
        return params_key(self._params)

    @property
    def meta(self) -> dict[str, Any]:
        """Summary metadata (counts, eps, coverage, build seconds) as written to ``meta.json``."""
        return dict(self._meta)

    @property
    def eps(self) -> float:
        return float(self._a["eps"])

    @property
    def n_regions(self) -> int:
        return int(self._a["delta"].shape[0])

    @property
    def delta(self) -> np.ndarray:
        return self._a["delta"]

    @property
    def mean_lab(self) -> np.ndarray:
        return self._a["mean_lab"]

    @property
    def mean_rgb(self) -> np.ndarray:
        return self._a["mean_rgb"]

    @property
    def edges(self) -> np.ndarray:
        return self._a["edges"].astype(np.intp)

    @property
    def edge_kind(self) -> np.ndarray:
        return self._a["edge_kind"]

    @property
    def edge_weight(self) -> np.ndarray:
        return self._a["edge_weight"]

    @property
    def node_cubes(self) -> np.ndarray:
        return self._a["node_cubes"]

    @property
    def cover(self) -> Cover:
        return Cover(centers=self._a["cover_centers"], radius=self._a["cover_radius"],
                     bounds=self._a["cover_bounds"], grid_shape=tuple(int(n) for n in self._params.n_cubes))

    @property
    def grid_rgb(self) -> np.ndarray:
        return srgb_grid(self._params.grid_levels)

    def members(self, node: int) -> np.ndarray:
        """Grid indices (into :attr:`grid_rgb`) of the colours of node ``node``."""
        ptr = self._a["node_ptr"]
        return self._a["node_members"][ptr[node]:ptr[node + 1]].astype(np.intp)

    @property
    def lut(self) -> np.ndarray:
        return self._a["lut"]

    @property
    def set_table(self) -> np.ndarray:
        return self._a["set_table"]

    @property
    def set_phi(self) -> np.ndarray:
        return self._set_phi

    @property
    def coverage(self) -> float:
        return self._coverage

    # ---- queries ---------------------------------------------------------------------------------------------
    def set_ids(self, rgb: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 sRGB -> (N,) uint16 membership-set ids (0 = in no region). ``phi == set_phi[set_ids]``."""
        return np.take(self._a["lut"], rgb_index(rgb))

    def membership(self, rgb: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 sRGB -> (N, n_c) bool: 1[ω ∈ X^λ] of THOR2 eq. 4 (spec A8)."""
        return np.take(self._a["set_table"], self.set_ids(rgb), axis=0)  # take: ~3x faster than fancy indexing

    def phi(self, rgb: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 sRGB -> (N, n_c) float64: each row spreads unit mass 1/count over the colour's regions
        (the per-point term of THOR2's φ); a zero row for a colour in no region (0/0 := 0, spec A8)."""
        return np.take(self._set_phi, self.set_ids(rgb), axis=0)

    def summary(self) -> dict[str, Any]:
        """Plain-JSON summary: key, regions, edges, coverage, eps, sets, build seconds."""
        m = self._meta
        return {"key": self.key, "n_regions": self.n_regions, "n_edges": int(len(self._a["edges"])),
                "n_cyclic_edges": int(self._a["edge_kind"].sum()), "coverage": self.coverage, "eps": self.eps,
                "n_sets": int(self._a["set_table"].shape[0]), "n_raw_clusters": m.get("n_raw_clusters"),
                "n_grid": m.get("n_grid"), "n_grid_clustered": m.get("n_grid_clustered"),
                "build_seconds": m.get("build_seconds"), "params": params_to_dict(self._params)}

    def __repr__(self) -> str:
        return (f"ColorNetwork(key={self.key}, n_regions={self.n_regions}, edges={len(self._a['edges'])}, "
                f"coverage={self.coverage:.4f})")


#: What :meth:`ColorNetwork.load` suggests for a broken artifact (``get_or_build`` rebuilds it without asking).
REBUILD_HINT = "delete the folder to rebuild it (thor2-colornet or get_or_build rebuilds a missing one)"


def _params_from_dict(d: dict[str, Any]) -> ColorNetworkParams:
    from ..config import build_params

    return build_params(ColorNetworkParams, d, "colornet")


def get_or_build(params: ColorNetworkParams | None = None, cache_dir: str | os.PathLike | None = None,
                 progress: Progress | None = None, workers: int = 1) -> ColorNetwork:
    """Load ``<cache_dir>/<key>/`` if complete, else build and save it there (``cache_dir`` defaults to
    :func:`default_cache_dir`). A corrupt or mismatching entry is rebuilt with a warning."""
    params = params or ColorNetworkParams()
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = params_key(params)
    path = cache_dir / key
    if path.exists():
        try:
            net = ColorNetwork.load(path)
            if net.key == key and net.params == params:
                return net
            warnings.warn(f"{path}: cached colour network has key {net.key}, expected {key}; rebuilding it")
        except DatasetError as e:  # get_or_build rebuilds it itself: the load hint would contradict that
            warnings.warn(f"{e.path}: {e.problem.replace('; ' + REBUILD_HINT, '')}; rebuilding it")
    net = ColorNetwork.build(params, progress=progress, workers=workers)
    try:
        net.save(path)
    except OSError:
        # another process may have finished the same entry in the meantime: fine if it is complete
        if not (path / "meta.json").is_file():
            raise
    return net


__all__ = ["ColorNetwork", "ColorNetworkParams", "Cover", "default_cache_dir", "get_or_build", "params_key",
           "fit_cover", "cluster_cube", "make_nodes", "nerve_edges", "cyclic_edges", "similarity_matrix",
           "lab_to_srgb_uint8"]
