"""TOPS2 colour matrices / embeddings and the interleaved vector (THOR2 §II-B; spec §8.2 A10-A14, §8.3)."""

from __future__ import annotations

import numpy as np
import pytest

from thor2exp.descriptors import (DescriptorParams, DiagramParams, Palette, SliceParams, Tops2Params,
                                  compute_descriptors, slice_cloud, slice_diagrams, tops2_embeddings,
                                  tops2_vector)
from thor2exp.testing.color import small_network
from thor2exp.testing.descriptors import N_SETS, FakePalette, aligned_cloud, color_set_id

RED = (255, 0, 0)  # set id 48 of the fake palette


def _pure_palette(n_c=4, region=2):
    delta = np.arange(1.0, n_c * n_c + 1).reshape(n_c, n_c) / 10.0  # NOT symmetric: catches a wrong transpose
    phi = np.zeros((N_SETS, n_c))
    phi[48, region] = 1.0
    return FakePalette(delta=delta, set_phi=phi)


def test_fake_palette_is_a_palette():
    assert isinstance(FakePalette.random(5, 0), Palette)
    assert color_set_id(np.array([RED], dtype=np.uint8)).tolist() == [48]


def test_pure_colour_cloud_gives_delta_rows_times_counts():
    pal = _pure_palette()
    # slice 0: 2 points in strip 0 (x = 0), 3 in strip 1 (x in (0, 0.025]); slice 1: 1 point in strip 6 (x = 0.15)
    pts = np.array([(0.0, 0.0, 0.0), (0.0, 0.1, 0.0), (0.01, 0.0, 0.0), (0.02, 0.0, 0.0), (0.025, 0.2, 0.0),
                    (0.15, 0.0, 0.1)])
    colors = np.tile(np.array(RED, dtype=np.uint8), (len(pts), 1))
    e = tops2_embeddings(pts, colors, pal, DescriptorParams())
    assert e.shape == (2, 4, 31)
    expected = np.zeros((2, 4, 31))
    for layer, strip, count in ((0, 0, 2), (0, 1, 3), (1, 6, 1)):
        expected[layer][:, strip] = count * pal.delta[2, :]
    np.testing.assert_allclose(e, expected, rtol=0, atol=1e-15)


def _reference_c(points, colors, palette, params: DescriptorParams):
    """Per-point loop straight from the paper's φ formula (slow, obviously correct)."""
    zr = np.round(points[:, 2], params.slices.z_decimals)
    levels = np.unique(zr)
    grid = np.arange(params.diagrams.column_start, params.diagrams.column_stop, params.tops2.strip_width)
    n_keep = min(len(levels), params.max_layers or len(levels))
    c = np.zeros((n_keep, len(grid), palette.delta.shape[0]))
    n_slice = np.zeros(n_keep)
    n_strip = np.zeros((n_keep, len(grid)))
    for p, rgb in zip(points, colors):
        i = int(np.searchsorted(levels, np.round(p[2], params.slices.z_decimals)))
        if i >= n_keep:
            continue
        j = min(int(np.digitize(np.round(p[0], 2), grid, right=True)), len(grid) - 1)
        c[i, j] += palette.phi(rgb[None, :])[0]
        n_slice[i] += 1
        n_strip[i, j] += 1
    if params.tops2.phi_norm == "slice_fraction":
        c /= n_slice[:, None, None]
    elif params.tops2.phi_norm == "strip_fraction":
        c = np.divide(c, n_strip[:, :, None], out=np.zeros_like(c), where=n_strip[:, :, None] > 0)
    if params.tops2.placement == "left":
        for i in range(n_keep):
            first = int(np.flatnonzero(n_strip[i])[0])
            c[i] = np.concatenate([c[i, first:], np.zeros((first, c.shape[2]))])
    return c


@pytest.mark.parametrize("tops2", [
    Tops2Params(),
    Tops2Params(phi_norm="slice_fraction"),
    Tops2Params(phi_norm="strip_fraction"),
    Tops2Params(placement="left"),
    Tops2Params(strip_width=0.05, phi_norm="strip_fraction"),
    Tops2Params(strip_width=0.1, placement="left"),
])
def test_matches_per_point_reference(rng, tops2):
    pts = aligned_cloud(rng, 400, (0.75, 0.2, 0.9))
    colors = rng.integers(0, 256, (400, 3), dtype=np.uint8)
    pal = FakePalette.random(6, seed=1)
    params = DescriptorParams(tops2=tops2)
    e = tops2_embeddings(pts, colors, pal, params)
    c_ref = _reference_c(pts, colors, pal, params)
    np.testing.assert_allclose(e, np.swapaxes(c_ref @ pal.delta, 1, 2), rtol=1e-13, atol=1e-13)
    assert e.shape[2] == params.n_strips()


