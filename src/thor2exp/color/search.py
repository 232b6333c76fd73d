"""Exact HyAB nearest-neighbour and radius searches, using a Euclidean k-d tree only as a pre-filter.

Why this is exact: for CIELAB vectors, Euclidean <= HyAB <= sqrt(2) · Euclidean. So

* every point within HyAB ``r`` of a query is within Euclidean ``r`` of it (radius pre-filter), and
* if the k Euclidean-nearest candidates of a query contain one at HyAB ``h`` and the k-th candidate is at
  Euclidean distance ``d_k > h``, then no point outside the candidates can be at HyAB ``<= h`` (it is at
  Euclidean ``>= d_k``, hence HyAB ``>= d_k > h``). Queries that cannot be certified this way are searched again
  with twice as many candidates, until certified or until every point of the tree was a candidate.

Floating-point rounding is absorbed by a relative slack ``SLACK`` on every pre-filter bound (the bounds are
widened, never narrowed), and all final decisions compare freshly computed float64 HyAB values, so the results
do not depend on ``k`` or on the number of worker threads. Ties at equal HyAB go to the lowest reference index.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .lab import hyab

#: Relative widening of Euclidean pre-filter bounds (covers rounding in the tree's and our distance sums).
SLACK = 1e-9


def hyab_radius_pairs(lab: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All unordered pairs (i < j) of ``lab`` (N, 3) with HyAB <= ``eps``.

    Returns ``(i, j, d)``: (P,) intp, (P,) intp, (P,) float64 HyAB distances, sorted by (i, j).
    Pre-filter: Euclidean radius ``eps · (1 + SLACK)`` (a superset, since Euclidean <= HyAB).
    """
    lab = np.asarray(lab, dtype=np.float64)
    if lab.shape[0] < 2:
        z = np.zeros(0, dtype=np.intp)
        return z, z.copy(), np.zeros(0, dtype=np.float64)
    pairs = cKDTree(lab).query_pairs(r=eps * (1.0 + SLACK), output_type="ndarray")
    if pairs.shape[0] == 0:
        z = np.zeros(0, dtype=np.intp)
        return z, z.copy(), np.zeros(0, dtype=np.float64)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    i = pairs[order, 0].astype(np.intp)
    j = pairs[order, 1].astype(np.intp)
    d = hyab(lab[i], lab[j])
    keep = d <= eps
    return i[keep], j[keep], d[keep]


def nearest_hyab(
    ref_lab: np.ndarray,
    query_lab: np.ndarray,
    max_dist: float = np.inf,
    tree: cKDTree | None = None,
    exclude: np.ndarray | None = None,
    k: int = 4,
    workers: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact HyAB nearest reference point of each query, among those within HyAB ``max_dist``.

    ``ref_lab``: (R, 3) float64; ``query_lab``: (M, 3) float64; ``tree``: a ``cKDTree(ref_lab)`` to reuse;
    ``exclude``: optional (M,) reference index to ignore per query (e.g. the query itself; -1 = none).
    Returns ``(dist, index)``: (M,) float64 HyAB distance (inf where none) and (M,) intp reference index
    (-1 where no reference point is within ``max_dist``). Ties go to the lowest reference index.
    See the module docstring for why the Euclidean pre-filter makes this exact.
    """
    ref_lab = np.asarray(ref_lab, dtype=np.float64)
    query_lab = np.asarray(query_lab, dtype=np.float64)
    m = query_lab.shape[0]
    best_d = np.full(m, np.inf)
    best_i = np.full(m, -1, dtype=np.intp)
    n_ref = ref_lab.shape[0]
    if m == 0 or n_ref == 0:
        return best_d, best_i
    if tree is None:
        tree = cKDTree(ref_lab)
    bound = max_dist * (1.0 + SLACK) if np.isfinite(max_dist) else np.inf
    todo = np.arange(m)
    kk = max(1, min(int(k) + (exclude is not None), n_ref))
    while todo.size:
        q = query_lab[todo]
        d_e, j = tree.query(q, k=kk, distance_upper_bound=bound, workers=workers)
        d_e = d_e.reshape(todo.size, kk)
        j = j.reshape(todo.size, kk)
        found = np.isfinite(d_e)
        jj = np.where(found, j, 0)
        h = hyab(q[:, None, :], ref_lab[jj])
        valid = found & (h <= max_dist)
        if exclude is not None:
            valid &= jj != exclude[todo][:, None]
        h = np.where(valid, h, np.inf)
        hmin = h.min(axis=1)
        # lowest reference index among the candidates at the minimum HyAB
        tie = valid & (h == hmin[:, None])
        cand = np.where(tie, jj, np.iinfo(np.intp).max).min(axis=1)
        # certified: the tree returned fewer than kk points inside the bound (all of them were examined), or
        # the kk-th Euclidean distance exceeds the best HyAB (nothing unexamined can match or tie it), or the
        # candidates were the whole tree.
        complete = ~found[:, -1]
        beaten = found[:, -1] & (d_e[:, -1] > hmin * (1.0 + SLACK))
        ok = complete | beaten | (kk >= n_ref)
        hit = ok & np.isfinite(hmin)
        best_d[todo[hit]] = hmin[hit]
        best_i[todo[hit]] = cand[hit]
        todo = todo[~ok]
        kk = min(2 * kk, n_ref)
    return best_d, best_i


def max_nn_hyab(lab: np.ndarray, workers: int = 1) -> float:
    """Largest 1-NN HyAB distance within ``lab`` (N >= 2, distinct points): the grid spacing of spec A5."""
    lab = np.asarray(lab, dtype=np.float64)
    if lab.shape[0] < 2:
        raise ValueError("max_nn_hyab needs at least 2 points")
    d, _ = nearest_hyab(lab, lab, exclude=np.arange(lab.shape[0]), workers=workers)
    return float(d.max())
