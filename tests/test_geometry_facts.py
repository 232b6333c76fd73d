"""View facts (§6.4): truth tables of cmp3 / chooseModel / selectLayerForPred, normals vs Open3D, faces, areas."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest

from thor2exp.errors import ConfigError, DegenerateFlow
from thor2exp.geometry import (
    FactsParams,
    ViewFacts,
    choose_model,
    cmp2,
    cmp3,
    estimate_normals,
    face_flow,
    face_labels,
    select_layer,
    view_facts,
)
from thor2exp.testing.geometry import box_surface



def test_cmp2():
    assert cmp2(1.0, 0.8) == 0 and cmp2(0.8, 1.0) == 0  # exactly 20 %: similar (<=)
    assert cmp2(1.0, 0.79) == 1 and cmp2(0.79, 1.0) == 2
    assert cmp2(0.0, 0.0) == 0


# (a1, a2, a3) -> code, covering every branch of spec §6.4 step 20 that can be reached
CMP3_TABLE = [
    ((1.0, 1.0, 1.0), 0),       # all similar
    ((1.0, 1.0, 2.0), 12),      # a1 ~ a2, a3 greater (t == 2, h == 1)
    ((1.0, 1.0, 0.5), 11),      # a1 ~ a2, a3 smaller (t == 1, h == 2)
    ((1.0, 0.85, 0.75), 11),    # o == 0, t == 0, h != 0: a3 < min(a1, a2) -> 11
    ((0.85, 1.0, 0.75), 11),    # o == 0, t == 1, h == 0 -> fallback, a3 smallest -> 11
    ((1.0, 0.85, 1.1), 12),     # o == 0, t == 2, h == 0 -> fallback, a3 not smallest -> 12
    ((0.5, 1.0, 1.0), 21),      # a2 ~ a3, a1 smaller
    ((2.0, 1.0, 1.0), 22),      # a2 ~ a3, a1 greater
    ((1.0, 0.75, 0.85), 22),    # o == 1, t == 0, h == 0 -> fallback, a1 not smallest -> 22
    ((0.75, 1.0, 0.85), 21),    # o == 2, t == 0, h == 0 -> fallback, a1 smallest -> 21
    ((1.0, 0.5, 1.0), 31),      # a1 ~ a3, a2 smaller
    ((1.0, 2.0, 1.0), 32),      # a1 ~ a3, a2 greater
    ((1.0, 2.0, 4.0), 4),       # all different
    ((4.0, 1.0, 2.0), 4),
]


@pytest.mark.parametrize("areas,code", CMP3_TABLE)
def test_cmp3_truth_table(areas, code):
    assert cmp3(*areas) == code


def test_cmp3_every_code_covered():
    assert {c for _, c in CMP3_TABLE} == {0, 11, 12, 21, 22, 31, 32, 4}


@pytest.mark.parametrize("code,sets", [(0, ("front",)), (11, ("front", "side")), (31, ("front", "side")),
                                       (12, ("side", "top")), (32, ("side", "top")), (21, ("top",)),
                                       (22, ("front",))])
def test_choose_model_table(code, sets):
    assert choose_model(code, (1.0, 1.0, 1.0)) == sets


def test_choose_model_code4_and_flow_rule():
    assert choose_model(4, (4.0, 1.0, 2.0)) == ("front", "side")   # a1 the largest
    assert choose_model(4, (1.0, 4.0, 2.0)) == ("side", "top")     # a1 the smallest
    assert choose_model(4, (2.0, 4.0, 1.0), (0.1, 0.5, 0.3)) == ("side", "top")   # camera face: min flow
    assert choose_model(4, (2.0, 4.0, 1.0), (0.6, 0.5, 0.3)) == ("front", "side")
    assert choose_model(4, (2.0, 4.0, 1.0), (9999.0, 9999.0, 9999.0)) == ("side", "top")
    # Python min semantics as in THOR: a NaN camera-face flow never equals the min
    assert choose_model(4, (2.0, 4.0, 1.0), (float("nan"), 1.0, 2.0)) == ("front", "side")
    assert choose_model(4, (2.0, 4.0, 1.0), (1.0, float("nan"), 2.0)) == ("side", "top")
    with pytest.raises(ValueError):
        choose_model(4, (2.0, 4.0, 1.0))
    with pytest.raises(ValueError):
        choose_model(14, (1.0, 1.0, 1.0))


def test_select_layer():
    assert select_layer(4, True) == 3       # occluded at the low-x end: the reduced model
    assert select_layer(4, False) == 6      # otherwise the 7-layer model
    assert select_layer(9, True) == 6       # clamp (THOR would crash)
    assert select_layer(0, True) == 0
    assert select_layer(3, False, occluded_any_end=True, rule="symmetric") == 2
    assert select_layer(3, True, occluded_any_end=False, rule="symmetric") == 6
    assert select_layer(5, True, max_layers=4) == 3


def test_face_labels_ties_to_lower_id():
    n = np.array([[1, 0, 0], [0, -1, 0], [0.6, 0.6, 0], [-0.6, 0, -0.6], [0, 0, 1.0]])
    np.testing.assert_array_equal(face_labels(n), [0, 4, 0, 3, 2])


def test_normals_match_open3d(rng):
    # A generic curved patch + a tilted plane (no KNN distance ties), markers appended as in flatT.
    u, v = rng.uniform(-1, 1, (2, 1500))
    patch = np.c_[u, v, 0.3 * np.sin(2 * u) * np.cos(v)]
    plane = np.c_[rng.uniform(-1, 1, (500, 2)), np.zeros(500)] @ np.array([[1, 0, 0.3], [0, 1, 0.2], [0, 0, 1]]).T
    rows = np.vstack([patch, plane + [0, 0, 2.0], [[0, 0, -4.1], [0, 0, -4.0]]])
    cam = rows[-1]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rows))
    pc.estimate_normals()
    pc.orient_normals_towards_camera_location(cam)
    ref = np.asarray(pc.normals)
    # the vectorised PCA (scipy KNN, and Open3D's KNN with a stride) and Open3D's own routine (the default)
    for mine in (estimate_normals(rows, 30, cam, "scipy"), estimate_normals(rows, 30, cam, "open3d", stride=2),
                 estimate_normals(rows, 30, cam)):
        sub = ref[:: 2 if len(mine) < len(ref) else 1]
        cos = np.abs(np.sum(mine * sub, axis=1))
        assert np.all(cos > 1 - 1e-9)
        # orientation: same sign wherever the normal is not perpendicular to the camera direction
        facing = np.abs(np.sum(sub * (cam - rows[:: 2 if len(mine) < len(ref) else 1]), axis=1)) > 1e-6
        assert np.all(np.sum(mine * sub, axis=1)[facing] > 0)
    assert np.array_equal(face_labels(estimate_normals(rows, 30, cam, "scipy")), face_labels(ref))


def test_normals_degenerate_neighbourhoods():
    line = np.c_[np.linspace(0, 1, 40), np.zeros(40), np.zeros(40)]
    same = np.zeros((10, 3))
    for backend in ("open3d", "scipy"):
        n = estimate_normals(line, 30, backend=backend)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
        np.testing.assert_allclose(n[:, 0], 0.0, atol=1e-9)  # any direction perpendicular to the line
        np.testing.assert_allclose(estimate_normals(same, 30, backend=backend), np.tile([0, 0, 1.0], (10, 1)))


def _flat_box(extent, cam2, cam1, step=0.02):
    pts = box_surface(extent, step)
    return np.vstack([pts, cam1, cam2])


def test_view_facts_camera_below_code4_front_side():
    ext = (0.6, 0.3, 0.1)
    flat = _flat_box(ext, cam2=(0.3, 0.15, -5.0), cam1=(0.3, 0.15, -5.1))  # looking up: sees the -z face
    f = view_facts(flat, n_layers=5, need_to_flip=False, params=FactsParams(face_labels="always"))
    assert f.selected_face == 5 and f.kept_faces[0] == 5
    assert sorted(k % 3 for k in f.kept_faces) == [0, 1, 2]
    np.testing.assert_allclose(f.extent, ext, atol=1e-12)
    np.testing.assert_allclose(f.face_areas, (0.18, 0.03, 0.06), atol=1e-12)
    assert f.return_code == 4 and f.model_sets == ("front", "side") and f.flows is None
    assert f.layers == 7 and sum(f.face_counts) == len(flat) - 2


def test_view_facts_flow_rule_and_compat_modes():
    ext = (0.6, 0.3, 0.1)
    rng = np.random.default_rng(7)
    flat = _flat_box(ext, cam2=(0.3, -5.0, 0.05), cam1=(0.3, -5.1, 0.05), step=0.03)  # sees -y: a1 = middle area
    flat[:-2] += rng.normal(0.0, 2e-4, flat[:-2].shape)  # a scanned box: no two points share a coordinate
    flat[:-2] -= flat[:-2].min(axis=0)
    f = view_facts(flat, n_layers=4, need_to_flip=True)
    assert f.selected_face == 4
    np.testing.assert_allclose(f.face_areas, (0.06, 0.03, 0.18), atol=2e-3)
    assert f.return_code == 4 and f.flows is not None and len(f.flows) == 3
    assert all(math.isfinite(x) for x in f.flows)
    assert f.model_sets == choose_model(4, f.face_areas, f.flows)
    assert f.layers == 4 and f.need_to_flip  # flipped: THOR's l = n_layers - 1 = 3, i.e. the 4-layer models
    g = view_facts(flat, 4, True, FactsParams(flow_compat=False))
    assert all(math.isfinite(x) for x in g.flows)
    assert g.model_sets == choose_model(4, g.face_areas, g.flows)
    assert ViewFacts.from_dict(g.to_dict()) == g
    assert g.to_dict()["layers"] == 4 and "layer" not in g.to_dict()


def test_view_facts_nan_flow_is_a_typed_skip():
    # An exactly planar grid box: along a line of a face the coordinate w normal to the face never changes, so
    # THOR's Δu/Δw divides by zero and the flows are NaN. THOR would silently take (front, side); we raise.
    flat = _flat_box((0.6, 0.3, 0.1), cam2=(0.3, -5.0, 0.05), cam1=(0.3, -5.1, 0.05), step=0.03)
    with pytest.raises(DegenerateFlow) as e:
        view_facts(flat, n_layers=4, need_to_flip=True)
    assert e.value.reason == "degenerate_flow" and e.value.context["code"] == 4
    # the non-compat flow ignores non-finite gradients and decides
    f = view_facts(flat, 4, True, FactsParams(flow_compat=False))
    assert all(math.isfinite(x) for x in f.flows)


def _reference_flow(points: np.ndarray, face: int, radius: float = 0.05) -> float:
    """Spec §6.4 step 21, evaluated directly, point by point and line by line (getCurvatureKDTreeFaceWGrad +
    getGrad + getGradRep): curvature = 3rd eigenvalue of np.linalg.eig of the unbiased covariance of the radius
    ball / their sum; lines of equal ROUNDED coordinate in array order; u and w from the UNROUNDED points;
    g = np.gradient(curv, u) * (diff(u) / diff(w)) with the last difference repeated; flow = IQR(|g1 + g2|)."""
    from scipy.spatial import KDTree
    from scipy.stats import iqr

    tree = KDTree(points)
    curv = np.zeros(len(points))
    for i, p in enumerate(points):
        m = np.nan_to_num(np.cov(points[tree.query_ball_point(p, radius)].T))
        ev = np.linalg.eig(m)[0]
        if ev.sum() != 0:
            curv[i] = ev[2] / ev.sum()
    rounded = np.round(points, 2)
    line_u_w = {0: ((2, 1), (1, 2), 0), 1: ((2, 0), (0, 2), 1), 2: ((1, 0), (0, 1), 2)}[face % 3]
    grads = []
    for line_axis, u_axis in line_u_w[:2]:
        g = np.zeros(len(points))
        for value in np.unique(rounded[:, line_axis]):
            idx = np.where(rounded[:, line_axis] == value)[0]
            if len(idx) < 2:
                continue
            u, w, c = points[idx, u_axis], points[idx, line_u_w[2]], curv[idx]
            # np.gradient with coordinates u (non-uniform spacing), first order at the ends
            d = np.empty(len(idx))
            d[0] = (c[1] - c[0]) / (u[1] - u[0])
            d[-1] = (c[-1] - c[-2]) / (u[-1] - u[-2])
            for k in range(1, len(idx) - 1):
                h1, h2 = u[k] - u[k - 1], u[k + 1] - u[k]
                d[k] = (-h2 / (h1 * (h1 + h2)) * c[k - 1] + (h2 - h1) / (h1 * h2) * c[k]
                        + h1 / (h2 * (h1 + h2)) * c[k + 1])
            du = np.append(np.diff(u), u[-1] - u[-2])
            dw = np.append(np.diff(w), w[-1] - w[-2])
            g[idx] = d * (du / dw)
        grads.append(g)
    return float(iqr(np.abs(grads[0] + grads[1])))


@pytest.mark.parametrize("face", [0, 4, 2])
def test_face_flow_uses_unrounded_u_and_w(face):
    # A curved face sampled every 4 mm (scaled units): about two points share each rounded (2-decimal) coordinate,
    # so the rounded u of a line repeat (the old rounded-u flow divided by zero: NaN). Shuffled: array order.
    rng = np.random.default_rng(11 + face)
    a, b = np.meshgrid(np.arange(0, 0.16, 0.004), np.arange(0, 0.12, 0.004), indexing="ij")
    a = a.ravel() + rng.normal(0, 3e-4, a.size)
    b = b.ravel() + rng.normal(0, 3e-4, b.size)
    h = 0.01 * np.sin(25 * a) * np.cos(20 * b) + rng.normal(0, 2e-4, a.size)
    axis = face % 3
    pts = np.zeros((a.size, 3))
    pts[:, axis] = h
    pts[:, [k for k in range(3) if k != axis]] = np.c_[a, b]
    pts = pts[rng.permutation(len(pts))]
    r = np.round(pts, 2)
    line, u_axis = {0: (2, 1), 1: (2, 0), 2: (1, 0)}[axis]
    assert any(len(np.unique(r[r[:, line] == v, u_axis])) < np.sum(r[:, line] == v) for v in np.unique(r[:, line]))
    flow = face_flow(pts, face, compat=True)
    assert math.isfinite(flow)
    expected = _reference_flow(pts, face)
    assert flow == pytest.approx(expected, rel=1e-9)
    # the order matters (THOR walks each line in array order): the same points sorted give another flow
    srt = pts[np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))]
    assert face_flow(srt, face, compat=True) == pytest.approx(_reference_flow(srt, face), rel=1e-9)
    assert face_flow(srt, face, compat=True) != pytest.approx(flow, rel=1e-3)


def test_view_facts_point_order_cloud_walks_the_input_order():
    ext = (0.6, 0.3, 0.1)
    rng = np.random.default_rng(5)
    flat = _flat_box(ext, cam2=(0.3, -5.0, 0.05), cam1=(0.3, -5.1, 0.05), step=0.03)
    flat[:-2] += rng.normal(0.0, 2e-4, flat[:-2].shape)
    flat[:-2] -= flat[:-2].min(axis=0)
    perm = rng.permutation(len(flat) - 2)  # flat row i came from input row perm[i]
    inp = np.vstack([flat[:-2][np.argsort(perm)], flat[-2:]])  # the rows in input order
    walked = view_facts(flat, 4, True, FactsParams(point_order="cloud"), input_index=perm)
    direct = view_facts(inp, 4, True)
    assert walked.flows == direct.flows
    # canonical (default) ignores input_index
    assert view_facts(flat, 4, True, input_index=perm).flows == view_facts(flat, 4, True).flows
    assert walked.flows != view_facts(flat, 4, True).flows
    with pytest.raises(ConfigError, match="point_order"):
        FactsParams(point_order="pixel")


def test_facts_params_validation():
    with pytest.raises(ConfigError):
        FactsParams(knn=2)
    with pytest.raises(ConfigError):
        FactsParams(area_tolerance=1.5)
    with pytest.raises(ConfigError):
        FactsParams(layer_rule="both")


def test_normals_backends_and_marker_rows_agree(rng):
    obj = np.c_[rng.uniform(0, 0.3, (800, 2)), 0.01 * rng.normal(size=800)]
    for extra in (np.array([[0.15, 0.15, -2.0], [0.15, 0.15, -1.9]]),   # far markers (the usual case)
                  np.array([[0.1, 0.1, 0.005], [0.2, 0.2, -0.004]])):  # markers inside the cloud
        rows = np.vstack([obj, extra])
        cam = rows[-1]
        full = estimate_normals(rows, 30, cam, "scipy")[:800]   # every row searched, every row queried
        for backend in ("scipy", "open3d"):
            part = estimate_normals(rows, 30, cam, backend, n_query=800)
            np.testing.assert_allclose(part, full, atol=1e-9)


def test_iqr_equals_scipy(rng):
    from scipy.stats import iqr

    from thor2exp.geometry.facts import _iqr

    for x in (rng.normal(size=11), rng.normal(size=4), np.array([1.0, np.inf, 2.0, 3.0]), np.array([1.0, np.nan]),
              np.array([5.0])):
        with np.errstate(invalid="ignore"):
            ref = float(iqr(x))
        got = _iqr(x)
        assert (math.isnan(ref) and math.isnan(got)) or ref == got


def test_normal_stride_is_a_close_approximation():
    flat = _flat_box((0.6, 0.3, 0.1), cam2=(0.25, 0.1, -5.0), cam1=(0.25, 0.1, -5.1), step=0.01)
    obj = flat[:-2]
    hidden = (np.isclose(obj[:, 0], 0.6) & (obj[:, 2] > 0.04)) | (np.isclose(obj[:, 1], 0.3) & (obj[:, 2] > 0.05))
    flat = np.vstack([obj[~hidden], flat[-2:]])  # partly hidden +x and +y faces: clear count differences
    exact = view_facts(flat, 5, False, FactsParams(face_labels="always"))
    approx = view_facts(flat, 5, False, FactsParams(normal_stride=3, face_labels="always"))
    assert approx.return_code == exact.return_code and approx.model_sets == exact.model_sets
    assert approx.kept_faces == exact.kept_faces
    assert abs(sum(approx.face_counts) * 3 - sum(exact.face_counts)) <= 3
    with pytest.raises(ConfigError):
        FactsParams(normal_stride=0)


def test_lazy_face_labels_give_the_same_decision(rng):
    """face_labels="needed" skips the normals unless the flow rule runs; the decision must not change."""
    from thor2exp.geometry.facts import needs_flow

    seen_flow = seen_lazy = 0
    for _ in range(40):
        ext = tuple(float(v) for v in np.sort(rng.uniform(0.05, 0.7, 3))[::-1])
        flat = _flat_box(ext, cam2=tuple(rng.uniform(-1, 1, 3) * 4), cam1=(0.0, 0.0, 0.0), step=0.05)
        flat[-2] = flat[-1] + rng.normal(size=3) * 0.1
        flat[:-2] += rng.normal(0.0, 2e-4, flat[:-2].shape)  # scanned, not an exact grid (no NaN flows)
        lazy = view_facts(flat, 4, bool(rng.integers(2)), FactsParams())
        full = view_facts(flat, 4, lazy.need_to_flip, FactsParams(face_labels="always"))
        assert (lazy.return_code, lazy.model_sets, lazy.face_areas, lazy.layers, lazy.selected_face) == \
            (full.return_code, full.model_sets, full.face_areas, full.layers, full.selected_face)
        if needs_flow(lazy.return_code, lazy.face_areas):
            seen_flow += 1
            assert lazy.kept_faces == full.kept_faces and lazy.face_counts == full.face_counts
            assert lazy.flows is not None
        else:
            seen_lazy += 1
            assert lazy.kept_faces is None and lazy.face_counts is None
            assert tuple(k % 3 for k in full.kept_faces) == (full.selected_face % 3,) + tuple(
                a for a in range(3) if a != full.selected_face % 3)
    assert seen_lazy > 0 and seen_flow > 0
    with pytest.raises(ConfigError, match="face_labels"):
        FactsParams(face_labels="sometimes")


def test_face_curvature_equals_the_two_pass_sums_and_thor(rng):
    """The flow rule's curvature (one pass over the pairs' differences) equals the earlier two-pass ball sums and
    THOR's point-by-point np.cov + np.linalg.eig to rounding (1e-12 relative, 1e-15 absolute where the ball is
    planar and every formula gives noise) on curved / noisy / grid-like faces, in any point order; exactly planar
    axis-aligned balls give exactly 0."""
    from facts_reference import face_curvature_reference, face_curvature_thor

    from thor2exp.geometry.facts import _face_curvature

    u, v = rng.uniform(0, 0.4, (2, 900))
    faces = [np.c_[u, v, 0.2 * np.sin(6 * u) * v + rng.normal(0, 1e-3, 900)],
             np.round(np.c_[u, v, 0.05 * u], 2) + rng.normal(0, 1e-4, (900, 3)),   # near-grid, many equal distances
             np.c_[rng.uniform(0, 0.1, (40, 2)), np.zeros(40)],                      # small and flat
             np.zeros((3, 3)), np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])]         # coincident / isolated points
    for pts in faces:
        for order in (np.arange(len(pts)), rng.permutation(len(pts))):
            for compat in (True, False):
                got = _face_curvature(pts[order], 0.05, compat)
                ref = face_curvature_reference(pts[order], 0.05, compat)
                assert np.all(np.isfinite(got))
                np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)
        small = pts[:300]
        np.testing.assert_allclose(_face_curvature(small, 0.05, True), face_curvature_thor(small, 0.05),
                                   rtol=1e-12, atol=1e-15)
    assert np.array_equal(_face_curvature(faces[2], 0.05, True), np.zeros(40))  # z = 0 exactly: no noise
    assert not np.allclose(_face_curvature(faces[0], 0.05, True), 0.0)  # the curved face is not flat


def test_eigvals_equal_eig_bit_for_bit(rng):
    """The curvature takes THOR's np.linalg.eig eigenvalues from np.linalg.eigvals (geev without eigenvectors):
    the same values bit for bit, in the same (LAPACK, unsorted) order, complex pairs included, on symmetric
    matrices like the ball covariances (random, rounded, nearly planar, nearly repeated eigenvalues)."""
    a = rng.normal(size=(3000, 3, 3))
    sym = (a + a.transpose(0, 2, 1)) / 2
    flat = np.einsum("mij,mkj->mik", a * [1.0, 1.0, 1e-7], a * [1.0, 1.0, 1e-7])
    mats = [sym, np.round(sym, 1), flat, np.eye(3) + 1e-9 * sym, np.einsum("mij,mkj->mik", a, a)]
    for m in mats:
        ev, vals = np.linalg.eig(m)[0], np.linalg.eigvals(m)
        assert ev.dtype == vals.dtype and np.array_equal(ev, vals)
    assert np.array_equal(np.linalg.eig(np.round(sym, 1))[0].view(np.float64),
                          np.linalg.eigvals(np.round(sym, 1)).view(np.float64))


def test_segment_gradient_equals_numpy_per_segment(rng):
    """The vectorised per-line gradient (for the flow rule's lines) equals np.gradient on each segment bit for bit:
    uniform and non-uniform spacings, two-point segments, repeated coordinates (zero spacing -> inf / NaN)."""
    from thor2exp.geometry.reductions import segment_diff_last, segment_gradient

    segs = [rng.uniform(0, 1, 7), np.arange(5) * 0.01, np.array([0.3, 0.3]), np.array([0.1, 0.2]),
            np.round(rng.uniform(0, 0.1, 9), 2), np.array([0.5, 0.5, 0.5]), np.cumsum(rng.uniform(0, 1, 30)),
            np.array([1.0, 2.0, 2.0, 3.0])]
    x = np.concatenate(segs)
    f = rng.normal(size=len(x))
    starts = np.cumsum([0] + [len(s) for s in segs[:-1]])
    with np.errstate(divide="ignore", invalid="ignore"):
        ref = np.concatenate([np.gradient(f[s:s + len(g)], g) for s, g in zip(starts, segs)])
        got = segment_gradient(f, x, starts)
    assert np.array_equal(got, ref, equal_nan=True)
    assert np.array_equal(got.view(np.uint64)[np.isfinite(ref)], ref.view(np.uint64)[np.isfinite(ref)])
    ref_d = np.concatenate([np.append(np.diff(g), np.diff(g)[-1]) for g in segs])
    assert np.array_equal(segment_diff_last(x, starts), ref_d)
    with pytest.raises(ValueError, match="at least 2"):
        segment_gradient(np.zeros(3), np.arange(3.0), np.array([0, 2]))


def test_line_gradients_vectorised_equal_the_loop_bit_for_bit(rng):
    """compat=True lines go through segment_gradient in one pass; the values equal the per-line np.gradient loop
    bit for bit (NaN / inf included), on faces with many points per rounded line, single-point lines, equal u
    or w within a line, and in any point order; the face flows are then equal too."""
    from facts_reference import face_curvature_reference, line_gradients_reference

    from thor2exp.geometry.facts import _FLOW_AXES, _line_gradients

    u, v = rng.uniform(0, 0.3, (2, 700))
    faces = [np.c_[0.03 * np.sin(9 * u) + rng.normal(0, 1e-3, 700), u, v],
             np.c_[np.round(rng.uniform(0, 0.2, (300, 2)), 3), np.zeros(300)],             # equal u / w values
             np.c_[np.arange(5) * 0.013, np.arange(5) * 0.011, np.arange(5) * 0.017],      # single-point lines
             np.array([[0.1, 0.2, 0.3], [0.1, 0.2, 0.3]]), np.zeros((1, 3))]
    for pts in faces:
        for perm in (np.arange(len(pts)), rng.permutation(len(pts))):
            p = pts[perm]
            curv = face_curvature_reference(p, 0.05, True)
            pr = np.round(p, 2)
            for face in range(3):
                (l1, u1), (l2, u2), w = _FLOW_AXES[face]
                for la, ua in ((l1, u1), (l2, u2)):
                    got = _line_gradients(p, pr[:, la], curv, ua, w, True)
                    ref = line_gradients_reference(p, pr[:, la], curv, ua, w)
                    assert np.array_equal(got, ref, equal_nan=True)
                    assert np.array_equal(got[np.isfinite(got)].view(np.uint64), ref[np.isfinite(ref)].view(np.uint64))
