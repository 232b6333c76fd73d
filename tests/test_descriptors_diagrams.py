"""Per-slice diagrams: THOR's column encoding and the true PH0 ablation (spec §4.3)."""

from __future__ import annotations

import numpy as np
import pytest

from thor2exp.descriptors import DiagramParams, SliceParams, compute_descriptors, DescriptorParams, slice_cloud
from thor2exp.descriptors import slice_diagrams
from thor2exp.descriptors.diagrams import _delaunay_graph, ph0_diagram
from thor2exp.errors import EmptyDiagram, ExtentOverflow

B = np.arange(0, 0.775, 0.025)


def _diagrams(points, test_time=False, **kw):
    return slice_diagrams(slice_cloud(np.asarray(points, dtype=np.float64), SliceParams()),
                          DiagramParams(**kw), test_time)


def test_hand_made_slice():
    # (x, y) points of one slice (z = 0); x on and between the 0.025 grid values.
    pts = [(0.0, 0.10), (0.0, 0.10),            # column 0: flat -> zero persistence
           (0.02, 0.10), (0.025, 0.30),         # both ceil to 0.025: extent 0.2
           (0.15, 0.05), (0.15, 0.10),          # column labelled 0.15000000000000002: extent 0.05
           (0.1449, 0.0),                       # rounds to 0.14 -> same column, extent now 0.1
           (0.75, 0.42)]                        # last column, accepted
    (d,) = _diagrams([(x, y, 0.0) for x, y in pts])
    assert d[:, 0].tolist() == [0.0, 0.025, 0.15000000000000002, 0.75]
    expected_death = [0.0, 0.025 + (0.3 - 0.1), 0.15000000000000002 + (0.1 - 0.0), 0.75]
    assert d[:, 1].tolist() == expected_death


def test_x_076_is_rejected():
    with pytest.raises(ExtentOverflow):
        _diagrams([(0.0, 0.0, 0.0), (0.76, 0.0, 0.0)])
    with pytest.raises(ExtentOverflow):  # 0.755 rounds (half-even on 75.5 -> 76) to 0.76
        _diagrams([(0.755, 0.0, 0.0)])
    (d,) = _diagrams([(0.7549, 0.0, 0.0)])
    assert d[:, 0].tolist() == [0.75]


def test_multi_slice_pairs_sorted_by_birth():
    pts = [(0.3, 0.0, 0.0), (0.1, 0.2, 0.0), (0.1, 0.0, 0.0),
           (0.5, 0.1, 0.31), (0.2, 0.0, 0.29)]
    d0, d1 = _diagrams(pts)
    np.testing.assert_array_equal(d0, [[0.1, 0.1 + 0.2], [B[12], B[12]]])
    np.testing.assert_array_equal(d1, [[B[8], B[8]], [0.5, 0.5]])


def test_test_time_filter():
    # slice 0: column 0 has extent 0.8 (> 0.75: dropped at test time), column 0.1 has extent 0.75 (kept).
    pts = [(0.0, 0.0, 0.0), (0.0, 0.8, 0.0), (0.1, 0.0, 0.0), (0.1, 0.75, 0.0)]
    (train,) = _diagrams(pts, test_time=False)
    (test,) = _diagrams(pts, test_time=True)
    assert train.shape == (2, 2)
    assert test.tolist() == [[0.1, 0.1 + 0.75]]


def test_empty_after_filter_raises_empty_diagram():
    pts = [(0.0, 0.0, 0.0), (0.0, 0.1, 0.0), (0.2, 0.0, 0.3), (0.2, 0.9, 0.3)]
    assert len(_diagrams(pts, test_time=False)) == 2
    with pytest.raises(EmptyDiagram) as e:
        _diagrams(pts, test_time=True)
    assert e.value.context["slice"] == 1


def test_filter_applies_to_slices_beyond_max_layers():
    # 8 slices; slice 7 fails the filter: THOR skips the object even though only 7 layers are used.
    pts = [(0.0, 0.0, 0.1 * i) for i in range(7)] + [(0.2, 0.0, 0.7), (0.2, 0.8, 0.7)]
    with pytest.raises(EmptyDiagram):
        compute_descriptors(np.array(pts), None, None, DescriptorParams(), test_time=True)
    d = compute_descriptors(np.array(pts), None, None, DescriptorParams(), test_time=False)
    assert d.n_layers == 8 and d.images.shape == (7, 32, 32)


# ---------------------------------------------------------------- ph0 (true persistent homology ablation)

def test_ph0_two_points_gap_is_the_death():
    d = ph0_diagram(np.array([[0.1, 0.1], [0.5, 0.1]]))
    np.testing.assert_allclose(d, [[0.0, 0.4]], atol=1e-15)


def test_ph0_two_separated_clusters():
    a = np.array([[0.10, 0.10], [0.11, 0.10], [0.12, 0.10]])
    b = a + [0.40, 0.0]
    d = ph0_diagram(np.concatenate([a, b, a[:1]]))  # a duplicate point changes nothing
    assert (d[:, 0] == 0).all()
    np.testing.assert_allclose(d[:, 1], [0.01, 0.01, 0.01, 0.01, 0.38], atol=1e-12)
    d2 = ph0_diagram(np.concatenate([a, b]), essential="bbox_diagonal")
    np.testing.assert_allclose(d2[-1], [0.0, 0.42], atol=1e-12)


def test_ph0_matches_gudhi_rips(rng):
    import gudhi

    for n in (2, 5, 30, 120):
        xy = np.round(rng.uniform(0, 0.5, (n, 2)), 2)
        ours = ph0_diagram(xy)[:, 1]
        rips = gudhi.RipsComplex(points=np.unique(xy, axis=0)).create_simplex_tree(max_dimension=1)
        pairs = rips.persistence(min_persistence=-1)
        deaths = np.sort([d for dim, (b, d) in pairs if dim == 0 and np.isfinite(d)])
        np.testing.assert_allclose(ours, deaths, atol=1e-12)


def test_ph0_delaunay_path_equals_dense(rng):
    from scipy.sparse.csgraph import minimum_spanning_tree
    xy = np.unique(np.round(rng.uniform(0, 0.4, (1500, 2)), 2), axis=0)  # many ties (0.01 lattice)
    assert xy.shape[0] > 768 and _delaunay_graph(xy) is not None  # the Delaunay path is the one exercised
    diff = xy[:, None, :] - xy[None, :, :]
    dense = np.sort(minimum_spanning_tree(np.triu(np.sqrt((diff ** 2).sum(-1)))).data)
    np.testing.assert_allclose(ph0_diagram(xy)[:, 1], dense, atol=1e-12)
    line = np.stack([np.linspace(0, 0.5, 900), np.zeros(900)], axis=1)  # collinear: Qhull fails, dense used
    np.testing.assert_allclose(ph0_diagram(line)[:, 1], np.full(899, 0.5 / 899), atol=1e-12)


def test_ph0_construction_in_slice_diagrams():
    pts = [(0.1, 0.1, 0.0), (0.5, 0.1, 0.0), (0.2, 0.2, 0.3)]
    d0, d1 = _diagrams(pts, construction="ph0")
    np.testing.assert_allclose(d0, [[0.0, 0.4]], atol=1e-12)
    assert d1.shape == (0, 2)  # a one-point slice has only the (dropped) essential class
    d0, d1 = _diagrams(pts, test_time=True, construction="ph0")  # an empty slice is not a filter loss
    with pytest.raises(ExtentOverflow):
        _diagrams([(0.9, 0.0, 0.0)], construction="ph0")
