"""Frame + instance masks + intrinsics -> per-object TOPS / TOPS2 descriptors and view facts (one call).

Test path (spec §6.2-§6.4), each object independently::

    from thor2exp.describe import DescribeParams, describe_frame
    res = describe_frame(rgb, depth_m, labels, Intrinsics.uwis(), DescribeParams(), palette=net)
    for d in res.objects:   d.instance_id, d.images (7, 32, 32), d.embeddings (7, n_c, 31), d.view.model_sets
    for k, skip in res.skipped:   skip.reason   # typed ObjectSkip, count them with SkipCounter

Training path (spec §2.3 proposal, §3.1, §4.1): ``describe_synthetic_view(rgb, depth_m, intrinsics, params)``
-> one :class:`ObjectDescriptor` per flip augmentation. Users with their own clouds call :func:`describe_cloud`.

Depth is metres (float; NaN or 0 invalid); readers convert millimetres. See ``docs/descriptors.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from .camera import Intrinsics
from .descriptors import DescriptorParams, compute_descriptors
from .descriptors.features import layer_features
from .errors import ConfigError, EmptyMask, ObjectSkip
from .geometry import (
    CloudParams,
    FactsParams,
    FrameWindow,
    ObjectCloud,
    SyntheticParams,
    ViewFacts,
    ViewParams,
    align_object,
    align_synthetic,
    instance_boxes,
    synthetic_points,
    view_facts,
    window_cloud,
)
from .geometry.checks import FrameInputError, check_frame

__all__ = [
    "DESCRIBE_VERSION",
    "DescribeParams",
    "ObjectDescriptor",
    "FrameResult",
    "describe_frame",
    "describe_window",
    "describe_cloud",
    "describe_synthetic_view",
    "canonical_order",
]


#: Version of what this module computes for given parameters. Bump it whenever a code change alters any
#: descriptor, view fact or skip for the same inputs and parameters: it enters the descriptor cache keys, so
#: entries computed by older code are not reused. 2: planar clouds get a 2-D-hull OBB instead of a skip.
#: 3: the flow rule takes u and w from the unrounded points (THOR's getGrad), a NaN flow is a DegenerateFlow skip,
#: and the view facts' 0-based ``layer`` became the 1-based ``layers`` (the L of X_L) in the cached records.
#: 4: the flow rule's curvature sums the pairs' differences once (equal to rounding) and the normals come from
#: Open3D's own estimate_normals (equal to rounding): flows move in their last bits.
DESCRIBE_VERSION = 4


@dataclass(frozen=True)
class DescribeParams:
    """Every parameter from a frame to descriptors (config group ``descriptor``; keys = these field names).

    * ``cloud``: object-cloud construction and filters (:class:`~thor2exp.geometry.CloudParams`, §6.2).
    * ``view``: view normalisation, σ_s, tilt (:class:`~thor2exp.geometry.ViewParams`, §3.2, §6.3).
    * ``synthetic``: the training-view path (:class:`~thor2exp.geometry.SyntheticParams`, §2-§4.1).
    * ``facts``: faces / areas / model sets / layer (:class:`~thor2exp.geometry.FactsParams`, §6.4).
    * ``descriptors``: slicing, diagrams, images, TOPS2 (:class:`~thor2exp.descriptors.DescriptorParams`);
      its ``max_layers`` (THOR 7) fixes the padded size of every :class:`ObjectDescriptor` and the layer clamp.
    * ``compute_facts``: compute :class:`~thor2exp.geometry.ViewFacts` at test time (needs the KNN normals).
    """

    cloud: CloudParams = field(default_factory=CloudParams)
    view: ViewParams = field(default_factory=ViewParams)
    synthetic: SyntheticParams = field(default_factory=SyntheticParams)
    facts: FactsParams = field(default_factory=FactsParams)
    descriptors: DescriptorParams = field(default_factory=DescriptorParams)
    compute_facts: bool = True

    def __post_init__(self) -> None:
        for name, cls in (("cloud", CloudParams), ("view", ViewParams), ("synthetic", SyntheticParams),
                          ("facts", FactsParams), ("descriptors", DescriptorParams)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"descriptor.{name} must be a {cls.__name__}, "
                                  f"got {type(getattr(self, name)).__name__}")
        if self.descriptors.max_layers is None:
            raise ConfigError("descriptor.descriptors.max_layers must be an integer here (THOR: 7): every "
                              "ObjectDescriptor is padded to that many layers.")
        if not isinstance(self.compute_facts, bool):
            raise ConfigError("descriptor.compute_facts must be true or false.")

    @property
    def max_layers(self) -> int:
        return int(self.descriptors.max_layers)


@dataclass(frozen=True, eq=False)
class ObjectDescriptor:
    """TOPS / TOPS2 of one object view.

    Attributes
    ----------
    instance_id:
        Label value k of the instance (0 for a synthetic view or a user cloud without one).
    images:
        (max_layers, 32, 32) float64 persistence images (birth-major), layers beyond ``n_layers`` = ones (§4.5).
    embeddings:
        (max_layers, n_c, n_s_max) float64 colour embeddings E^i, zero beyond ``n_layers`` (A14); ``None`` without a
        colour network.
    n_layers:
        The object's true slice count (may exceed max_layers; only the first max_layers are stored).
    need_to_flip:
        The test-time occlusion flip (§6.3 step 11); False on the training path.
    view:
        :class:`~thor2exp.geometry.ViewFacts` at test time (None when ``compute_facts`` is off, and on the
        training path).
    augmentation:
        Training flip augmentation 0..3 (§4.1 step 3); None at test time.
    """

    instance_id: int
    images: np.ndarray
    embeddings: np.ndarray | None
    n_layers: int
    need_to_flip: bool
    view: ViewFacts | None
    augmentation: int | None = None

    def tops(self, layers: int | None = None) -> np.ndarray:
        """TOPS_L vector (1024·L,) float64 of the first L stored layers (L = ``layers``, 1-based; default
        max_layers), by :func:`thor2exp.descriptors.features.layer_features`."""
        return layer_features(self.images, self._layers(layers), None, "tops", dtype=np.float64)

    def tops2(self, layers: int | None = None) -> np.ndarray:
        """TOPS2_L vector: PI_0, E_0, PI_1, E_1, ... (A13), (L·(1024 + n_c·n_s_max),) float64."""
        if self.embeddings is None:
            raise ValueError("no colour embeddings: describe with a palette (colour network) to get TOPS2")
        return layer_features(self.images, self._layers(layers), self.embeddings, "tops2", dtype=np.float64)

    def _layers(self, layers: int | None) -> int:
        L = len(self.images) if layers is None else int(layers)
        if not 1 <= L <= len(self.images):
            raise ValueError(f"layers must be in 1..{len(self.images)}, got {L}")
        return L


@dataclass(frozen=True)
class FrameResult:
    """Everything :func:`describe_frame` produced: described objects and typed skips ``(instance_id, skip)``."""

    objects: list[ObjectDescriptor]
    skipped: list[tuple[int, ObjectSkip]]


def _pad(images: np.ndarray, embeddings: np.ndarray | None, max_layers: int) -> tuple[np.ndarray, np.ndarray | None]:
    n = min(len(images), max_layers)
    img = np.ones((max_layers,) + images.shape[1:], dtype=np.float64)
    img[:n] = images[:n]
    emb = None
    if embeddings is not None:
        emb = np.zeros((max_layers,) + embeddings.shape[1:], dtype=np.float64)
        emb[:n] = embeddings[:n]
    img.setflags(write=False)
    if emb is not None:
        emb.setflags(write=False)
    return img, emb


def _stable_argsort(x: np.ndarray) -> np.ndarray:
    """``np.argsort(x, kind="stable")`` of a 1-D float array, the same permutation, by one integer sort.

    Every value gets a coarse integer key ``floor((x - min) * 2^(c-1) / span)`` (monotone in x, equal x give equal
    keys, -0.0 and 0.0 included) packed above its index; ``np.sort`` of the packed int64 (a SIMD sort, several
    times faster than the stable float argsort, a timsort) orders by (key, index), so equal x keep index order.
    Only distinct x sharing a key (2^-(c-1) of the span) can come out of x order: then the runs of equal keys are
    re-sorted stably by x.
    """
    n = len(x)
    if n < 2:
        return np.arange(n)
    b = max(1, (n - 1).bit_length())  # bits of the index
    c = 61 - b  # bits of the key: key <= 2^(c-1) (1 + 4 eps) < 2^c, packed < 2^61
    lo, hi = x.min(), x.max()
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        span = hi - lo
        scale = 2.0 ** (c - 1) / span
    if not (span > 0 and np.isfinite(span) and np.isfinite(scale)):  # all equal, overflow or NaN: plain argsort
        return np.argsort(x, kind="stable")
    key = x - lo  # fl(x - lo) <= fl(hi - lo) = span, monotone
    key *= scale
    packed = key.astype(np.int64)  # truncation = floor for key >= 0
    packed <<= b
    packed |= np.arange(n)
    packed.sort()
    order = packed & ((1 << b) - 1)
    xs = x[order]
    if (xs[1:] < xs[:-1]).any():
        packed >>= b  # the sorted keys
        tie = packed[1:] == packed[:-1]
        pos = np.flatnonzero(np.concatenate(([False], tie)) | np.concatenate((tie, [False])))
        sub = order[pos]
        order[pos] = sub[np.argsort(x[sub], kind="stable")]
    return order


def canonical_order(cloud: ObjectCloud) -> ObjectCloud:
    """The same cloud with rows sorted lexicographically by (x, y, z, boundary, r, g, b).

    Every downstream step is a function of the point SET, but float sums (centroids, covariances) depend on the
    row order at the ulp level; sorting first makes :func:`describe_cloud` exactly point-order invariant.
    """
    return _apply_order(cloud, canonical_permutation(cloud))


def canonical_permutation(cloud: ObjectCloud) -> np.ndarray | None:
    """The row permutation of :func:`canonical_order` (sorted row i = ``cloud`` row ``order[i]``), or None when the
    rows are sorted already."""
    p, c, b = cloud.points, cloud.colors, cloud.boundary
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    order = _stable_argsort(x)  # == np.argsort(x, kind="stable") (tested)
    xs = x[order]
    tie = xs[1:] == xs[:-1]
    if len(order) > 1 and tie.any():  # equal x somewhere: sort by (x, y, z)
        # Only the runs of equal x need reordering: sort just their rows by (y, z). The positions of the runs
        # are contiguous and x-sorted, ties keep input order (both sorts are stable), so this equals
        # ``np.lexsort((z, y, x))`` of all rows exactly. Most runs are pairs (i, i + 1): a stable sort of a pair
        # swaps it iff (y, z) decreases; the longer runs are lexsorted.
        edge = np.diff(np.concatenate(([0], tie.view(np.int8), [0])))
        first, last = np.flatnonzero(edge == 1), np.flatnonzero(edge == -1)  # run bounds (sorted positions)
        two = last - first == 1
        i = first[two]
        u, v = order[i], order[i + 1]
        same_y = y[u] == y[v]
        swap = (y[u] > y[v]) | (same_y & (z[u] > z[v]))
        order[i[swap]], order[i[swap] + 1] = v[swap], u[swap]
        dup = (same_y & (z[u] == z[v])).any()  # duplicate points (only possible within a run)
        if not dup and not two.all():
            f, n_run = first[~two], (last - first + 1)[~two]
            pos = np.repeat(f - (np.cumsum(n_run) - n_run), n_run) + np.arange(int(n_run.sum()))  # ragged ranges
            sub = order[pos]
            sub = sub[np.lexsort((z[sub], y[sub], x[sub]))]
            order[pos] = sub
            ps = p[sub]
            dup = (ps[1:] == ps[:-1]).all(axis=1).any()  # consecutive rows of different runs differ in x
        if dup:  # full ties: the 7-key order
            order = np.lexsort((c[:, 2], c[:, 1], c[:, 0], b, p[:, 2], p[:, 1], p[:, 0]))
    if np.array_equal(order, np.arange(len(order))):
        return None
    return order


def _apply_order(cloud: ObjectCloud, order: np.ndarray | None) -> ObjectCloud:
    if order is None:
        return cloud
    p, c, b = cloud.points, cloud.colors, cloud.boundary
    # np.take of whole rows is ~3x faster than p[order] on (N, 3); fresh arrays, frozen in place. A permutation of
    # a checked cloud passes the cloud checks: built without them (and without copies).
    rows = (np.take(p, order, axis=0), np.take(c, order, axis=0), b[order])
    for a in rows:
        a.setflags(write=False)
    return (ObjectCloud.from_checked if isinstance(cloud, ObjectCloud) else ObjectCloud)(*rows, cloud.instance_id)


def describe_cloud(cloud: ObjectCloud, params: DescribeParams = DescribeParams(), palette: Any = None
                   ) -> ObjectDescriptor:
    """Descriptors and view facts of one metric camera-frame object cloud (test path, spec §6.3-§6.4).

    ``cloud`` is used as it is (no voxel / radius filtering: :func:`~thor2exp.geometry.object_cloud` or
    :func:`~thor2exp.geometry.filter_object_points` do that). Its rows are sorted first (:func:`canonical_order`),
    so nothing depends on their order except the flow rule with ``facts.point_order=cloud``, which walks the
    points in the order given. ``palette``: a colour network (``phi``, ``set_ids``,
    ``set_phi``, ``delta``) for TOPS2, or None. Raises an ``ObjectSkip`` subclass for degenerate objects.
    """
    if not isinstance(cloud, ObjectCloud):
        raise FrameInputError(f"describe_cloud needs an ObjectCloud, got {type(cloud).__name__}")
    order = canonical_permutation(cloud)
    cloud = _apply_order(cloud, order)
    aligned = align_object(cloud, params.view)
    d = compute_descriptors(aligned.points, aligned.colors if palette is not None else None, palette,
                            params.descriptors, test_time=True)
    facts = None
    if params.compute_facts:
        # point_order=cloud: the flow rule walks the points in the input cloud's order (THOR's order for clouds
        # built with cloud.voxel_order=open3d); ``order`` maps each sorted row back to its input row.
        facts = view_facts(aligned.flat, d.n_layers, aligned.need_to_flip, params.facts, aligned.flip_counts,
                           max_layers=params.max_layers, input_index=order)
    images, emb = _pad(d.images, d.embeddings, params.max_layers)
    return ObjectDescriptor(instance_id=cloud.instance_id, images=images, embeddings=emb, n_layers=int(d.n_layers),
                            need_to_flip=bool(aligned.need_to_flip), view=facts)


def describe_window(window: FrameWindow, instance_id: int, intrinsics: Intrinsics,
                    params: DescribeParams = DescribeParams(), palette: Any = None) -> ObjectDescriptor | ObjectSkip:
    """One instance of a frame, from its :class:`~thor2exp.geometry.FrameWindow`: cloud -> descriptors + facts.

    Returns the ``ObjectSkip`` instead of raising it (the per-object outcome of :func:`describe_frame` and of
    :class:`~thor2exp.describer.FrameDescriber`'s workers); other errors propagate.
    """
    try:
        cloud = window_cloud(window, instance_id, intrinsics, params.cloud)
        return describe_cloud(cloud, params, palette)
    except ObjectSkip as e:
        return e


def describe_frame(rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray, intrinsics: Intrinsics,
                   params: DescribeParams = DescribeParams(), palette: Any = None,
                   instance_ids: Iterable[int] | None = None, threads: int = 1) -> FrameResult:
    """Describe every instance of a labelled RGB-D frame independently (spec §6.2-§6.4).

    Parameters
    ----------
    rgb:
        (H, W, 3) uint8 sRGB.
    depth_m:
        (H, W) float metres aligned to ``rgb``; NaN or 0 = invalid.
    labels:
        (H, W) integer instance ids, 0 = background.
    intrinsics:
        :class:`~thor2exp.camera.Intrinsics` of the image (size must match).
    params:
        :class:`DescribeParams`.
    palette:
        Colour network for TOPS2 (None: TOPS only, ``embeddings`` None).
    instance_ids:
        The ids to describe (default: every id > 0 present, ascending). An id absent from ``labels`` is
        reported as an ``EmptyMask`` skip.
    threads:
        Objects described concurrently by a thread pool. Most of the per-object work is short NumPy / Qhull /
        OpenCV calls that hold the GIL, so threads gain little; for speed use
        :class:`~thor2exp.describer.FrameDescriber` (a persistent pool of worker processes, same results). The
        result does not depend on it: objects are independent and returned in id order.

    Returns
    -------
    :class:`FrameResult`: ``objects`` in id order, ``skipped`` = [(id, ObjectSkip)] (EmptyMask, NoValidDepth,
    TooFewPoints, DegenerateGeometry, RasterOverflow, ExtentOverflow, EmptyDiagram, DegenerateFlow).
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise FrameInputError(f"threads={threads!r} must be an integer >= 1")
    rgb, depth_m, labels, boxes, ids = frame_plan(rgb, depth_m, labels, intrinsics, instance_ids)
    return describe_planned(rgb, depth_m, labels, intrinsics, boxes, ids, params, palette, threads)


def describe_planned(rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray, intrinsics: Intrinsics,
                     boxes: dict[int, tuple[int, int, int, int]], ids: Sequence[int],
                     params: DescribeParams = DescribeParams(), palette: Any = None, threads: int = 1
                     ) -> FrameResult:
    """:func:`describe_frame` after its :func:`frame_plan` (checked arrays, boxes, ids): the per-object part."""

    def one(k: int) -> ObjectDescriptor | ObjectSkip:
        if k not in boxes:
            return missing_instance(k)
        # The whole frame as the window (no copy); FrameDescriber ships cropped windows, with the same result.
        window = FrameWindow(rgb, depth_m, labels, (0, 0), labels.shape, boxes[k])
        return describe_window(window, k, intrinsics, params, palette)

    if threads > 1 and len(ids) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=min(threads, len(ids))) as pool:
            futures = {i: pool.submit(one, ids[i]) for i in largest_first(ids, boxes)}
            outcomes = [futures[i].result() for i in range(len(ids))]
    else:
        outcomes = [one(k) for k in ids]
    return frame_result(ids, outcomes)


