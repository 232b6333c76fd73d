"""Bit-identity of the fused descriptor fast path with the generic code it replaces (tests/vn_reference.py)."""

from __future__ import annotations

import numpy as np
import pytest

import vn_reference as ref
from thor2exp.descriptors import DescriptorParams, ImageGrid, compute_descriptors, persistence_images
from thor2exp.descriptors import images as im
from thor2exp.descriptors.diagrams import split_pairs, thor_pairs, thor_pairs_keys
from thor2exp.descriptors.params import DiagramParams, SliceParams, Tops2Params
from thor2exp.descriptors.slicing import column_index, lattice_column_index, round_keys, z_layers
from thor2exp.testing.descriptors import FakePalette, aligned_cloud
from thor2exp.errors import EmptyDiagram, ExtentOverflow


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def _outcome(f):
    try:
        return f()
    except (EmptyDiagram, ExtentOverflow) as e:
        return type(e), str(e)


def _cloud(rng, i):
    n = int(rng.integers(1, 5000))
    ext = [(0.7, 0.3, 0.6), (0.74, 0.75, 1.2), (0.2, 0.1, 0.05), (0.8, 0.3, 0.3)][i % 4]
    p = aligned_cloud(rng, n, ext)
    if i % 5 == 1:
        p = np.round(p, 3)
    if i % 7 == 2:
        p = p - [0.003, 0.004, 0.02]  # THOR's compat translation: slightly negative coordinates
    if i % 6 == 3:
        p[:, 2] = np.where(p[:, 2] > 0.2, p[:, 2] + 0.3, p[:, 2])  # an empty z level in between
    return p


@pytest.mark.parametrize("variant", range(6))
def test_compute_descriptors_equals_generic(rng, variant):
    params = [DescriptorParams(),
              DescriptorParams(max_layers=None),
              DescriptorParams(max_layers=2, tops2=Tops2Params(strip_width=0.05)),
              DescriptorParams(tops2=Tops2Params(strip_width=0.1, placement="left", phi_norm="slice_fraction")),
              DescriptorParams(slices=SliceParams(xy_decimals=3, z_decimals=2),
                               tops2=Tops2Params(phi_norm="strip_fraction")),
              DescriptorParams(diagrams=DiagramParams(max_persistence=0.2))][variant]
    palette = FakePalette.random(6, variant)
    for i in range(12):
        pts = _cloud(rng, i)
        colors = rng.integers(0, 256, (len(pts), 3), dtype=np.uint8)
        for test_time in (True, False):
            for pal in (palette, None):
                got = _outcome(lambda: compute_descriptors(pts, colors, pal, params, test_time))
                want = _outcome(lambda: ref.compute_descriptors(pts, colors, pal, params, test_time))
                if isinstance(want, tuple) and isinstance(want[0], type):
                    assert got == want
                    continue
                assert same(got.images, want[0]) and got.n_layers == want[2]
                assert (got.embeddings is None) == (want[1] is None)
                if pal is not None:
                    assert same(got.embeddings, want[1])


def test_lattice_column_index_equals_column_index(rng):
    columns = DiagramParams().columns()
    for _ in range(50):
        x = rng.uniform(rng.uniform(-0.1, 0.1), rng.uniform(0.1, 0.8), int(rng.integers(1, 3000)))
        if rng.uniform() < 0.3:
            x = np.concatenate([x, columns[rng.integers(0, len(columns), 20)]])
        for d in (2, 3):
            k = round_keys(x, d)
            assert same(k / 10.0 ** d, np.round(x, d))
            got = _outcome(lambda: lattice_column_index(k, 10.0 ** d, columns))
            want = _outcome(lambda: column_index(np.round(x, d), columns))
            assert (got == want) if isinstance(want, tuple) else same(got, want)


def test_layers_equal_unique(rng):
    for _ in range(40):
        z = rng.uniform(-0.05, rng.uniform(0.01, 2.0), int(rng.integers(1, 3000)))
        if rng.uniform() < 0.5:
            z = np.where(z > 0.3, z + 0.5, z)
        for d in (0, 1, 2):
            layer, levels = z_layers(z, d)
            rl, rv = ref.layers(z, d)
            assert same(layer, rl) and same(levels, rv)


def test_column_pairs_and_images(rng):
    columns = DiagramParams().columns()
    grid = ImageGrid()
    for i in range(20):
        pts = _cloud(rng, i)
        if (np.round(pts[:, 0], 2) > columns[-1]).any():
            continue
        layer, levels = z_layers(pts[:, 2], 1)
        col = column_index(np.round(pts[:, 0], 2), columns)
        ky = round_keys(pts[:, 1], 2)
        pl, birth, death = thor_pairs(layer, col, np.round(pts[:, 1], 2), len(levels), columns)
        kpl, kpc, kb, kd = thor_pairs_keys(layer * len(columns) + col, ky, 100.0, len(levels), columns)
        assert same(kpl, pl) and same(kb, birth) and same(kd, death) and same(columns[kpc], birth)
        dg = split_pairs(pl, birth, death, len(levels))
        want = ref.table_images(dg, grid)
        assert same(im.column_pair_images(kpl, kpc, kb, kd, len(levels), columns, grid), want)
        assert same(persistence_images(dg, grid), want)


def test_unique_and_table_helpers(rng):
    grid = ImageGrid()
    _, _, ep, sigma = im._grid_geometry(grid)
    for _ in range(20):
        v = np.round(rng.uniform(0, 0.8, int(rng.integers(1, 300))), 2) + rng.choice([0.0, 1e-17], 1)
        v = np.concatenate([v, [0.0, -0.0]])
        u, inv = im._unique_inverse(v)
        ru, rinv = np.unique(v, return_inverse=True)
        assert np.array_equal(u, ru) and same(inv, rinv.astype(inv.dtype))
    _, eb, _, _ = im._grid_geometry(grid)
    columns = np.arange(0, 0.775, 0.025)
    for _ in range(2):  # computed, then cached: the same rows as computing them with the values of a call
        assert same(im._birth_table(columns, grid), ref.axis_factors(columns, eb, sigma))
        assert same(im._birth_table(columns, grid)[[3, 3, 0]], ref.axis_factors(columns[[3, 3, 0]], eb, sigma))
