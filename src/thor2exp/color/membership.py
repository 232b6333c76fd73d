"""Membership 1[ω ∈ X^λ] of every 8-bit sRGB colour in the Mapper colour regions (spec A8).

The Mapper is clustered on a sub-grid (A1); every other colour follows Mapper's own rules:

1. ω lies in the cubes whose closed interval box contains its lens value f_l(ω) (kmapper's rule, as for the
   grid).
2. In each such cube, ω joins a cluster by DBSCAN's border-point rule: it takes the cluster of its HyAB-nearest
   *core* grid colour of that cube, if that colour is within eps (``extend_rule="core"``; ``"clustered"``:
   the nearest core-or-border grid colour). Ties at equal HyAB go to the lowest grid index.
3. ω's regions are the final nodes of those clusters (after redundant-vertex removal), as a set.

Grid colours keep exactly the regions Mapper gave them (DBSCAN labels border points by visiting order, which
a nearest-neighbour rule cannot reproduce).

Speed without approximation: the RGB cube is walked as an octree of aligned blocks (side 16, 8, 4, 2, then
single colours). For a block with centre colour c, a rigorous bound ρ on the HyAB distance between Lab(c) and
the Lab of any colour of the block is computed from bounds on the Jacobian of sRGB -> CIELAB over the block
(:func:`block_bounds`). The triangle inequality then decides a whole block for a cube when it is certain:
its lens box lies outside the cube, or inside it and either no reference colour can be within eps
(d1 − ρ > eps) or every colour's nearest reference belongs to one node and is within eps
(d1 + ρ <= eps and d2 − ρ > d1 + ρ, d1 <= d2 being the distances from Lab(c) to the two nearest nodes'
reference sets). Undecided blocks are split; single colours left at the end are decided exactly with
:func:`thor2exp.color.search.nearest_hyab` on their colour-science Lab values. All certificates carry a slack
(``CERT_TOL``) far above float64 rounding, so the table equals the colour-by-colour evaluation
(:func:`colour_sets`, checked in the tests).

Output: a uint16 lookup of a "membership-set id" per colour (index ``(r << 16) | (g << 8) | b``) plus the
(n_sets, n_c) bool table of distinct region sets; set 0 is the empty set (a colour in no region).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ConfigError
from .lab import N_SRGB, linear_to_lab, lens, rgb_index, srgb_float_decode, srgb_tables, srgb_to_lab
from .search import nearest_hyab

if TYPE_CHECKING:  # pragma: no cover
    from .mapper import Cover, CubeClusters, Nodes
    from .params import ColorNetworkParams, Progress

MAX_SETS = 1 << 16


def unique_masks(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct region bitmasks. ``words``: (W, M) uint64, bit ``λ % 64`` of word ``λ // 64`` = region λ.

    Returns ``(uniq (W, u) uint64, inverse (M,) intp)`` with ``uniq[:, inverse] == words``. One word: a 1-D
    ``np.unique``; several: ``np.unique`` on a fixed-width byte view of each column.
    """
    w, m = words.shape
    if w == 1:
        uniq, inverse = np.unique(words[0], return_inverse=True)
        return uniq[None, :], inverse.ravel()
    cols = np.ascontiguousarray(words.T)
    view = cols.view(np.dtype((np.void, 8 * w))).ravel()
    _, first, inverse = np.unique(view, return_index=True, return_inverse=True)
    return cols[first].T.copy(), inverse.ravel()


def mask_nodes(word_col: np.ndarray) -> tuple[int, ...]:
    """Region ids set in one bitmask column (W,) uint64, ascending."""
    out = []
    for wi, word in enumerate(word_col.tolist()):
        while word:
            low = word & -word
            out.append(wi * 64 + low.bit_length() - 1)
            word ^= low
    return tuple(out)



#: Relative and absolute slack of every block certificate (HyAB units / radians), far above float64 rounding.
CERT_REL = 1e-7
CERT_TOL = 1e-7
#: Octree block sides, coarse to fine; what is undecided after the last is decided colour by colour.
BLOCK_SIDES = (16, 8, 4, 2)
_EPS_CIE = 216.0 / 24389.0
_KAPPA_CIE = 24389.0 / 27.0


