"""Voxel down-sampling and radius outlier removal equal Open3D 0.20 (spec §6.2 step 7, Appendix D)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from thor2exp.errors import ConfigError
from thor2exp.geometry import radius_counts_exact, radius_outlier_mask, voxel_down_sample, voxel_indices

o3d = pytest.importorskip("open3d")


def _o3d_cloud(points, colors=None):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64) / 255.0)
    return pc


def _surface_cloud(rng, n_outliers=60):
    """A noisy 12 x 8 cm plate + a strip + scattered outliers at ~1 m (metres), voxel-like spacing."""
    u, v = np.meshgrid(np.arange(0, 0.12, 0.003), np.arange(0, 0.08, 0.003))
    plate = np.c_[u.ravel(), v.ravel(), np.full(u.size, 1.0)]
    strip = np.c_[np.arange(0, 0.1, 0.003), np.full(34, 0.1), np.full(34, 1.02)]
    out = rng.uniform([-0.05, -0.05, 0.9], [0.2, 0.15, 1.1], (n_outliers, 3))
    p = np.vstack([plate, strip, out])
    return p + rng.normal(0, 0.0007, p.shape)


def test_voxel_matches_open3d_as_sets(rng):
    pts = rng.uniform(-0.2, 0.3, (3000, 3))
    cols = rng.integers(0, 256, (3000, 3)).astype(np.uint8)
    mine, mine_c = voxel_down_sample(pts, 0.05, cols)
    ref = _o3d_cloud(pts, cols).voxel_down_sample(0.05)
    rp, rc = np.asarray(ref.points), np.asarray(ref.colors) * 255.0
    assert len(mine) == len(rp)
    # Open3D emits hash order: compare as sets (sort both by the voxel index of their points).
    key_m = np.lexsort(np.floor((mine - pts.min(0) + 0.025) / 0.05).T[::-1])
    key_r = np.lexsort(np.floor((rp - pts.min(0) + 0.025) / 0.05).T[::-1])
    np.testing.assert_allclose(mine[key_m], rp[key_r], rtol=0, atol=1e-12)
    np.testing.assert_allclose(mine_c[key_m], rc[key_r], rtol=0, atol=1e-9)


def test_voxel_anchor_and_sorted_output():
    # Open3D anchors at min - v/2: 0, 0.004, 0.0049 share voxel 0; 0.0051, 0.0149 voxel 1; 0.0151 voxel 2.
    pts = np.array([[0.0151, 0, 0], [0.004, 0, 0], [0, 0, 0], [0.0149, 0, 0], [0.0049, 0, 0], [0.0051, 0, 0]])
    out, _ = voxel_down_sample(pts, 0.01)
    np.testing.assert_allclose(out[:, 0], [(0.004 + 0 + 0.0049) / 3, (0.0149 + 0.0051) / 2, 0.0151], atol=1e-15)
    np.testing.assert_array_equal(voxel_indices(pts, 0.01)[:, 0], [2, 0, 0, 1, 0, 1])


def test_voxel_deterministic_and_validates(rng):
    pts = rng.normal(size=(500, 3))
    a, _ = voxel_down_sample(pts, 0.3)
    b, _ = voxel_down_sample(pts.copy(), 0.3)
    assert np.array_equal(a, b)
    with pytest.raises(ConfigError):
        voxel_down_sample(pts, 0.0)
    with pytest.raises(ValueError):
        voxel_down_sample(np.zeros((3, 2)), 0.1)
    with pytest.raises(ValueError):
        voxel_down_sample(np.array([[0.0, np.nan, 0.0]]), 0.1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_radius_filter_equals_open3d(seed):
    rng = np.random.default_rng(seed)
    pts = _surface_cloud(rng)
    ref = np.zeros(len(pts), dtype=bool)
    _, ind = _o3d_cloud(pts).remove_radius_outlier(220, 0.05)
    ref[np.asarray(ind, dtype=np.int64)] = True
    mine = radius_outlier_mask(pts, 220, 0.05)
    assert 0 < ref.sum() < len(pts)  # the case is not trivial: some kept, some removed
    np.testing.assert_array_equal(mine, ref)


def test_radius_filter_strict_and_self_counted():
    # Two points exactly 0.5 apart: Open3D's strict d^2 < r^2 does not count the neighbour at r = 0.5.
    pts = np.array([[0.0, 0, 0], [0.5, 0, 0]])
    np.testing.assert_array_equal(radius_outlier_mask(pts, 1, 0.5), [False, False])
    np.testing.assert_array_equal(radius_outlier_mask(pts, 1, 0.5000001), [True, True])
    np.testing.assert_array_equal(radius_outlier_mask(pts, 2, 10.0), [False, False])  # 2 > 2 is false
    for nb, r in ((1, 0.5), (1, 0.5000001)):
        _, ind = _o3d_cloud(pts).remove_radius_outlier(nb, r)
        assert radius_outlier_mask(pts, nb, r).sum() == len(ind)


def test_radius_filter_lattice_ties(rng):
    # A lattice with spacing 0.01 and r = 0.03: many neighbours at exactly (floating) radius distance.
    g = np.arange(0, 0.2, 0.01)
    x, y = np.meshgrid(g, g)
    pts = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    for nb in (20, 27, 28, 29):
        _, ind = _o3d_cloud(pts).remove_radius_outlier(nb, 0.03)
        ref = np.zeros(len(pts), dtype=bool)
        ref[np.asarray(ind, dtype=np.int64)] = True
        np.testing.assert_array_equal(radius_outlier_mask(pts, nb, 0.03), ref)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 40), st.floats(0.05, 0.5))
def test_radius_filter_matches_brute_force(seed, nb, radius):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 1, (300, 3)) * rng.uniform(0.2, 1.0, 3)
    d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
    expect = (d2 < radius * radius).sum(1) > nb
    np.testing.assert_array_equal(radius_outlier_mask(pts, nb, radius), expect)
    np.testing.assert_array_equal(radius_counts_exact(pts, radius), (d2 < radius * radius).sum(1))


def test_radius_filter_order_invariant_and_validates(rng):
    pts = _surface_cloud(rng)
    perm = rng.permutation(len(pts))
    np.testing.assert_array_equal(radius_outlier_mask(pts, 220, 0.05)[perm], radius_outlier_mask(pts[perm], 220, 0.05))
    assert not radius_outlier_mask(pts[:100], 220, 0.05).any()  # fewer points than the threshold
    with pytest.raises(ConfigError):
        radius_outlier_mask(pts, 0, 0.05)
    with pytest.raises(ConfigError):
        radius_outlier_mask(pts, 220, -1.0)


def test_dense_unique_equals_np_unique(rng):
    from thor2exp.geometry.filters import _dense_unique

    for n, hi in ((1, 1), (50, 7), (2000, 300), (5000, 100_000)):
        key = rng.integers(0, hi, n).astype(np.int64)
        u, inv = _dense_unique(key, hi)
        ru, rinv = np.unique(key, return_inverse=True)
        assert u.dtype == ru.dtype and np.array_equal(u, ru)
        assert inv.dtype == np.int64 and np.array_equal(inv, rinv.reshape(-1))


def test_voxel_dense_and_sorted_key_paths_agree(rng, monkeypatch):
    import thor2exp.geometry.filters as filters

    pts = rng.normal(0, 0.05, (3000, 3)) + 1.0
    cols = rng.integers(0, 256, (3000, 3)).astype(np.uint8)
    dense = voxel_down_sample(pts, 0.004, cols)
    monkeypatch.setattr(filters, "_MAX_DENSE_VOXELS", 0)  # force the np.unique path
    ref = voxel_down_sample(pts, 0.004, cols)
    for a, b in zip(dense, ref):
        assert a.tobytes() == b.tobytes()
