"""TOPS assembly (spec §4.5) and the fused entry point: padding, layer counts, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from thor2exp.descriptors import (DescriptorParams, DiagramParams, ImageGrid, SliceParams, compute_descriptors,
                                  persistence_images, slice_cloud, slice_diagrams, tops_images, tops_vector)
from thor2exp.testing.descriptors import FakePalette, aligned_cloud
from thor2exp.errors import ExtentOverflow, TooFewPoints


def test_tops_vector_pads_with_ones_and_drops_extra_layers():
    imgs = np.arange(3 * 32 * 32, dtype=np.float64).reshape(3, 32, 32)
    v = tops_vector(imgs, 7)
    assert v.shape == (7168,)
    np.testing.assert_array_equal(v[:3072], imgs.reshape(-1))  # row-major: birth-major per layer
    assert (v[3072:] == 1.0).all()
    v2 = tops_vector(imgs, 2)
    np.testing.assert_array_equal(v2, imgs[:2].reshape(-1))


def test_tops_vector_nan_to_num_and_validation():
    imgs = np.zeros((1, 32, 32))
    imgs[0, 0, 0] = np.nan
    imgs[0, 0, 1] = np.inf
    v = tops_vector(imgs, 1)
    assert v[0] == 0.0 and np.isfinite(v).all()
    with pytest.raises(ValueError):
        tops_vector(imgs, 0)
    with pytest.raises(ValueError):
        tops_vector(np.zeros((32, 32)), 1)


def _tall_cloud(rng, n=2000, height=0.95):
    return aligned_cloud(rng, n, (0.6, 0.3, height))


def test_tops_images_counts_true_layers(rng):
    p = _tall_cloud(rng)
    r = tops_images(p, DescriptorParams(), test_time=False)
    n = len(np.unique(np.round(p[:, 2], 1)))
    assert n == 10 and r.n_layers == n  # levels 0.0 ... 0.9
    assert r.images.shape == (7, 32, 32)
    full = tops_images(p, DescriptorParams(max_layers=None), test_time=False)
    assert full.images.shape == (10, 32, 32)
    np.testing.assert_array_equal(full.images[:7], r.images)


def test_fused_equals_step_by_step(rng):
    p = aligned_cloud(rng, 3000)
    params = DescriptorParams(max_layers=None)
    s = slice_cloud(p, SliceParams())
    step = persistence_images(slice_diagrams(s, DiagramParams(), test_time=True), ImageGrid())
    fused = compute_descriptors(p, None, None, params, test_time=True)
    np.testing.assert_array_equal(fused.images, step)
    assert fused.embeddings is None and fused.n_layers == s.n_layers
    np.testing.assert_array_equal(fused.tops(7), tops_vector(step, 7))
    with pytest.raises(ValueError, match="palette"):
        fused.tops2(7)


def test_ph0_construction_end_to_end(rng):
    p = aligned_cloud(rng, 800)
    d = compute_descriptors(p, None, None, DescriptorParams(diagrams=DiagramParams(construction="ph0")), True)
    assert d.images.shape[0] == min(7, d.n_layers) and (d.images >= 0).all()
    # births are 0 (the edge between birth pixels 0 and 1): beyond 0.05 = 3.2 σ only the Gaussian tail is left
    assert d.images[:, 3:, :].sum() < 1e-2 * d.images.sum()
    np.testing.assert_allclose(d.images[:, 0].sum(), d.images[:, 1].sum(), rtol=0.2)


def test_deterministic_and_point_order_free(rng):
    p = aligned_cloud(rng, 4000)
    colors = rng.integers(0, 256, (4000, 3), dtype=np.uint8)
    pal = FakePalette.random(9, seed=3)
    params = DescriptorParams()
    a = compute_descriptors(p, colors, pal, params, True)
    b = compute_descriptors(p.copy(), colors.copy(), pal, params, True)
    perm = np.random.default_rng(7).permutation(4000)
    c = compute_descriptors(p[perm], colors[perm], pal, params, True)
    for other in (b, c):
        np.testing.assert_array_equal(a.images, other.images)
        np.testing.assert_array_equal(a.embeddings, other.embeddings)
        assert a.n_layers == other.n_layers


def test_skips_are_typed(rng):
    with pytest.raises(ExtentOverflow):
        compute_descriptors(aligned_cloud(rng, 100, (0.8, 0.1, 0.1)), None, None, DescriptorParams(), True)
    with pytest.raises(TooFewPoints):
        compute_descriptors(np.zeros((0, 3)), None, None, DescriptorParams(), True)
    with pytest.raises(ValueError, match="colors"):
        compute_descriptors(aligned_cloud(rng, 10), None, FakePalette.random(3, 0), DescriptorParams(), True)


def test_persim_backend_through_the_fused_path(rng):
    p = aligned_cloud(rng, 600, (0.7, 0.3, 0.3))
    a = compute_descriptors(p, None, None, DescriptorParams(), test_time=True)
    b = compute_descriptors(p, None, None, DescriptorParams(image=ImageGrid(backend="persim")), test_time=True)
    assert np.abs(a.images - b.images).max() < 1e-12
