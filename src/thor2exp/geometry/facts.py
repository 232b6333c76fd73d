"""The view facts THOR's decision needs (spec §6.4 steps 15-22): faces, areas, return code, model sets, layer.

On ``flatT`` (the aligned rows before the tilt, translated to the origin, markers included):

* normals: PCA of the 30 nearest neighbours (Open3D ``estimate_normals`` default), oriented towards cam2;
* face label per object point: argmax of (n_x, n_y, n_z, −n_x, −n_y, −n_z) (ids 0..5, ties to the lower id);
* selected face: the reference normal most opposite to the optical axis v = normalize(cam2 − cam1);
* kept faces: the selected one, then for each other axis the face (f or f + 3) with more points;
* areas from the AABB extents, the 20 % comparison codes (0, 11, 12, 21, 22, 31, 32, 4), the model sets
  (front / side / top) with the rare curvature "flow" rule, and the layer count L of the models to use
  (``selectLayerForPred``'s 0-based l plus one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, DegenerateFlow
from .reductions import col_max, col_min, segment_diff_last, segment_gradient

__all__ = [
    "FactsParams",
    "ViewFacts",
    "REFERENCE_NORMALS",
    "estimate_normals",
    "knn_indices",
    "face_labels",
    "cmp2",
    "cmp3",
    "choose_model",
    "select_layer",
    "face_flow",
    "view_facts",
]

REFERENCE_NORMALS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=np.float64)
MODEL_SETS = ("front", "side", "top")
_CHOICES = {0: ("front",), 11: ("front", "side"), 31: ("front", "side"), 12: ("side", "top"),
            32: ("side", "top"), 21: ("top",), 22: ("front",)}
FLOW_EMPTY = 9999.0


@dataclass(frozen=True)
class FactsParams:
    """View-fact parameters (spec §6.4; defaults = THOR).

    * ``knn``: neighbours of the normal estimate (Open3D default 30, the point itself included).
    * ``knn_backend``: ``"open3d"`` (default): Open3D's own ``estimate_normals`` (the routine THOR calls; with
      ``normal_stride`` > 1, Open3D's nanoflann KNN ``open3d.core.nns`` and the vectorised PCA) or ``"scipy"``
      (``cKDTree`` KNN and the vectorised PCA). Both return the same neighbour sets up to exact distance ties and
      the same normals to rounding.
    * ``normal_stride``: 1 (default, THOR) labels every object point by its normal. s > 1 estimates normals for
      every s-th object point only (in row order; all points stay neighbour candidates), so the face counts and the
      flow rule's face point sets come from that sample: an APPROXIMATION for speed, s times fewer KNN queries.
    * ``area_tolerance``: two areas are "similar" if (max − min) ≤ tolerance · max (THOR 0.20).
    * ``flow_radius``: the curvature neighbourhood of the flow rule (0.05 scaled units, self included).
    * ``flow_compat``: ``True`` = THOR's flow (``np.linalg.eig`` eigenvalues in LAPACK order, their real part;
      lines walked in point order, inf propagates; a NaN flow raises ``DegenerateFlow``); ``False`` = surface
      variation λ_min / Σλ, lines sorted by u with duplicate u merged, IQR over finite values.
    * ``point_order``: the order in which the flow rule walks each face's points (THOR: array order).
      ``"canonical"`` (default): the rows of ``flat`` as they are (``describe_cloud`` sorts them
      lexicographically, so the result does not depend on the input order); ``"cloud"``: the order of the
      object's input cloud (``view_facts``' ``input_index``), which with ``cloud.voxel_order=open3d`` is THOR's
      (Open3D's voxel output, then the boundary points in pixel order). Only the flow rule depends on it.
    * ``layer_rule``: ``"code"`` (THOR: the reduced model only when flipped) or ``"symmetric"`` (A21: whenever
      either end of the long axis has boundary points).
    * ``face_labels``: ``"needed"`` (default) estimates normals and labels faces only when the decision consults
      them, i.e. when the flow rule runs (return code 4 with a1 neither the largest nor the smallest area).
      Everywhere else THOR's decision depends on the normals only through *which sign* of each non-selected axis is
      kept, and that choice never changes an area (faces f and f + 3 share one), the return code, the model sets or
      the layer; so the decision is identical and ``face_counts`` / ``kept_faces`` are ``None``. ``"always"``
      computes them for every object (THOR's behaviour, for diagnostics), at the cost of the KNN-30 normals (the
      dominant cost of a frame).
    """

    knn: int = 30
    knn_backend: str = "open3d"
    normal_stride: int = 1
    area_tolerance: float = 0.20
    flow_radius: float = 0.05
    flow_compat: bool = True
    layer_rule: str = "code"
    face_labels: str = "needed"
    point_order: str = "canonical"

    def __post_init__(self) -> None:
        if self.face_labels not in ("needed", "always"):
            raise ConfigError(f"facts.face_labels={self.face_labels!r} must be 'needed' or 'always'.")
        if isinstance(self.knn, bool) or not isinstance(self.knn, int) or self.knn < 3:
            raise ConfigError(f"facts.knn={self.knn!r} must be an integer >= 3 (Open3D default 30).")
        for name in ("area_tolerance", "flow_radius"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"facts.{name}={v!r} must be a finite number > 0.")
        if self.area_tolerance >= 1:
            raise ConfigError(f"facts.area_tolerance={self.area_tolerance} must be < 1 (THOR: 0.2).")
        if isinstance(self.normal_stride, bool) or not isinstance(self.normal_stride, int) or self.normal_stride < 1:
            raise ConfigError(f"facts.normal_stride={self.normal_stride!r} must be an integer >= 1 (1 = exact).")
        if self.knn_backend not in ("open3d", "scipy"):
            raise ConfigError(f"facts.knn_backend={self.knn_backend!r} must be 'open3d' or 'scipy'.")
        if not isinstance(self.flow_compat, bool):
            raise ConfigError("facts.flow_compat must be true or false.")
        if self.point_order not in ("canonical", "cloud"):
            raise ConfigError(f"facts.point_order={self.point_order!r} must be 'canonical' (sorted rows) or 'cloud' "
                              "(the input cloud's order; THOR's with cloud.voxel_order=open3d).")
        if self.layer_rule not in ("code", "symmetric"):
            raise ConfigError(f"facts.layer_rule={self.layer_rule!r} must be 'code' or 'symmetric'.")


@dataclass(frozen=True)
class ViewFacts:
    """What THOR's decision step needs about one view (spec §6.4).

    Attributes
    ----------
    return_code:
        cmp3 code of the three kept face areas: 0, 11, 12, 21, 22, 31, 32 or 4.
    model_sets:
        The chosen model sets, in THOR's order (e.g. ``("front", "side")``).
    face_areas:
        (a1, a2, a3) areas (scaled units²) of the kept faces, a1 = the camera-facing one.
    kept_faces:
        Face ids (0..5) of the areas, selected face first; ``None`` when the face labels were not needed
        (``FactsParams.face_labels="needed"`` and no flow rule).
    face_counts:
        Object points per face id 0..5 (of the sampled points when ``normal_stride`` > 1); ``None`` like
        ``kept_faces``.
    selected_face:
        The camera-facing face id.
    extent:
        AABB extent (x, y, z) of the object rows of ``flatT`` (scaled units).
    layers:
        L, the layer count of the models to use (their input X_L holds the first L layers), 1-based: THOR's
        0-based ``selectLayerForPred`` l plus one (clamped to max_layers).
    n_layers:
        The object's true slice count.
    need_to_flip:
        Whether the occlusion flip was applied.
    flows:
        The three kept faces' flow values when the flow rule decided, else None.
    """

    return_code: int
    model_sets: tuple[str, ...]
    face_areas: tuple[float, float, float]
    kept_faces: tuple[int, int, int] | None
    face_counts: tuple[int, int, int, int, int, int] | None
    selected_face: int
    extent: tuple[float, float, float]
    layers: int
    n_layers: int
    need_to_flip: bool
    flows: tuple[float, float, float] | None = None

    def to_dict(self) -> dict:
        return {
            "return_code": self.return_code, "model_sets": list(self.model_sets),
            "face_areas": list(self.face_areas),
            "kept_faces": None if self.kept_faces is None else list(self.kept_faces),
            "face_counts": None if self.face_counts is None else list(self.face_counts), "selected_face": self.selected_face,
            "extent": list(self.extent), "layers": self.layers, "n_layers": self.n_layers,
            "need_to_flip": self.need_to_flip, "flows": None if self.flows is None else list(self.flows),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "ViewFacts":
        return cls(int(d["return_code"]), tuple(d["model_sets"]), tuple(float(v) for v in d["face_areas"]),
                   None if d.get("kept_faces") is None else tuple(int(v) for v in d["kept_faces"]),
                   None if d.get("face_counts") is None else tuple(int(v) for v in d["face_counts"]),
                   int(d["selected_face"]), tuple(float(v) for v in d["extent"]), int(d["layers"]),
                   int(d["n_layers"]), bool(d["need_to_flip"]),
                   None if d.get("flows") is None else tuple(float(v) for v in d["flows"]))


# ---------------------------------------------------------------------------------------------------------
# normals

def _smallest_eigvec(c00: np.ndarray, c01: np.ndarray, c02: np.ndarray, c11: np.ndarray, c12: np.ndarray,
                     c22: np.ndarray) -> np.ndarray:
    """Unit eigenvectors (M, 3) of the smallest eigenvalue of symmetric 3 x 3 matrices given by their six
    unique entries (each (M,)), vectorised.

    Closed-form eigenvalues (trigonometric method, as Open3D's ``FastEigen3x3``) and the eigenvector as the
    largest cross product of two rows of (A − λ I); rows where that is ill-conditioned (a repeated smallest
    eigenvalue, e.g. collinear neighbours) fall back to ``numpy.linalg.eigh``. All-zero matrices (coincident
    neighbours) get (0, 0, 1), Open3D's default normal.
    """
    m = len(c00)
    scale = np.max(np.abs(np.stack([c00, c01, c02, c11, c12, c22])), axis=0)
    ok = scale > 0
    inv = 1.0 / np.where(ok, scale, 1.0)
    a00, a01, a02, a11, a12, a22 = (c * inv for c in (c00, c01, c02, c11, c12, c22))
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    half = np.clip(det / (2.0 * np.where(p > 0, p, 1.0) ** 3), -1.0, 1.0)
    lam = q + 2.0 * p * np.cos(np.arccos(half) / 3.0 + 2.0 * math.pi / 3.0)  # the smallest eigenvalue
    d00, d11, d22 = a00 - lam, a11 - lam, a22 - lam
    # rows r0 = (d00, a01, a02), r1 = (a01, d11, a12), r2 = (a02, a12, d22); their pairwise cross products
    x01 = np.stack([a01 * a12 - a02 * d11, a02 * a01 - d00 * a12, d00 * d11 - a01 * a01], axis=1)
    x02 = np.stack([a01 * d22 - a02 * a12, a02 * a02 - d00 * d22, d00 * a12 - a01 * a02], axis=1)
    x12 = np.stack([d11 * d22 - a12 * a12, a12 * a02 - a01 * d22, a01 * a12 - d11 * a02], axis=1)
    n01, n02, n12 = (np.einsum("ij,ij->i", x, x) for x in (x01, x02, x12))
    vec = np.where((n01 >= n02)[:, None], x01, x02)
    nbest = np.maximum(n01, n02)
    vec = np.where((n12 > nbest)[:, None], x12, vec)
    nbest = np.maximum(nbest, n12)
    vec = vec / np.sqrt(np.where(nbest > 0, nbest, 1.0))[:, None]
    bad = ok & (nbest <= 1e-12)
    if bad.any():
        a = np.stack([np.stack([a00, a01, a02], 1), np.stack([a01, a11, a12], 1), np.stack([a02, a12, a22], 1)], 1)
        vec[bad] = np.linalg.eigh(a[bad])[1][:, :, 0]
    vec[~ok] = (0.0, 0.0, 1.0)
    return vec


def knn_indices(points: np.ndarray, k: int, backend: str = "open3d", queries: np.ndarray | None = None
                ) -> np.ndarray:
    """Indices (Q, k) int64 of the k nearest ``points`` (M, 3) of each query row (default: every point; a point
    is its own first neighbour), exact, ascending distance. ``backend``: ``"open3d"`` or ``"scipy"``."""
    q = points if queries is None else queries
    if backend == "open3d":
        import open3d as o3d

        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(points)))
        nns.knn_index()
        idx, _ = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(q)), k)
        return idx.numpy().astype(np.int64, copy=False)
    if backend == "scipy":
        from scipy.spatial import cKDTree

        _, idx = cKDTree(points).query(q, k=k, workers=1)
        return np.asarray(idx, dtype=np.int64).reshape(len(q), k)
    raise ConfigError(f"knn backend {backend!r} must be 'open3d' or 'scipy'")


def estimate_normals(rows: np.ndarray, knn: int = 30, camera: np.ndarray | None = None,
                     backend: str = "open3d", n_query: int | None = None, stride: int = 1) -> np.ndarray:
    """KNN-PCA normals like Open3D's ``estimate_normals()`` + ``orient_normals_towards_camera_location``.

    ``rows``: (M, 3) float64 (THOR: flatT incl. the markers), all of them searched as neighbours.
    Normals are returned for ``rows[:n_query:stride]`` (default: every row). Neighbours: the ``knn`` nearest rows
    including the row itself; covariance of the neighbourhood (centred); normal = unit eigenvector of its
    smallest eigenvalue. With ``camera`` (3,), each normal n is negated where n·(camera − p) < 0.
    Returns (Q, 3) float64.

    ``backend="open3d"`` with ``stride=1`` (the default) calls Open3D's own ``estimate_normals`` (KNN search,
    covariance and ``FastEigen3x3`` in C++, what THOR calls) over all rows and keeps the first ``n_query``: ~1.5x
    faster than the vectorised path below, with the same face labels (every one of the 88,669 points of the
    benchmark frames' flow-rule objects). Otherwise (``"scipy"``, or a stride): the vectorised path; its search
    runs over ``rows[:n_query]`` first, and a query whose k-th neighbour is farther than one of the remaining rows
    (THOR: the two far-away camera markers) is searched again over all rows, so the result is exact.
    """
    rows = np.asarray(rows, dtype=np.float64)
    nq = len(rows) if n_query is None else int(n_query)
    k = min(int(knn), len(rows))
    if backend == "open3d" and int(stride) == 1 and k >= 3:
        return _open3d_normals(rows, k, camera)[:nq]
    q = np.arange(0, nq, int(stride))
    if k < 3:
        normals = np.tile([0.0, 0.0, 1.0], (len(q), 1))
    else:
        idx = _knn_with_extras(rows, nq, q, k, backend)
        # centred neighbourhood coordinates, one (Q, k) array per axis (contiguous gathers)
        xs = [np.ascontiguousarray(rows[:, i])[idx] for i in range(3)]
        xs = [x - x.mean(axis=1, keepdims=True) for x in xs]
        cov = [np.einsum("ij,ij->i", xs[i], xs[j]) / k for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
        normals = _smallest_eigvec(*cov)
    if camera is not None:
        flip = np.einsum("mi,mi->m", normals, np.asarray(camera, dtype=np.float64) - rows[q]) < 0
        normals[flip] = -normals[flip]
    return normals


def _open3d_normals(rows: np.ndarray, k: int, camera: np.ndarray | None) -> np.ndarray:
    """Open3D's ``estimate_normals(KDTreeSearchParamKNN(k))`` (+ ``orient_normals_towards_camera_location``) of
    every row, (M, 3) float64."""
    import open3d as o3d

    if not (rows.flags.writeable and rows.flags.c_contiguous):
        rows = np.array(rows)  # Vector3dVector takes only writeable C-ordered arrays
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rows))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    if camera is not None:
        pc.orient_normals_towards_camera_location(np.asarray(camera, dtype=np.float64))
    return np.asarray(pc.normals)


def _knn_with_extras(rows: np.ndarray, n_main: int, q: np.ndarray, k: int, backend: str) -> np.ndarray:
    """Exact k-NN over all rows for the query rows ``q`` (indices < n_main), searching the few extra rows
    ``rows[n_main:]`` only for the queries they could belong to."""
    if n_main < k or n_main == len(rows):
        return knn_indices(rows, k, backend, rows[q])
    main = rows[:n_main]
    qp = rows[q]
    idx = knn_indices(main, k, backend, qp)
    kth = main[idx[:, -1]] - qp
    kth2 = np.einsum("ij,ij->i", kth, kth)
    extra = rows[n_main:]
    d2 = ((qp[:, None, :] - extra[None, :, :]) ** 2).sum(axis=2).min(axis=1)
    redo = np.flatnonzero(d2 <= kth2)  # an extra row could be among the k nearest
    if len(redo):
        idx[redo] = knn_indices(rows, k, backend, qp[redo])
    return idx


def face_labels(normals: np.ndarray) -> np.ndarray:
    """Face id (N,) int64 in 0..5: argmax of (n_x, n_y, n_z, −n_x, −n_y, −n_z), ties to lower id (§6.4 16)."""
    return np.argmax(np.concatenate([normals, -normals], axis=1), axis=1)


# ---------------------------------------------------------------------------------------------------------
# areas, codes, model sets, layer

def cmp2(a: float, b: float, tol: float = 0.20) -> int:
    """0 if (max − min) ≤ tol · max, else 1 if a is the bigger, else 2 (spec §6.4 step 20)."""
    hi, lo = max(a, b), min(a, b)
    if hi - lo <= tol * hi:
        return 0
    return 1 if a > b else 2


def cmp3(a1: float, a2: float, a3: float, tol: float = 0.20) -> int:
    """THOR's 20 % comparison code of three face areas: 0, 11, 12, 21, 22, 31, 32 or 4 (spec §6.4 step 20)."""
    o, t, h = cmp2(a1, a2, tol), cmp2(a2, a3, tol), cmp2(a3, a1, tol)
    if o == 0:
        if t == 0 and h == 0:
            return 0
        if t == 2 and h == 1:
            return 12
        if t == 1 and h == 2:
            return 11
        return 11 if a3 < min(a1, a2) else 12
    if t == 0:
        if o == 2 and h == 1:
            return 21
        if o == 1 and h == 2:
            return 22
        return 21 if a1 < min(a2, a3) else 22
    if h == 0:
        if o == 1 and t == 2:
            return 31
        if o == 2 and t == 1:
            return 32
        return 31 if a2 < min(a1, a3) else 32
    return 4


def choose_model(code: int, areas: tuple[float, float, float], flows: tuple[float, float, float] | None = None
                 ) -> tuple[str, ...]:
    """THOR's ``chooseModel`` (spec §6.4 step 21): the model sets for a return code, in THOR's order.

    Code 4 (all areas different): a1 the largest → (front, side); a1 the smallest → (side, top); otherwise the
    flow rule needs ``flows`` (one per kept face, 9999 for an empty face): the camera-facing face has the
    minimum flow → (side, top), else (front, side). Python ``min`` semantics, as in THOR (NaN never compares).
    """
    if code in _CHOICES:
        return _CHOICES[code]
    if code != 4:
        raise ValueError(f"unknown return code {code!r}; expected one of 0, 11, 12, 21, 22, 31, 32, 4")
    a1 = areas[0]
    if a1 == max(areas):
        return ("front", "side")
    if a1 == min(areas):
        return ("side", "top")
    if flows is None:
        raise ValueError("return code 4 with a middle-sized camera face needs the faces' flows")
    return ("side", "top") if flows[0] == min(flows) else ("front", "side")


def needs_flow(code: int, areas: tuple[float, float, float]) -> bool:
    """Whether :func:`choose_model` will consult the flow rule for this code and these areas."""
    return code == 4 and areas[0] != max(areas) and areas[0] != min(areas)


def select_layer(n_layers: int, need_to_flip: bool, max_layers: int = 7, occluded_any_end: bool = False,
                 rule: str = "code") -> int:
    """THOR's ``selectLayerForPred`` with the clamp (spec §6.4 step 22): 0-based l, the model has l + 1 layers.

    ``rule="code"``: l = n_layers − 1 if flipped, else max_layers − 1. ``"symmetric"`` (A21): the reduced model
    whenever ``occluded_any_end``. Always clamped to [0, max_layers − 1].
    """
    reduced = need_to_flip if rule == "code" else occluded_any_end
    l = n_layers - 1 if reduced else max_layers - 1
    return int(min(max(l, 0), max_layers - 1))


# ---------------------------------------------------------------------------------------------------------
# the curvature "flow" rule (rare)

_FLOW_AXES = {  # face axis -> ((line axis, u axis), (line axis, u axis), w axis)
    0: ((2, 1), (1, 2), 0),
    1: ((2, 0), (0, 2), 1),
    2: ((1, 0), (0, 1), 2),
}


def _face_curvature(pts: np.ndarray, radius: float, compat: bool) -> np.ndarray:
    """Curvature (N,) per point from the covariance of its radius neighbourhood (self included, d <= r).

    THOR's statistic: per point, the unbiased covariance of its ball (``np.cov``; a one-point ball gives NaN -> 0),
    ``np.linalg.eig`` eigenvalues in LAPACK order, curvature = ev[2] / Σ ev (``compat=False``: ``eigvalsh``,
    λ_min / Σ λ).

    The ball sums come from the face's pairs (i < j, |pi − pj| <= r, scipy's ball) and their differences
    δ = pj − pi: per point p, c = 1 + its pairs, s1 = Σ (pk − pp) and s2 = Σ (pk − pp)(pk − pp)ᵀ over its ball
    (a pair adds ±δ to s1 and the same δ δᵀ to s2 of both its ends), cov = (s2 − s1 s1ᵀ / c) / (c − 1): the
    scatter about the point itself, moved to the ball's mean. Every term is of the ball's size (|δ| <= r), so it
    rounds like the two-pass formula (mean first) without a second pass over both directions of every pair (~1.6x
    faster). Not bit for bit the earlier two-pass sums (``tests/facts_reference.py``), nor THOR's (``np.cov`` sums
    by BLAS): on the 231 flow-rule faces of the benchmark frames the curvatures agree with the two-pass ones to
    1e-16 absolute; they differ relatively only where the ball is exactly planar and every formula gives rounding
    noise (|curvature| < 1e-16). docs/DEVIATIONS.md "Flow rule".
    """
    from scipy.spatial import cKDTree

    n = len(pts)
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")  # i < j, |pi - pj| <= r (scipy KDTree ball)
    i, j = pairs[:, 0], pairs[:, 1]
    cols = [np.ascontiguousarray(pts[:, a]) for a in range(3)]
    d = [c.take(j) - c.take(i) for c in cols]  # δ per axis (column gathers: ~4x faster than pts[j] - pts[i])
    cnt = 1.0 + np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    s1 = [np.bincount(i, x, n) - np.bincount(j, x, n) for x in d]
    cov = np.empty((n, 3, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        for a in range(3):
            for b in range(a, 3):
                w = d[a] * d[b]
                v = (np.bincount(i, w, n) + np.bincount(j, w, n) - s1[a] * s1[b] / cnt) / (cnt - 1)
                cov[:, a, b] = v  # np.cov is unbiased; a one-point ball -> NaN -> 0 as THOR
                cov[:, b, a] = v
    cov = np.nan_to_num(cov, nan=0.0, posinf=0.0, neginf=0.0)
    if compat:
        # LAPACK order, NOT sorted (THOR's quirk). np.linalg.eig (general geev) may return a complex-conjugate pair
        # for nearly repeated eigenvalues; THOR then crashes in iqr, we keep the real part (docs/DEVIATIONS.md).
        # eigvals is geev without the eigenvectors: the same QR iterations on the same values, so the same
        # eigenvalues bit for bit and in the same order (checked on 85,496 ball covariances of the benchmark frames
        # and by tests/test_geometry_facts.py on this machine's LAPACK), ~2x faster.
        ev = np.linalg.eigvals(cov).real
        third = ev[:, 2]
    else:
        ev = np.linalg.eigvalsh(cov)
        third = ev[:, 0]  # the smallest: surface variation
    total = ev.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total != 0, third / np.where(total != 0, total, 1.0), 0.0)


def _line_gradients(pts: np.ndarray, keys: np.ndarray, curv: np.ndarray, u_axis: int, w_axis: int,
                    compat: bool) -> np.ndarray:
    """One family of THOR's ``getGrad`` lines (spec §6.4 step 21): the points (N, 3) are grouped into lines by
    ``keys`` (N,), the rounded (2-decimal) line coordinate; on each line with more than one point,
    g = ``np.gradient(curv, u) * (Δu / Δw)`` with u = ``pts[:, u_axis]`` and w = ``pts[:, w_axis]`` taken from the
    UNROUNDED points (THOR: ``points[idxes, ...]``), Δ = ``np.diff`` with its last value repeated. Points of
    single-point lines keep 0.

    ``compat=True`` walks each line in array order (THOR); ``False`` sorts it by u and merges equal u (mean w and
    curvature), so that no division by a zero Δu occurs."""
    g = np.zeros(len(pts))
    order = np.argsort(keys, kind="stable")  # groups of equal rounded coordinate, array order inside
    ks = keys[order]
    bounds = np.flatnonzero(np.diff(ks) != 0) + 1
    if compat:
        # Every line of >= 2 points in one vectorised pass: segment_gradient is np.gradient per line and
        # segment_diff_last the Δ with its last value repeated, bit for bit (~3.5x faster than the loop below).
        starts = np.concatenate([[0], bounds]).astype(np.int64)
        lens = np.diff(np.append(starts, len(order)))
        keep = lens >= 2
        idx = order[np.repeat(keep, lens)]
        if len(idx):
            seg = np.cumsum(lens[keep]) - lens[keep]
            u, w = pts[idx, u_axis], pts[idx, w_axis]
            with np.errstate(invalid="ignore", divide="ignore"):
                g[idx] = segment_gradient(curv[idx], u, seg) * (segment_diff_last(u, seg) / segment_diff_last(w, seg))
        return g
    for grp in np.split(order, bounds):  # compat=False: each line sorted by u, equal u merged
        if len(grp) < 2:
            continue
        u, w, c = pts[grp, u_axis], pts[grp, w_axis], curv[grp]
        su = np.argsort(u, kind="stable")
        u, w, c = u[su], w[su], c[su]
        uu, inv = np.unique(u, return_inverse=True)
        if len(uu) < 2:
            continue
        cnt = np.bincount(inv)
        c_m = np.bincount(inv, c) / cnt
        w_m = np.bincount(inv, w) / cnt
        u, w, c = uu, w_m, c_m
        du = np.diff(u)
        du = np.append(du, du[-1])
        dw = np.diff(w)
        dw = np.append(dw, dw[-1])
        with np.errstate(invalid="ignore", divide="ignore"):
            val = np.gradient(c, u) * (du / dw)
        g[grp[su]] = val[inv]
    return g


def face_flow(points: np.ndarray, face: int, radius: float = 0.05, compat: bool = True) -> float:
    """THOR's curvature "flow" of one face's points (N, 3) (scaled, translated flatT frame; spec §6.4 step 21).

    Curvature per point from its radius neighbourhood; gradients along the two families of lines of equal
    rounded (2-decimal) coordinate, with u and w the unrounded coordinates; flow = IQR(|grads1 + grads2|).
    9999 for an empty face. The points are used in the given order (THOR walks each line in array order).

    ``compat=True`` can return NaN or inf for degenerate faces (equal u or w values on a line, as in THOR);
    :func:`view_facts` turns a NaN flow into a :class:`~thor2exp.errors.DegenerateFlow` skip.
    """
    if len(points) == 0:
        return FLOW_EMPTY
    pts = np.asarray(points, dtype=np.float64)
    curv = _face_curvature(pts, radius, compat)
    pr = np.round(pts, 2)
    (l1, u1), (l2, u2), w = _FLOW_AXES[face % 3]
    g1 = _line_gradients(pts, pr[:, l1], curv, u1, w, compat)
    g2 = _line_gradients(pts, pr[:, l2], curv, u2, w, compat)
    with np.errstate(invalid="ignore"):
        mag = np.abs(g1 + g2)
    if compat:
        return _iqr(mag)
    mag = mag[np.isfinite(mag)]
    return _iqr(mag) if len(mag) else FLOW_EMPTY


def _iqr(x: np.ndarray) -> float:
    """``scipy.stats.iqr`` (75th − 25th percentile, linear interpolation, NaN propagates) without importing stats."""
    if len(x) == 0 or np.isnan(x).any():
        return float("nan")
    with np.errstate(invalid="ignore"):
        q75, q25 = np.percentile(x, [75.0, 25.0])
        return float(q75 - q25)


# ---------------------------------------------------------------------------------------------------------

def view_facts(flat: np.ndarray, n_layers: int, need_to_flip: bool, params: FactsParams = FactsParams(),
               flip_counts: tuple[int, int] = (0, 0), max_layers: int = 7,
               normals: np.ndarray | None = None, input_index: np.ndarray | None = None) -> ViewFacts:
    """The view facts of one aligned object (spec §6.4 steps 15-22).

    ``flat``: (N + 2, 3) float64 THOR's flatT (object rows + cam1 + cam2; scaled units, translated).
    ``n_layers``: the object's slice count; ``max_layers``: the library's layer count (THOR 7; the chosen layer
    is clamped to max_layers − 1). ``flip_counts``: boundary points at the (low, high) x ends (for the
    symmetric layer rule). ``normals`` may be given to skip the estimate: one per labelled row, i.e. (N, 3) or
    (ceil(N / normal_stride), 3), oriented towards cam2. ``input_index`` (N,) int: the row of the object's input
    cloud that each object row of ``flat`` came from (``describe_cloud``'s sort permutation); with
    ``params.point_order="cloud"`` the flow rule walks the face points in that order (None: ``flat``'s rows are in
    input order already). Raises :class:`~thor2exp.errors.DegenerateFlow` if the flow rule gives a NaN flow.
    """
    flat = np.asarray(flat, dtype=np.float64)
    obj = flat[:-2]
    cam1, cam2 = flat[-2], flat[-1]
    step = params.normal_stride  # > 1: approximate, every step-th object row queried, all rows searched
    v = cam2 - cam1
    v = v / np.linalg.norm(v)
    ang = math.pi - np.arccos(np.clip(REFERENCE_NORMALS @ v, -1.0, 1.0))
    sel = int(np.argmin(ang))
    ext = col_max(obj) - col_min(obj)
    area_by_axis = (ext[1] * ext[2], ext[0] * ext[2], ext[0] * ext[1])
    # Areas depend only on the axes of the kept faces (faces f and f + 3 share one), so the return code is known
    # before any normal is estimated.
    axes = [sel % 3] + [f for f in range(3) if f != sel % 3]
    areas = tuple(float(area_by_axis[a]) for a in axes)
    code = cmp3(*areas, tol=params.area_tolerance)
    flow_needed = needs_flow(code, areas)
    counts = keep = flows = None
    if flow_needed or params.face_labels == "always":
        if normals is None:
            normals = estimate_normals(flat, params.knn, cam2, params.knn_backend, n_query=len(obj), stride=step)
        rows = np.arange(0, len(obj), step)  # the labelled object rows
        labels = face_labels(normals[:len(rows)])
        counts = np.bincount(labels, minlength=6)
        keep = [sel] + [f if counts[f] > counts[f + 3] else f + 3 for f in axes[1:]]
        if flow_needed:
            if params.point_order == "cloud" and input_index is not None:
                walk = np.argsort(np.asarray(input_index)[rows], kind="stable")  # labelled rows in input order
                rows, labels = rows[walk], labels[walk]
            flows = tuple(face_flow(obj[rows[labels == f]], f, params.flow_radius, params.flow_compat)
                          for f in keep)
            if any(math.isnan(x) for x in flows):
                raise DegenerateFlow(
                    f"the flow rule gave NaN for kept faces {keep} (flows {flows}): a face has repeated coordinates "
                    "on one of its lines, so THOR's model-set choice is undefined",
                    code=code, faces=tuple(keep))
    sets = choose_model(code, areas, flows)
    low, high = flip_counts
    l = select_layer(n_layers, need_to_flip, max_layers, occluded_any_end=(low > 0 or high > 0),
                     rule=params.layer_rule)
    return ViewFacts(return_code=code, model_sets=sets, face_areas=areas,
                     kept_faces=None if keep is None else tuple(keep),
                     face_counts=None if counts is None else tuple(int(c) for c in counts), selected_face=sel,
                     extent=tuple(float(e) for e in ext), layers=l + 1, n_layers=int(n_layers),
                     need_to_flip=bool(need_to_flip), flows=flows)