def test_normalisations_sum_as_documented(rng):
    pts = aligned_cloud(rng, 500)
    colors = rng.integers(64, 256, (500, 3), dtype=np.uint8)  # never set 0: every colour is in a region
    pal = FakePalette.random(5, seed=2)
    eye = FakePalette(delta=np.eye(5), set_phi=pal.set_phi)  # E = C^T
    s = slice_cloud(pts, SliceParams())
    counts = np.bincount(s.layer)[:7]
    raw = tops2_embeddings(pts, colors, eye, DescriptorParams())
    np.testing.assert_allclose(raw.sum(axis=(1, 2)), counts)  # unit mass per point
    frac = tops2_embeddings(pts, colors, eye, DescriptorParams(tops2=Tops2Params(phi_norm="slice_fraction")))
    np.testing.assert_allclose(frac.sum(axis=(1, 2)), 1.0)
    strip = tops2_embeddings(pts, colors, eye, DescriptorParams(tops2=Tops2Params(phi_norm="strip_fraction")))
    col_sums = strip.sum(axis=1)
    np.testing.assert_allclose(col_sums[raw.sum(axis=1) > 0], 1.0)


def test_strip_j_is_diagram_birth_j(rng):
    pts = aligned_cloud(rng, 300, (0.6, 0.2, 0.4))
    colors = np.full((300, 3), 200, dtype=np.uint8)
    pal = FakePalette.random(3, seed=4)
    params = DescriptorParams()
    e = tops2_embeddings(pts, colors, pal, params)
    dgms = slice_diagrams(slice_cloud(pts, SliceParams()), DiagramParams(), test_time=False)
    grid = DiagramParams().columns()
    for i, d in enumerate(dgms[:7]):
        occupied = np.flatnonzero(e[i].sum(axis=0) > 0)
        np.testing.assert_array_equal(grid[occupied], d[:, 0])


def test_coarse_strips_clamp_the_last_strip():
    pal = _pure_palette()
    pts = np.array([(0.0, 0.0, 0.0), (0.7, 0.0, 0.0), (0.71, 0.0, 0.0), (0.75, 0.0, 0.0)])
    colors = np.tile(np.array(RED, dtype=np.uint8), (4, 1))
    e = tops2_embeddings(pts, colors, pal, DescriptorParams(tops2=Tops2Params(strip_width=0.1)))
    assert e.shape == (1, 4, 8)
    counts = e[0, 0] / pal.delta[2, 0]
    np.testing.assert_allclose(counts, [1, 0, 0, 0, 0, 0, 0, 3])


def test_fused_embeddings_equal_tops2_embeddings(rng):
    pts = aligned_cloud(rng, 2000)
    colors = rng.integers(0, 256, (2000, 3), dtype=np.uint8)
    pal = FakePalette.random(11, seed=5)
    params = DescriptorParams()
    d = compute_descriptors(pts, colors, pal, params, test_time=True)
    np.testing.assert_array_equal(d.embeddings, tops2_embeddings(pts, colors, pal, params))
    v = d.tops2(7)
    assert v.shape == (7 * (1024 + 11 * 31),)


def test_interleave_order_and_padding():
    n_c, n_s = 2, 3
    imgs = np.stack([np.full((32, 32), i + 1.0) for i in range(2)])
    emb = np.stack([-(i + 1.0) * np.arange(1, n_c * n_s + 1).reshape(n_c, n_s) for i in range(2)])
    v = tops2_vector(imgs, emb, 3)
    block = 1024 + n_c * n_s
    assert v.shape == (3 * block,)
    b0, b1, b2 = v[:block], v[block:2 * block], v[2 * block:]
    assert (b0[:1024] == 1.0).all() and b0[1024:].tolist() == [-1, -2, -3, -4, -5, -6]  # row-major (n_c, n_s)
    assert (b1[:1024] == 2.0).all() and b1[1024:].tolist() == [-2, -4, -6, -8, -10, -12]
    assert (b2[:1024] == 1.0).all() and (b2[1024:] == 0.0).all()  # missing: PI ones, E zeros
    np.testing.assert_array_equal(tops2_vector(imgs, emb, 1), b0)


def test_palette_validation(rng):
    pts = aligned_cloud(rng, 20)
    colors = np.zeros((20, 3), dtype=np.uint8)
    good = FakePalette.random(3, 0)
    with pytest.raises(ValueError, match="uint8"):
        tops2_embeddings(pts, colors.astype(np.float64), good, DescriptorParams())
    with pytest.raises(ValueError, match="delta"):
        tops2_embeddings(pts, colors, FakePalette(delta=np.ones((3, 2)), set_phi=good.set_phi), DescriptorParams())
    with pytest.raises(ValueError, match="set_phi"):
        tops2_embeddings(pts, colors, FakePalette(delta=np.eye(4), set_phi=good.set_phi), DescriptorParams())
    with pytest.raises(ValueError, match="set_ids"):
        tops2_embeddings(pts, colors + 255, FakePalette(delta=np.eye(3), set_phi=good.set_phi[:10]),
                         DescriptorParams())  # ids up to 63 but only 10 sets


