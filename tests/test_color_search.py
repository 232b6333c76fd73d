"""Exact HyAB searches with a Euclidean pre-filter, and the membership building blocks."""

from __future__ import annotations

import numpy as np
import pytest

from thor2exp.color.lab import hyab, lens, srgb_to_lab
from thor2exp.color.membership import block_bounds, mask_nodes, unique_masks
from thor2exp.color.search import hyab_radius_pairs, max_nn_hyab, nearest_hyab


def _brute_nearest(ref, q, max_dist, exclude=None):
    d = hyab(q[:, None, :], ref[None, :, :])
    if exclude is not None:
        d[np.arange(q.shape[0]), exclude] = np.inf
    d[d > max_dist] = np.inf
    j = np.argmin(d, axis=1)  # lowest index among ties
    best = d[np.arange(q.shape[0]), j]
    return best, np.where(np.isfinite(best), j, -1)


@pytest.mark.parametrize("max_dist", [np.inf, 8.0, 2.0])
def test_nearest_hyab_equals_brute_force(rng, max_dist):
    ref = rng.normal(0, 10, (300, 3))
    q = rng.normal(0, 10, (500, 3))
    d, j = nearest_hyab(ref, q, max_dist=max_dist, k=1)
    bd, bj = _brute_nearest(ref, q, max_dist)
    np.testing.assert_array_equal(j, bj)
    np.testing.assert_array_equal(d, bd)


def test_nearest_hyab_ties_and_exclude():
    # points on an L* line: the Euclidean and HyAB orders differ off the line, ties at equal HyAB
    ref = np.array([[0, 0, 0], [2, 0, 0], [1, 1, 0], [1, -1, 0]], dtype=float)
    q = np.array([[1, 0, 0]], dtype=float)
    d, j = nearest_hyab(ref, q)
    assert d[0] == 1.0 and j[0] == 0  # four points at HyAB 1: the lowest index wins
    d, j = nearest_hyab(ref, ref, exclude=np.arange(4))
    bd, bj = _brute_nearest(ref, ref, np.inf, exclude=np.arange(4))
    np.testing.assert_array_equal(j, bj)
    np.testing.assert_array_equal(d, bd)


def test_nearest_hyab_needs_more_than_the_euclidean_candidates():
    # the Euclidean-nearest point is not the HyAB-nearest: a pure ΔL offset (HyAB 3, Euclid 3) vs a
    # diagonal a*/b* + L offset (Euclid 2.9, HyAB > 3)
    ref = np.array([[3.0, 0, 0], [2.05, 2.05, 0]], dtype=float)
    q = np.zeros((1, 3))
    d, j = nearest_hyab(ref, q, k=1)
    assert j[0] == 0 and d[0] == 3.0


def test_radius_pairs_equal_brute_force(rng):
    lab = rng.normal(0, 5, (200, 3))
    i, j, d = hyab_radius_pairs(lab, 3.0)
    full = hyab(lab[:, None], lab[None])
    bi, bj = np.nonzero(np.triu(full <= 3.0, k=1))
    np.testing.assert_array_equal(i, bi)
    np.testing.assert_array_equal(j, bj)
    np.testing.assert_array_equal(d, full[bi, bj])
    assert max_nn_hyab(lab) == pytest.approx(np.sort(full, axis=1)[:, 1].max())


def test_unique_masks_single_and_multi_word(rng):
    w1 = rng.integers(0, 4, (1, 1000)).astype(np.uint64)
    u, inv = unique_masks(w1)
    np.testing.assert_array_equal(u[:, inv], w1)
    assert u.shape[1] == 4
    w2 = rng.integers(0, 3, (2, 1000)).astype(np.uint64)
    u, inv = unique_masks(w2)
    np.testing.assert_array_equal(u[:, inv], w2)
    assert u.shape[1] == len({tuple(c) for c in w2.T.tolist()})
    assert mask_nodes(np.array([0b1010, 1], dtype=np.uint64)) == (1, 3, 64)


def test_block_bounds_contain_every_colour_of_the_block(rng):
    """The rigorous HyAB / lens bounds of the octree blocks hold for every colour in them."""
    from thor2exp.color.network import ColorNetworkParams

    class _Model:  # block_bounds needs only the colour tables and the lens parameters
        def __init__(self, params):
            from thor2exp.color.lab import srgb_float_decode, srgb_tables
            from thor2exp.color.membership import _dlin_dcode, _white_xyz

            self.params = params
            self.half_decoded = srgb_float_decode(np.arange(511) / 510.0)
            self.dlin = _dlin_dcode(np.arange(256.0))
            self.matrix = srgb_tables()[1]
            self.white = _white_xyz()

    for mode in ("atan2", "arctan"):
        model = _Model(ColorNetworkParams(hue_mode=mode))
        for side in (16, 4, 2):
            origin = rng.integers(0, 256 // side, (60, 3)) * side
            origin[:3] = [[0, 0, 0], [256 - side] * 3, [0, 0, 256 - side]]  # black, white, blue corners
            bb = block_bounds(origin, side, model)
            d = np.arange(side)
            off = np.stack(np.meshgrid(d, d, d, indexing="ij"), -1).reshape(-1, 3)
            for bi in range(origin.shape[0]):
                rgb = (origin[bi] + off).astype(np.uint8)
                lab = srgb_to_lab(rgb)
                assert hyab(lab, bb["lab"][bi]).max() <= bb["rho"][bi]
                assert np.hypot(*(lab[:, 1:] - bb["lab"][bi, 1:]).T).max() <= bb["rho_ab"][bi]
                ln = lens(lab, model.params.xi, mode)
                assert bb["chroma"][bi, 0] <= ln[:, 0].min() and ln[:, 0].max() <= bb["chroma"][bi, 1]
                assert bb["hue"][bi, 0] <= ln[:, 1].min() and ln[:, 1].max() <= bb["hue"][bi, 1]
            # the bound is useful, not vacuous: small blocks are tight
            if side == 2:
                assert np.median(bb["rho"]) < 3.0