class _CubeRefs:
    """Reference grid colours of one cube for the border rule: all of them (one tree) and per node."""

    def __init__(self, ref_lab: np.ndarray, ref_node: np.ndarray):
        self.lab = ref_lab
        self.node = ref_node
        self.tree = cKDTree(ref_lab)
        self.groups = []
        for nd in np.unique(ref_node):
            sel = ref_node == nd
            self.groups.append((int(nd), ref_lab[sel], cKDTree(ref_lab[sel])))
        self.group_node = np.array([g[0] for g in self.groups], dtype=np.int32)


class MembershipModel:
    """Everything the membership rule needs: the cover intervals, the per-cube reference colours, eps."""

    def __init__(self, params: "ColorNetworkParams", cover: "Cover", clusters: "list[CubeClusters]",
                 nodes: "Nodes", grid_lab: np.ndarray, eps: float, workers: int = 1):
        self.params = params
        self.cover = cover
        self.eps = float(eps)
        self.workers = workers
        self.n_c = len(nodes.members)
        self.n_words = max(1, -(-self.n_c // 64))
        self.n_total = cover.n_total
        nc, nh = cover.grid_shape
        self.nh = nh
        lo = cover.centers - cover.radius
        hi = cover.centers + cover.radius
        self.c_lo, self.c_hi = lo[::nh, 0].copy(), hi[::nh, 0].copy()
        self.h_lo, self.h_hi = lo[:nh, 1].copy(), hi[:nh, 1].copy()
        raw_offset = np.zeros(self.n_total + 1, dtype=np.intp)
        np.add.at(raw_offset, nodes.raw_cube + 1, 1)
        raw_offset = np.cumsum(raw_offset)
        self.refs: list[_CubeRefs | None] = []
        for c, cc in enumerate(clusters):
            lab_ok = cc.labels >= 0
            sel = cc.core if params.extend_rule == "core" else lab_ok
            if not sel.any():
                self.refs.append(None)
                continue
            node_of = nodes.raw_to_node[raw_offset[c] + cc.labels[sel]].astype(np.int32)
            self.refs.append(_CubeRefs(grid_lab[cc.points[sel]], node_of))
        # colour tables for the block bounds: decoding at half-code steps (k / 510, so entry 2k is exactly the
        # decoding of code k used by srgb_to_lab), its derivative bound per code, the matrix and the white
        self.half_decoded = srgb_float_decode(np.arange(511, dtype=np.float64) / 510.0)
        self.dlin = _dlin_dcode(np.arange(256, dtype=np.float64))
        self.matrix = srgb_tables()[1]
        self.white = _white_xyz()

    def cube_dims(self, c: int) -> tuple[int, int]:
        return divmod(c, self.nh)


def _dlin_dcode(code: np.ndarray) -> np.ndarray:
    """Upper bound of d(linear)/d(code) of the IEC 61966-2-1 decoding on [0, code] (non-decreasing in code),
    per 8-bit code unit, inflated by 1e-9 relative."""
    v = np.asarray(code, dtype=np.float64) / 255.0
    d = np.where(v <= 0.04045, 1.0 / 12.92, 2.4 / 1.055 * ((v + 0.055) / 1.055) ** 1.4)
    # the derivative jumps up (0.0774 -> 0.0780) at the kink; both pieces are increasing, so sup = value at hi
    return d / 255.0 * (1.0 + 1e-9)


def _df(t: np.ndarray) -> np.ndarray:
    """f'(t) of CIE 1976's f (cube root above ε = 216/24389, linear κ/116 below), non-increasing in t."""
    t = np.asarray(t, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        cube = np.where(t > 0, np.cbrt(np.maximum(t, 1e-300)) ** -2 / 3.0, np.inf)
    return np.where(t > _EPS_CIE, cube, _KAPPA_CIE / 116.0)


def _xyz_over_white(lin: np.ndarray, matrix: np.ndarray, white: np.ndarray) -> np.ndarray:
    """(B, 3) linear RGB -> (B, 3) XYZ / white, element-wise (no BLAS: its threads only add overhead here)."""
    out = np.empty_like(lin)
    for k in range(3):
        out[:, k] = (lin[:, 0] * matrix[k, 0] + lin[:, 1] * matrix[k, 1] + lin[:, 2] * matrix[k, 2]) / white[k]
    return out


def block_bounds(origin: np.ndarray, side: int, model: "MembershipModel") -> dict[str, np.ndarray]:
    """Centre Lab and rigorous HyAB / lens bounds of aligned RGB blocks ``origin + [0, side)³``.

    ``origin``: (B, 3) int codes. Returns ``lab`` (B, 3) Lab of the centre colour origin + (side − 1)/2 (real
    codes, colour-science), ``rho`` (B,) and ``rho_ab`` (B,) with HyAB(Lab(ω), lab) <= rho and
    |Δ(a*, b*)| <= rho_ab for every colour ω of the block, and the lens box ``chroma`` (B, 2) and ``hue``
    (B, 2) (hue = [-inf, inf] where it cannot be bounded: near-grey blocks, wrap-around).

    The bound: sRGB -> XYZ has non-negative coefficients and a non-decreasing decoding derivative, and f' is
    non-increasing, so the partial derivatives of L*, a*, b* with respect to each code are bounded over the
    block by evaluating those factors at the block's corners; the mean value theorem along the segment from
    the centre gives |ΔL| <= h Σ_k sup|∂L/∂k| with h = (side − 1)/2, likewise for a*, b*.
    """
    params = model.params
    origin = np.asarray(origin, dtype=np.int64)
    h = (side - 1) / 2.0
    half = model.half_decoded
    lin_c = half[2 * origin + (side - 1)]
    lab = linear_to_lab([lin_c[:, i] for i in range(3)], model.matrix, np.float64)
    matrix, white = model.matrix, model.white
    t_lo = _xyz_over_white(half[2 * origin], matrix, white)  # monotone in every code: matrix >= 0
    t_hi = _xyz_over_white(half[2 * (origin + (side - 1))], matrix, white)
    fp_max = _df(t_lo) * (1.0 + 1e-9)
    fp_min = _df(t_hi) * (1.0 - 1e-9)
    dlin = model.dlin[origin + (side - 1)]  # (B, 3), sup of the decoding derivative over the block
    m = matrix / white[:, None]  # row i: X/Xn, Y/Yn, Z/Zn coefficients
    gL = np.zeros(origin.shape[0])
    ga = np.zeros(origin.shape[0])
    gb = np.zeros(origin.shape[0])
    fx_lo, fx_hi = fp_min[:, 0], fp_max[:, 0]
    fy_lo, fy_hi = fp_min[:, 1], fp_max[:, 1]
    fz_lo, fz_hi = fp_min[:, 2], fp_max[:, 2]
    for k in range(3):
        px_lo, px_hi = m[0, k] * fx_lo, m[0, k] * fx_hi
        py_lo, py_hi = m[1, k] * fy_lo, m[1, k] * fy_hi
        pz_lo, pz_hi = m[2, k] * fz_lo, m[2, k] * fz_hi
        dk = dlin[:, k]
        gL += 116.0 * py_hi * dk
        ga += 500.0 * np.maximum(np.abs(px_hi - py_lo), np.abs(px_lo - py_hi)) * dk
        gb += 200.0 * np.maximum(np.abs(py_hi - pz_lo), np.abs(py_lo - pz_hi)) * dk
    dL, da, db = h * gL, h * ga, h * gb
    rho_ab = np.sqrt(da * da + db * db) * (1.0 + CERT_REL) + CERT_TOL
    rho = dL * (1.0 + CERT_REL) + rho_ab + CERT_TOL
    chroma_c = np.sqrt(lab[:, 1] ** 2 + lab[:, 2] ** 2)
    chroma = np.stack([chroma_c - rho_ab, chroma_c + rho_ab], axis=1)
    hue = np.empty((origin.shape[0], 2))
    hue[:, 0] = -np.inf
    hue[:, 1] = np.inf
    ok = chroma_c > rho_ab * 1.01
    delta = np.arcsin(np.minimum(1.0, rho_ab[ok] / chroma_c[ok])) * (1.0 + CERT_REL) + CERT_TOL
    ln = lens(lab[ok], params.xi, params.hue_mode)[:, 1]
    lo_h, hi_h = ln - delta, ln + delta
    if params.hue_mode == "atan2":
        good = (lo_h >= 0.0) & (hi_h < 2.0 * math.pi)
    else:  # arctan: the angle must not cross a* = 0 (where arctan(b*/a*) jumps by π)
        theta = ln - params.xi
        good = (theta - delta > -math.pi / 2) & (theta + delta < math.pi / 2)
    idx = np.flatnonzero(ok)[good]
    hue[idx, 0] = lo_h[good]
    hue[idx, 1] = hi_h[good]
    return {"lab": lab, "rho": rho, "rho_ab": rho_ab, "chroma": chroma, "hue": hue}


def _white_xyz() -> np.ndarray:
    from .lab import colour_science, d65_xy

    return np.asarray(colour_science().xy_to_XYZ(d65_xy()), dtype=np.float64)


UNDECIDED = -2
#: lens state of a (block, cube) pair
OUTSIDE, INSIDE, PARTIAL = 0, 1, -1


def colour_states(model: MembershipModel, rgb: np.ndarray) -> np.ndarray:
    """Reference evaluation of the rule colour by colour, with no block certificates: (M, 3) uint8 ->
    (M, n_total) int32 node per cube (-1: not in the cube or no reference colour within eps)."""
    m = rgb.shape[0]
    out = np.full((m, model.n_total), -1, dtype=np.int32)
    lab = srgb_to_lab(rgb)
    ln = lens(lab, model.params.xi, model.params.hue_mode)
    for c in range(model.n_total):
        if model.refs[c] is None:
            continue
        ci, hi_ = model.cube_dims(c)
        rin = np.flatnonzero((ln[:, 0] >= model.c_lo[ci]) & (ln[:, 0] <= model.c_hi[ci])
                             & (ln[:, 1] >= model.h_lo[hi_]) & (ln[:, 1] <= model.h_hi[hi_]))
        if rin.size:
            refs = model.refs[c]
            _, j = nearest_hyab(refs.lab, lab[rin], max_dist=model.eps, tree=refs.tree, workers=model.workers)
            out[rin, c] = np.where(j >= 0, refs.node[np.maximum(j, 0)], -1)
    return out


def state_words(state: np.ndarray, n_words: int) -> np.ndarray:
    """(M, n_total) node-per-cube states (all decided) -> (n_words, M) uint64 region bitmasks."""
    words = np.zeros((n_words, state.shape[0]), dtype=np.uint64)
    for c in range(state.shape[1]):
        hit = np.flatnonzero(state[:, c] >= 0)
        if hit.size:
            nd = state[hit, c].astype(np.int64)
            words[nd // 64, hit] |= np.left_shift(np.uint64(1), (nd % 64).astype(np.uint64))
    return words


def colour_sets(model: MembershipModel, rgb: np.ndarray) -> np.ndarray:
    """Reference evaluation (:func:`colour_states`) as (n_words, M) uint64 region bitmasks (grid colours not
    special-cased)."""
    return state_words(colour_states(model, rgb), model.n_words)


class _Pairs:
    """The (block, cube) pairs still relevant: a block's colours may have their lens in the cube.

    ``block`` (P,) intp, ``cube`` (P,) intp, ``lens`` (P,) int8 ``INSIDE``/``PARTIAL``, ``dist`` (P,) int32:
    the node every colour of the block joins in that cube if in it (>= 0), -1 none, ``UNDECIDED``.
    Pairs are sorted by block. Pairs found ``OUTSIDE`` are dropped.
    """

    def __init__(self, block, cube, lens_st, dist):
        self.block, self.cube, self.lens, self.dist = block, cube, lens_st, dist

    def keep(self, sel: np.ndarray) -> "_Pairs":
        return _Pairs(self.block[sel], self.cube[sel], self.lens[sel], self.dist[sel])


def _lens_test(model: MembershipModel, pairs: _Pairs, rows: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               tol: float) -> tuple[np.ndarray, np.ndarray]:
    """For pairs ``rows``: (inside, outside) of their cube given per-pair lens bounds ``lo``/``hi`` (R, 2)."""
    ci, hi_ = np.divmod(pairs.cube[rows], model.nh)
    c_lo, c_hi = model.c_lo[ci], model.c_hi[ci]
    h_lo, h_hi = model.h_lo[hi_], model.h_hi[hi_]
    outside = (hi[:, 0] < c_lo - tol) | (lo[:, 0] > c_hi + tol) | (hi[:, 1] < h_lo - tol) | (lo[:, 1] > h_hi + tol)
    if tol > 0:
        inside = (lo[:, 0] > c_lo + tol) & (hi[:, 0] < c_hi - tol) & (lo[:, 1] > h_lo + tol) & (hi[:, 1] < h_hi - tol)
    else:  # single colours: kmapper's closed intervals, exactly
        inside = ~outside
    return inside & ~outside, outside


def _decide_pairs(model: MembershipModel, bounds: dict[str, np.ndarray], pairs: _Pairs) -> _Pairs:
    """Settle what the block certificates can (module docstring); returns the pairs not found outside."""
    rows = np.flatnonzero(pairs.lens == PARTIAL)
    if rows.size:
        b = pairs.block[rows]
        lo = np.stack([bounds["chroma"][b, 0], bounds["hue"][b, 0]], axis=1)
        hi = np.stack([bounds["chroma"][b, 1], bounds["hue"][b, 1]], axis=1)
        inside, outside = _lens_test(model, pairs, rows, lo, hi, CERT_TOL)
        pairs.lens[rows[inside]] = INSIDE
        keep = np.ones(pairs.block.size, dtype=bool)
        keep[rows[outside]] = False
        pairs = pairs.keep(keep)
    und = np.flatnonzero(pairs.dist == UNDECIDED)
    if und.size == 0:
        return pairs
    eps = model.eps
    cubes = pairs.cube[und]
    order = np.argsort(cubes, kind="stable")
    und, cubes = und[order], cubes[order]
    starts = np.flatnonzero(np.r_[True, cubes[1:] != cubes[:-1]])
    ends = np.r_[starts[1:], cubes.size]
    for s_, e_ in zip(starts, ends):
        refs = model.refs[int(cubes[s_])]
        rin = und[s_:e_]
        b = pairs.block[rin]
        z = bounds["lab"][b]
        rho = bounds["rho"][b]
        reach = eps + float(rho.max()) + 1.0
        dists = np.full((rin.size, max(2, len(refs.groups))), np.inf)
        for k, (_, g_lab, g_tree) in enumerate(refs.groups):
            dists[:, k], _ = nearest_hyab(g_lab, z, max_dist=reach, tree=g_tree, workers=model.workers)
        k1 = dists.argmin(axis=1)
        part = np.partition(dists, 1, axis=1)
        d1, d2 = part[:, 0], part[:, 1]
        none_ok = d1 - rho > eps + CERT_TOL
        one_ok = (d1 + rho + CERT_TOL <= eps) & (d2 - rho > d1 + rho + CERT_TOL)
        pairs.dist[rin[none_ok]] = -1
        pairs.dist[rin[one_ok]] = refs.group_node[k1[one_ok]]
    return pairs


def _pair_words(pairs: _Pairs, n_blocks: int, n_words: int) -> np.ndarray:
    """OR the nodes of decided pairs (dist >= 0, lens INSIDE) into (n_words, n_blocks) uint64 bitmasks."""
    words = np.zeros((n_words, n_blocks), dtype=np.uint64)
    sel = np.flatnonzero((pairs.dist >= 0) & (pairs.lens == INSIDE))
    if sel.size == 0:
        return words
    b = pairs.block[sel]  # sorted: pairs are kept in block order
    nd = pairs.dist[sel].astype(np.int64)
    bit = np.left_shift(np.uint64(1), (nd % 64).astype(np.uint64))
    w = nd // 64
    starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    for wi in range(n_words):
        vals = bit if n_words == 1 else np.where(w == wi, bit, np.uint64(0))
        words[wi, b[starts]] = np.bitwise_or.reduceat(vals, starts)
    return words


class _SetTable:
    """Distinct region bitmasks -> set ids (set 0 = empty), in order of first appearance."""

    def __init__(self, n_words: int):
        self.n_words = n_words
        self.ids: dict[bytes, int] = {bytes(8 * n_words): 0}
        self.nodes: list[tuple[int, ...]] = [()]

    def lookup(self, words: np.ndarray) -> np.ndarray:
        """(n_words, M) uint64 bitmasks -> (M,) int64 set ids (new sets are appended)."""
        uniq, inverse = unique_masks(words)
        gid = np.empty(uniq.shape[1], dtype=np.int64)
        for u in range(uniq.shape[1]):
            kb = uniq[:, u].tobytes()
            if kb not in self.ids:
                self.ids[kb] = len(self.ids)
                self.nodes.append(mask_nodes(uniq[:, u]))
            gid[u] = self.ids[kb]
        if len(self.ids) > MAX_SETS:
            raise ConfigError(f"colornet: more than {MAX_SETS} distinct region sets; the uint16 lookup cannot hold "
                              "them. Increase eps or lower the cover overlap.")
        return gid[inverse]


def _morton_tables() -> np.ndarray:
    """(3, 256) int64: the Morton bits of each channel value (r: bit 3k+2, g: 3k+1, b: 3k for value bit k)."""
    v = np.arange(256, dtype=np.int64)
    out = np.zeros((3, 256), dtype=np.int64)
    for k in range(8):
        bit = (v >> k) & 1
        out[0] |= bit << (3 * k + 2)
        out[1] |= bit << (3 * k + 1)
        out[2] |= bit << (3 * k)
    return out


def _morton(origin: np.ndarray, tables: np.ndarray) -> np.ndarray:
    return tables[0][origin[:, 0]] | tables[1][origin[:, 1]] | tables[2][origin[:, 2]]


def _children(origin: np.ndarray, pairs: _Pairs, todo: np.ndarray, side: int) -> tuple[np.ndarray, _Pairs]:
    """Split blocks ``todo`` (sorted indices into ``origin``) into their 8 children and copy their pairs.

    Child ``j`` of the ``p``-th split block gets index ``j * len(todo) + p``, so copying the (block-sorted)
    pairs once per ``j`` keeps them sorted by block without a sort."""
    half = side // 2
    d = np.array([[i, j, k] for i in (0, half) for j in (0, half) for k in (0, half)], dtype=np.int64)
    n = todo.size
    new_origin = (d[:, None, :] + origin[todo][None, :, :]).reshape(-1, 3)
    new_index = np.full(origin.shape[0], -1, dtype=np.intp)
    new_index[todo] = np.arange(n)
    p = pairs.keep(np.flatnonzero(new_index[pairs.block] >= 0))
    parent = new_index[p.block]
    block = (np.arange(8, dtype=np.intp)[:, None] * n + parent[None, :]).ravel()
    return new_origin, _Pairs(block, np.tile(p.cube, 8), np.tile(p.lens, 8), np.tile(p.dist, 8))


def build_lut(model: MembershipModel, grid: np.ndarray, nodes: "Nodes",
              progress: "Progress | None" = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Membership-set id of all 256³ colours (module docstring).

    Returns ``(lut (2^24,) uint16, set_table (n_sets, n_c) bool, set_counts (n_sets,) int64)``; every set is
    used by at least one colour, except possibly the empty set 0.
    """
    table = _SetTable(model.n_words)
    mt = _morton_tables()
    seg_start: list[np.ndarray] = []  # finished blocks as Morton-order segments (start, length, set id)
    seg_len: list[np.ndarray] = []
    seg_id: list[np.ndarray] = []
    s0 = BLOCK_SIDES[0]
    ax = np.arange(0, 256, s0, dtype=np.int64)
    r, g, b = np.meshgrid(ax, ax, ax, indexing="ij")
    origin = np.stack([r.ravel(), g.ravel(), b.ravel()], axis=1)
    live = np.array([c for c in range(model.n_total) if model.refs[c] is not None], dtype=np.intp)
    nb = origin.shape[0]
    pairs = _Pairs(np.repeat(np.arange(nb), live.size), np.tile(live, nb),
                   np.full(nb * live.size, PARTIAL, dtype=np.int8), np.full(nb * live.size, UNDECIDED, np.int32))
    done_colours = 0
    for side in BLOCK_SIDES:
        bounds = block_bounds(origin, side, model)
        pairs = _decide_pairs(model, bounds, pairs)
        open_pair = (pairs.lens == PARTIAL) | (pairs.dist == UNDECIDED)
        n_open = np.bincount(pairs.block[open_pair], minlength=origin.shape[0])
        done = np.flatnonzero(n_open == 0)
        if done.size:
            new_index = np.full(origin.shape[0], -1, dtype=np.intp)
            new_index[done] = np.arange(done.size)
            dp = pairs.keep(np.flatnonzero(new_index[pairs.block] >= 0))
            dp.block = new_index[dp.block]
            seg_id.append(table.lookup(_pair_words(dp, done.size, model.n_words)))
            seg_start.append(_morton(origin[done], mt))
            seg_len.append(np.full(done.size, side ** 3, dtype=np.int64))
            done_colours += done.size * side ** 3
        todo = np.flatnonzero(n_open > 0)
        origin, pairs = _children(origin, pairs, todo, side)
        if progress is not None:
            progress("membership", done_colours, N_SRGB)
    # single colours: exact Lab and lens; nearest reference for the pairs still undecided
    rgb = origin.astype(np.uint8)
    lab = srgb_to_lab(rgb)
    ln = lens(lab, model.params.xi, model.params.hue_mode)
    rows = np.flatnonzero(pairs.lens == PARTIAL)
    inside, outside = _lens_test(model, pairs, rows, ln[pairs.block[rows]], ln[pairs.block[rows]], 0.0)
    pairs.lens[rows[inside]] = INSIDE
    keep = np.ones(pairs.block.size, dtype=bool)
    keep[rows[outside]] = False
    pairs = pairs.keep(keep)
    und = np.flatnonzero(pairs.dist == UNDECIDED)
    cubes = pairs.cube[und]
    for c in np.unique(cubes):
        rin = und[cubes == c]
        refs = model.refs[int(c)]
        _, j = nearest_hyab(refs.lab, lab[pairs.block[rin]], max_dist=model.eps, tree=refs.tree,
                            workers=model.workers)
        pairs.dist[rin] = np.where(j >= 0, refs.node[np.maximum(j, 0)], -1)
    seg_id.append(table.lookup(_pair_words(pairs, origin.shape[0], model.n_words)))
    seg_start.append(_morton(origin, mt))
    seg_len.append(np.ones(origin.shape[0], dtype=np.int64))
    if progress is not None:
        progress("membership", N_SRGB, N_SRGB)
    # assemble: the segments tile the Morton order exactly once; then permute to (r << 16 | g << 8 | b) order
    starts, lens_, ids = np.concatenate(seg_start), np.concatenate(seg_len), np.concatenate(seg_id)
    order = np.argsort(starts, kind="stable")
    starts, lens_, ids = starts[order], lens_[order], ids[order]
    if starts[0] != 0 or np.any(starts[1:] != np.cumsum(lens_)[:-1]) or lens_.sum() != N_SRGB:
        raise RuntimeError("colornet membership: the octree blocks do not tile the colour cube (bug)")
    lut_morton = np.repeat(ids.astype(np.int32), lens_)
    mt32 = mt.astype(np.int32)
    perm = (mt32[0][:, None, None] | mt32[1][None, :, None] | mt32[2][None, None, :]).ravel()
    lut = lut_morton[perm]
    del lut_morton, perm
    # grid colours: exactly the regions whose members include them
    words = np.zeros((model.n_words, grid.shape[0]), dtype=np.uint64)
    for nd, mem in enumerate(nodes.members):
        words[nd // 64, mem] |= np.uint64(1) << np.uint64(nd % 64)
    lut[rgb_index(grid)] = table.lookup(words)
    # compact: drop sets no colour uses any more (keep set 0), preserving first-appearance order
    counts = np.bincount(lut, minlength=len(table.nodes))
    keep = np.flatnonzero((counts > 0) | (np.arange(counts.size) == 0))
    remap = np.zeros(counts.size, dtype=np.uint16)
    remap[keep] = np.arange(keep.size)
    lut16 = remap[lut]
    set_table = np.zeros((keep.size, model.n_c), dtype=bool)
    for new, old in enumerate(keep):
        set_table[new, list(table.nodes[old])] = True
    return lut16, set_table, counts[keep].astype(np.int64)