def test_with_the_real_colour_network(rng):
    """Integration with the real Mapper colour network of thor2exp.color."""
    net = small_network()
    assert isinstance(net, Palette)
    pts = aligned_cloud(rng, 600)
    colors = rng.integers(0, 256, (600, 3), dtype=np.uint8)
    params = DescriptorParams()
    e = tops2_embeddings(pts, colors, net, params)
    c_ref = _reference_c(pts, colors, net, params)
    np.testing.assert_allclose(e, np.swapaxes(c_ref @ np.asarray(net.delta), 1, 2), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("color_hi,max_count", [(128, None), (256, None), (256, 0)])
def test_product_orders_and_fallback_agree(rng, monkeypatch, color_hi, max_count):
    """C Δ via counts·(φ·Δ) (few sets), (counts·φ)·Δ (many sets) or np.add.at (huge) all equal C then Δ."""
    from thor2exp.descriptors import tops2 as t2
    from thor2exp.descriptors import color_embeddings, color_matrices, embeddings_from_matrices
    if max_count is not None:
        monkeypatch.setattr(t2, "_MAX_COUNT_CELLS", max_count)
    pts = aligned_cloud(rng, 400, (0.1, 0.1, 0.04))  # one slice: 31 cells
    colors = rng.integers(0, color_hi, (400, 3), dtype=np.uint8)
    n_sets = len(np.unique(color_set_id(colors)))
    assert (n_sets < 31) == (color_hi == 128)  # 8 sets < 31 cells, or ~64 sets > 31 cells
    pal = FakePalette.random(7, seed=6)
    s = slice_cloud(pts, SliceParams())
    assert s.n_layers == 1
    strip = np.searchsorted(DiagramParams().columns(), s.x, side="left")
    for tp in (Tops2Params(), Tops2Params(phi_norm="strip_fraction", placement="left")):
        c = color_matrices(s.layer, strip, colors, pal, s.n_layers, 31, tp)
        e = color_embeddings(s.layer, strip, colors, pal, s.n_layers, 31, tp)
        np.testing.assert_allclose(e, embeddings_from_matrices(c, pal.delta), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(e, np.swapaxes(_reference_c(pts, colors, pal, DescriptorParams(tops2=tp))
                                                  @ pal.delta, 1, 2), rtol=1e-13, atol=1e-13)


def test_identity_delta_gives_the_transposed_strip_counts(rng):
    """tops2.delta=identity (the tops2_no_delta ablation): E^i = C^iᵀ exactly, through every entry point."""
    from thor2exp.descriptors import color_matrices, compute_descriptors
    from thor2exp.errors import ConfigError

    pal = _pure_palette()
    pts = np.array([(0.0, 0.0, 0.0), (0.0, 0.1, 0.0), (0.01, 0.0, 0.0), (0.02, 0.0, 0.0), (0.025, 0.2, 0.0),
                    (0.15, 0.0, 0.1)])
    colors = np.tile(np.array(RED, dtype=np.uint8), (len(pts), 1))
    ident = DescriptorParams(tops2=Tops2Params(delta="identity"))
    e = tops2_embeddings(pts, colors, pal, ident)
    expected = np.zeros((2, 4, 31))
    for layer, strip, count in ((0, 0, 2), (0, 1, 3), (1, 6, 1)):
        expected[layer][2, strip] = count  # the raw point counts of region 2, no Δ row
    np.testing.assert_array_equal(e, expected)
    assert not np.array_equal(tops2_embeddings(pts, colors, pal, DescriptorParams()), e)  # Δ does matter here
    # a random cloud, the fused path and the strip-fraction option: E = C^T exactly
    pts = aligned_cloud(rng, 500)
    colors = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    pal = FakePalette.random(6, seed=3)
    for tp in (Tops2Params(delta="identity"), Tops2Params(delta="identity", phi_norm="strip_fraction")):
        params = DescriptorParams(tops2=tp)
        s = slice_cloud(pts, params.slices)
        strip = np.searchsorted(DiagramParams().columns(), s.x, side="left")
        n = min(s.n_layers, 7)
        c = color_matrices(s.layer, strip, colors, pal, n, 31, tp)
        np.testing.assert_array_equal(compute_descriptors(pts, colors, pal, params, test_time=True).embeddings,
                                      np.swapaxes(c, 1, 2))
        np.testing.assert_array_equal(tops2_embeddings(pts, colors, pal, params), np.swapaxes(c, 1, 2))
    with pytest.raises(ConfigError, match="tops2.delta"):
        Tops2Params(delta="none")