# -- the per-frame bookkeeping shared with thor2exp.describer.FrameDescriber ----------------------------------------
def frame_plan(rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray, intrinsics: Intrinsics,
               instance_ids: Iterable[int] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                             dict[int, tuple[int, int, int, int]], list[int]]:
    """Checked frame arrays, the instances' bounding boxes and the ids to describe (default: all, ascending)."""
    rgb, depth_m, labels = check_frame(rgb, depth_m, labels, intrinsics)
    boxes = instance_boxes(labels)
    if instance_ids is None:
        return rgb, depth_m, labels, boxes, sorted(boxes)
    ids = [int(k) for k in instance_ids]
    bad = [k for k in ids if k <= 0]
    if bad:
        raise FrameInputError(f"instance_ids must be label values > 0 (0 is background), got {bad}")
    return rgb, depth_m, labels, boxes, ids


def missing_instance(k: int) -> EmptyMask:
    """The skip of a requested id that has no pixel in the label image."""
    return EmptyMask(f"instance {k} has no pixel in the label image", instance_id=k)


def largest_first(ids: Sequence[int], boxes: dict[int, tuple[int, int, int, int]]) -> list[int]:
    """Positions into ``ids``, largest bounding-box area first (absent ids last): the order that keeps parallel
    workers evenly loaded. Results are collected back in id order, so the output does not depend on it."""
    def area(k: int) -> int:
        b = boxes.get(k)
        return 0 if b is None else (b[1] - b[0]) * (b[3] - b[2])

    return sorted(range(len(ids)), key=lambda i: -area(ids[i]))


