"""Voxel down-sampling and radius outlier removal equal Open3D 0.20 (spec §6.2 step 7, Appendix D)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings, strategies as st

from thor2exp.errors import ConfigError
from thor2exp.geometry import radius_counts_exact, radius_outlier_mask, voxel_down_sample, voxel_indices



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


# -- exact fast paths of the radius filter and of the voxel averages (bit-identity / brute force) ----------------

def _brute_counts(pts, radius):
    """Neighbour counts with nanoflann's expression ((dx*dx + dy*dy) + dz*dz < r*r), self included."""
    r2 = radius * radius
    out = np.empty(len(pts), dtype=np.int64)
    for s in range(0, len(pts), 256):
        d = pts[None, :, :] - pts[s:s + 256, None, :]
        out[s:s + 256] = (((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]) < r2).sum(1)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_radius_filter_subcell_and_shell_paths_equal_brute_force(seed, monkeypatch):
    # Thresholds around the typical counts leave many points undecided by the cell bounds: the sub-cell bounds
    # and the exact shell counts then decide them; the result must equal the brute-force strict count.
    import thor2exp.geometry.filters as filters

    calls = []
    shell = filters._shell_counts
    monkeypatch.setattr(filters, "_shell_counts", lambda *a: calls.append(len(a[4])) or shell(*a))
    rng = np.random.default_rng(seed)
    pts = _surface_cloud(rng, n_outliers=200)
    counts = _brute_counts(pts, 0.05)
    for nb in (int(np.percentile(counts, 10)), int(np.median(counts)), int(np.percentile(counts, 90))):
        np.testing.assert_array_equal(radius_outlier_mask(pts, nb, 0.05), counts > nb)
        np.testing.assert_array_equal(
            filters.radius_keep_columns(pts[:, 0], pts[:, 1], pts[:, 2], nb, 0.05), counts > nb)
    assert sum(calls) > 0  # the shell pass ran


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.02, 0.3), st.sampled_from([1, 2, 4, 8]))
def test_radius_filter_quantised_clouds_equal_brute_force(seed, radius, q):
    # Coordinates on a coarse binary grid (multiples of 2^-q of the radius scale) put many pairs at exactly the
    # radius, on cell and sub-cell boundaries: the strict test must still match the brute force.
    rng = np.random.default_rng(seed)
    pts = np.round(rng.uniform(0, 1, (400, 3)) * rng.uniform(0.1, 0.6, 3) * 16 * q) / (16 * q)
    counts = _brute_counts(pts, radius)
    for nb in np.unique(np.percentile(counts, [5, 50, 95]).astype(int)):
        np.testing.assert_array_equal(radius_outlier_mask(pts, max(int(nb), 1), radius), counts > max(int(nb), 1))


def test_subcell_stencils_are_sound(rng):
    # Inner cells of a sub-cell hold only points strictly within k cells of any point of the sub-cell; cells
    # outside inner + shell only points strictly farther (checked on random and on exact boundary positions).
    from thor2exp.geometry.filters import _CELLS_PER_RADIUS as k, _SUBCELLS as s, _subcell_stencils

    gx, gy, inner, shell = _subcell_stencils(k, s)
    n = 400_000
    p = np.concatenate([rng.uniform(0, 1, (n, 3)), rng.integers(0, 4 * s, (n, 3)) / (4 * s)])
    q = p + np.concatenate([rng.uniform(-(k + 1.5), k + 1.5, (n, 3)), rng.integers(-(k + 2) * 4 * s,
                                                                                  (k + 2) * 4 * s, (n, 3)) / (4 * s)])
    sig = (np.minimum(np.floor(p * s), s - 1).astype(int) * [s * s, s, 1]).sum(1)
    cell = np.floor(q).astype(int)
    dist2 = ((q - p) ** 2).sum(1)

    def member(st):  # per sample: is its cell in the stencil of its sub-cell? (via a dense (s^3, nd^3) table)
        nd = 2 * k + 3
        table = np.zeros((s ** 3, nd, nd, nd), dtype=np.int64)
        col, zlo, zhi = st
        for dz in range(-(k + 1), k + 2):
            sg, j = np.nonzero((zlo <= dz) & (dz <= zhi))
            np.add.at(table, (sg, gx[col[sg, j]] + k + 1, gy[col[sg, j]] + k + 1, dz + k + 1), 1)
        assert table.max() <= 1  # disjoint z-ranges
        inside = (np.abs(cell) <= k + 1).all(1)
        c = np.clip(cell + k + 1, 0, nd - 1)
        return inside & (table[sig, c[:, 0], c[:, 1], c[:, 2]] == 1)

    a, b = member(inner), member(shell)
    assert not (a & b).any()
    assert (dist2[a] < k * k).all()
    assert (dist2[~a & ~b] > k * k).all()
    assert a.any() and b.any() and (~a & ~b).any()


