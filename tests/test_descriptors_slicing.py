"""Slicing, rounding and column binning (spec §4.2, §4.3, §0.3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from thor2exp.descriptors import DiagramParams, SliceParams, column_index, slice_cloud
from thor2exp.descriptors.slicing import ceil_index
from thor2exp.errors import ExtentOverflow, TooFewPoints

B = np.arange(0, 0.775, 0.025)


def _cloud(z, x=None, y=None):
    z = np.asarray(z, dtype=np.float64)
    x = np.zeros_like(z) if x is None else np.asarray(x, dtype=np.float64)
    y = np.zeros_like(z) if y is None else np.asarray(y, dtype=np.float64)
    return np.stack([x, y, z], axis=1)


def test_half_even_rounding_of_z_layers():
    # 0.25 -> 0.2 and 0.35 -> 0.4 (half-even on the scaled binary value); -0.04 -> -0.0 shares 0.0's layer.
    s = slice_cloud(_cloud([0.25, 0.35, -0.04, 0.0, 0.2, 0.4]), SliceParams())
    assert s.z_levels.tolist() == [0.0, 0.2, 0.4]
    assert s.layer.tolist() == [1, 2, 0, 0, 1, 2]
    assert not np.signbit(s.z_levels[0])


def test_empty_levels_are_skipped_and_indices_shift_down():
    s = slice_cloud(_cloud([0.0, 0.31, 0.29, 0.7]), SliceParams())
    assert s.z_levels.tolist() == [0.0, 0.3, 0.7]
    assert s.layer.tolist() == [0, 1, 1, 2]
    assert s.n_layers == 3 and s.n_points == 4


def test_negative_layer_from_compat_translation_bug():
    s = slice_cloud(_cloud([-0.06, 0.0, 0.1]), SliceParams())
    assert s.z_levels.tolist() == [-0.1, 0.0, 0.1]
    assert s.layer.tolist() == [0, 1, 2]


def test_xy_rounding_is_np_round():
    x = np.array([0.005, 0.015, 0.025, 0.125, -0.005, 0.7449999])
    s = slice_cloud(_cloud(np.zeros(6), x=x, y=x[::-1]), SliceParams())
    np.testing.assert_array_equal(s.x, np.round(x, 2))
    np.testing.assert_array_equal(s.y, np.round(x[::-1], 2))


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, st.integers(1, 60), elements=st.floats(-0.2, 3.0, allow_nan=False)),
       st.integers(0, 3))
def test_layers_match_numpy_unique_of_np_round(z, decimals):
    s = slice_cloud(_cloud(z), SliceParams(z_decimals=decimals))
    zr = np.round(z, decimals)
    levels, inverse = np.unique(zr, return_inverse=True)
    np.testing.assert_array_equal(s.z_levels, levels)
    np.testing.assert_array_equal(s.layer, inverse)
    np.testing.assert_array_equal(s.z_levels[s.layer], zr)


def test_bad_input():
    with pytest.raises(TooFewPoints):
        slice_cloud(np.zeros((0, 3)), SliceParams())
    with pytest.raises(ValueError, match="shape"):
        slice_cloud(np.zeros((4, 2)), SliceParams())
    with pytest.raises(ValueError, match="NaN"):
        slice_cloud(np.array([[0.0, 0.0, np.nan]]), SliceParams())


def test_column_grid_is_numpys_arange():
    cols = DiagramParams().columns()
    assert cols.shape == (31,)
    np.testing.assert_array_equal(cols, B)
    assert cols[6] == 0.15000000000000002 and cols[6] != 0.15
    assert cols[-1] == 0.75


def test_column_index_ceiling_on_grid_values():
    x = np.round(np.array([0.0, -0.01, 0.01, 0.025, 0.026, 0.05, 0.15, 0.3, 0.74, 0.75]), 2)
    idx = column_index(x, B)
    np.testing.assert_array_equal(idx, np.digitize(x, B, right=True))
    assert B[idx].tolist() == [0.0, 0.0, 0.025, 0.025, 0.05, 0.05, 0.15000000000000002,
                               0.30000000000000004, 0.75, 0.75]


def test_column_index_rejects_beyond_075():
    column_index(np.array([0.75]), B)
    with pytest.raises(ExtentOverflow) as e:
        column_index(np.array([0.1, 0.76]), B)
    assert e.value.context["max_x"] == 0.76


@settings(max_examples=30, deadline=None)
@given(arrays(np.float64, st.integers(1, 200), elements=st.floats(-0.1, 0.9, allow_nan=False)),
       st.sampled_from([0.025, 0.05, 0.1, 0.01]))
def test_ceil_index_equals_searchsorted(x, step):
    grid = np.arange(0, 0.775, step)
    for v in (x, np.round(x, 2), np.concatenate([grid, np.nextafter(grid, 1), np.nextafter(grid, -1)])):
        np.testing.assert_array_equal(ceil_index(v, grid), np.searchsorted(grid, v, side="left"))