def frame_result(ids: Sequence[int], outcomes: Sequence[ObjectDescriptor | ObjectSkip]) -> FrameResult:
    """The :class:`FrameResult` of per-id outcomes (in id order)."""
    objects = [o for o in outcomes if isinstance(o, ObjectDescriptor)]
    skipped = [(k, o) for k, o in zip(ids, outcomes) if isinstance(o, ObjectSkip)]
    return FrameResult(objects=objects, skipped=skipped)


def describe_synthetic_view(rgb: np.ndarray, depth_m: np.ndarray, intrinsics: Intrinsics | None,
                            params: DescribeParams = DescribeParams(), palette: Any = None) -> list[ObjectDescriptor]:
    """One synthetic training view -> one :class:`ObjectDescriptor` per flip augmentation (spec §3.1, §4.1).

    ``rgb`` (H, W, 3) uint8; ``depth_m`` (H, W) float metres, 0 / NaN = background (or the raw depth buffer
    with ``params.synthetic.backprojection="authors"``). No outlier removal, no persistence filter, no view
    facts. ``instance_id`` = 0 and ``augmentation`` = 0..3 on the results.
    """
    pts, cols = synthetic_points(rgb, depth_m, intrinsics, params.synthetic, params.view.scale)
    out = []
    for a in align_synthetic(pts, cols, params.view, params.synthetic):
        d = compute_descriptors(a.points, a.colors if palette is not None else None, palette, params.descriptors,
                                test_time=False)
        images, emb = _pad(d.images, d.embeddings, params.max_layers)
        out.append(ObjectDescriptor(instance_id=0, images=images, embeddings=emb, n_layers=int(d.n_layers),
                                    need_to_flip=False, view=None, augmentation=a.augmentation))
    return out