def test_radius_filter_sparse_grid_fallback_equals_brute_force(rng, monkeypatch):
    import thor2exp.geometry.filters as filters

    pts = _surface_cloud(rng)
    counts = _brute_counts(pts, 0.05)
    monkeypatch.setattr(filters, "_MAX_DENSE_CELLS", 0)  # force the k-d tree path
    for nb in (int(np.percentile(counts, 20)), 220):
        np.testing.assert_array_equal(radius_outlier_mask(pts, nb, 0.05), counts > nb)


def test_voxel_packed_colour_sums_equal_per_channel_sums(rng, monkeypatch):
    import thor2exp.geometry.filters as filters

    pts = np.concatenate([rng.normal(0, 0.05, (3000, 3)), np.full((600, 3), 0.5)])  # one voxel of 600 points
    cols = rng.integers(0, 256, (len(pts), 3)).astype(np.uint8)
    cols[3000:] = 255
    fast = voxel_down_sample(pts[:3000], 0.004, cols[:3000])
    big = voxel_down_sample(pts, 0.004, cols)  # > 514 points in a voxel: the per-channel path
    monkeypatch.setattr(filters, "_MAX_PACKED_COUNT", 0)  # force the per-channel path
    for mine, ref in ((fast, voxel_down_sample(pts[:3000], 0.004, cols[:3000])),
                      (big, voxel_down_sample(pts, 0.004, cols))):
        assert mine[0].tobytes() == ref[0].tobytes() and mine[1].tobytes() == ref[1].tobytes()
    # and the per-channel path is the plain float bincount of the colours
    inv = np.unique(voxel_indices(pts, 0.004), axis=0, return_inverse=True)[1].reshape(-1)
    cnt = np.bincount(inv).astype(np.float64)
    ref_c = np.stack([np.bincount(inv, weights=cols[:, d].astype(np.float64)) / cnt for d in range(3)], 1)
    assert big[1].tobytes() == ref_c.tobytes()


def test_voxel_columns_equal_voxel_down_sample(rng):
    from thor2exp.geometry.filters import voxel_columns

    pts = rng.normal(0, 0.05, (2000, 3)) + 1.0
    cols = rng.integers(0, 256, (2000, 3)).astype(np.uint8)
    ref_p, ref_c = voxel_down_sample(pts, 0.003, cols)
    means, counts, sums = voxel_columns(pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy(), 0.003, cols)
    assert np.stack(means, 1).tobytes() == ref_p.tobytes()
    assert np.stack([s / counts for s in sums], 1).tobytes() == ref_c.tobytes()
    assert voxel_down_sample(np.zeros((0, 3)), 0.0)[0].shape == (0, 3)  # empty input: no voxel check (as before)


def test_radius_filter_blocked_evaluation_equals_brute_force(rng, monkeypatch):
    # Tiny memory blocks: every blocked loop (cell bounds, sub-cell bounds, shell pairs) runs many iterations.
    import thor2exp.geometry.filters as filters

    pts = _surface_cloud(rng, n_outliers=100)
    counts = _brute_counts(pts, 0.05)
    nb = int(np.median(counts))
    monkeypatch.setattr(filters, "_BLOCK", 700)
    np.testing.assert_array_equal(radius_outlier_mask(pts, nb, 0.05), counts > nb)
