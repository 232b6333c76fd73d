"""Persistence images: golden values (spec §4.4), persim oracle, gudhi comparison, properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from thor2exp.descriptors import ImageGrid, persistence_images

GOLDEN = np.array([(0.1, 0.3), (0.25, 0.25), (0.0, 0.12)])
B = np.arange(0, 0.775, 0.025)


def test_golden_values_of_the_reference():
    (img,) = persistence_images([GOLDEN], ImageGrid())
    assert img.shape == (32, 32)
    assert abs(img.sum() - 0.3131692221196001) < 1e-12
    assert abs(img[4, 8] - 0.0392634192) < 1e-10 and abs(img[5, 8] - 0.0392634192) < 1e-10
    assert abs(img[4, 8] - img[5, 8]) < 1e-9  # birth 0.1 sits on a pixel edge (up to 1 ulp): a 50/50 split
    assert abs(img[0, 5] - 0.0277082669) < 1e-10 and abs(img[1, 5] - 0.0277082669) < 1e-10


def test_golden_values_equal_persim():
    ours = persistence_images([GOLDEN], ImageGrid())
    ref = persistence_images([GOLDEN], ImageGrid(backend="persim"))
    assert abs(ref.sum() - 0.3131692221196001) < 1e-12
    assert np.abs(ours - ref).max() < 1e-12


def _thor_style_diagrams(rng, n_diagrams):
    out = []
    for _ in range(n_diagrams):
        k = int(rng.integers(1, 31))
        birth = np.sort(rng.choice(B, size=k, replace=False))
        ext = np.round(rng.uniform(0, 0.75, k), 2)
        ext[rng.random(k) < 0.2] = 0.0
        death = birth + ext
        off = rng.random(k) < 0.3  # persistences that are NOT lattice values
        death[off] += rng.normal(0, 0.004, off.sum())
        out.append(np.stack([birth, death], axis=1))
    out.append(np.array([[0.1, 0.1 + 0.2 - 0.1], [0.15000000000000002, 0.15000000000000002 + 0.3]]))
    return out


def test_agreement_with_persim_on_random_thor_style_diagrams(rng):
    dgms = _thor_style_diagrams(rng, 25)
    ours = persistence_images(dgms, ImageGrid())
    ref = persistence_images(dgms, ImageGrid(backend="persim"))
    assert np.abs(ours - ref).max() < 1e-12


@pytest.mark.parametrize("grid,shape", [
    (dict(birth_range=(-0.1, 0.9), pers_range=(0.0, 0.5), pixel=0.05, variance=0.001), (20, 10)),
    (dict(birth_range=(0.0, 0.77), pers_range=(0.0, 0.5), pixel=0.025, variance=0.0004), (31, 20)),  # padded
])
def test_agreement_with_persim_on_generic_diagrams(rng, grid, shape):
    dgms = []
    for _ in range(10):
        b = rng.uniform(-0.05, 0.8, 12)
        dgms.append(np.stack([b, b + rng.exponential(0.1, 12)], axis=1))
    ours = persistence_images(dgms, ImageGrid(**grid))
    ref = persistence_images(dgms, ImageGrid(**grid, backend="persim"))
    assert ours.shape == (10, *shape)
    assert np.abs(ours - ref).max() < 1e-12


def test_gudhi_backend_agreement_is_approximate(rng):
    """gudhi evaluates the Gaussian at pixel centres (× pixel area) instead of integrating it.

    Measured on 94 slices of random boxes (docs/DEVIATIONS.md): correlation ≥ 0.996, max |diff|
    ≤ 13.4 % of the image maximum, total mass within 0.13 %. The thresholds below leave margin.
    """
    dgms = _thor_style_diagrams(rng, 15)
    ours = persistence_images(dgms, ImageGrid())
    gud = persistence_images(dgms, ImageGrid(backend="gudhi"))
    for a, g in zip(ours, gud):
        if a.sum() == 0:
            assert np.abs(g).max() < 1e-12
            continue
        assert np.corrcoef(a.ravel(), g.ravel())[0, 1] > 0.99
        assert np.abs(a - g).max() < 0.2 * a.max()
        assert abs(g.sum() / a.sum() - 1) < 0.01


def test_birth_major_layout():
    (img,) = persistence_images([np.array([[0.3, 0.4]])], ImageGrid())
    # birth 0.3 is the edge between birth pixels 12 and 13; persistence 0.1 the edge between pers 4 and 5
    rows, cols = np.nonzero(img > 0.5 * img.max())
    assert set(rows) == {12, 13} and set(cols) == {4, 5}
    assert img.reshape(-1).argmax() // 32 in (12, 13)


def test_empty_inputs():
    out = persistence_images([np.zeros((0, 2)), GOLDEN], ImageGrid())
    assert out.shape == (2, 32, 32) and (out[0] == 0).all() and out[1].sum() > 0
    assert persistence_images([], ImageGrid()).shape == (0, 32, 32)
    for backend in ("persim", "gudhi"):
        assert (persistence_images([np.zeros((0, 2))], ImageGrid(backend=backend)) == 0).all()
    with pytest.raises(ValueError, match="shape"):
        persistence_images([np.zeros((3, 3))], ImageGrid())


pair = st.tuples(st.sampled_from(list(B)), st.floats(0.0, 0.75))


@settings(max_examples=30, deadline=None)
@given(st.lists(pair, min_size=1, max_size=25), st.randoms(use_true_random=False))
def test_properties_nonneg_and_order_free(pairs, rnd):
    d = np.array([(b, b + p) for b, p in pairs])
    (img,) = persistence_images([d], ImageGrid())
    assert (img >= 0).all()
    perm = list(range(len(d)))
    rnd.shuffle(perm)
    (img2,) = persistence_images([d[perm]], ImageGrid())
    assert np.abs(img - img2).max() < 1e-15


@settings(max_examples=20, deadline=None)
@given(st.lists(st.sampled_from(list(B)), min_size=1, max_size=20))
def test_diagonal_only_diagram_gives_zero_image(births):
    d = np.array([(b, b) for b in births])
    (img,) = persistence_images([d], ImageGrid())
    assert (img == 0).all()
