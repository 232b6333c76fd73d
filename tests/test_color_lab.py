"""sRGB -> CIELAB, HyAB and the lens (spec A2, A3)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from thor2exp.color.lab import (
    N_SRGB,
    check_rgb_uint8,
    hyab,
    index_rgb,
    lens,
    rgb_index,
    srgb_float_to_lab,
    srgb_grid,
    srgb_to_lab,
    to_uint8_rgb,
)


def _colour_reference(rgb: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    return colour.XYZ_to_Lab(colour.sRGB_to_XYZ(rgb.astype(np.float64) / 255.0), d65)


def test_lab_matches_colour_science_and_known_values(rng):
    rgb = rng.integers(0, 256, (5000, 3)).astype(np.uint8)
    lab = srgb_to_lab(rgb)
    assert lab.shape == (5000, 3) and lab.dtype == np.float64
    np.testing.assert_allclose(lab, _colour_reference(rgb), atol=1e-10)
    fixed = np.array([[0, 0, 0], [255, 255, 255], [255, 0, 0], [0, 0, 255]], dtype=np.uint8)
    got = srgb_to_lab(fixed)
    np.testing.assert_allclose(got[0], [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(got[1, 0], 100.0, atol=1e-6)
    np.testing.assert_allclose(got[2], [53.2329, 80.1112, 67.2237], atol=1e-3)  # sRGB red, D65
    assert math.hypot(got[3, 1], got[3, 2]) == pytest.approx(133.806, abs=1e-2)  # spec A2: max chroma ≈ 133.81


def test_lab_chunking_and_float_route_agree(rng):
    rgb = rng.integers(0, 256, (3001, 3)).astype(np.uint8)
    whole = srgb_to_lab(rgb)
    np.testing.assert_array_equal(whole, srgb_to_lab(rgb, chunk=1000))
    np.testing.assert_allclose(srgb_float_to_lab(rgb / 255.0), whole, atol=1e-12)
    assert srgb_to_lab(rgb, dtype=np.float32).dtype == np.float32


def test_max_chroma_of_the_gamut_is_pure_blue():
    grid = srgb_grid(32)
    c = lens(srgb_to_lab(grid))[:, 0]
    assert c.max() == pytest.approx(133.81, abs=0.01)
    assert tuple(grid[np.argmax(c)]) == (0, 0, 255)


def test_rgb_index_round_trip(rng):
    rgb = rng.integers(0, 256, (100, 3)).astype(np.uint8)
    idx = rgb_index(rgb)
    assert idx.min() >= 0 and idx.max() < N_SRGB
    np.testing.assert_array_equal(index_rgb(idx), rgb)
    assert rgb_index(np.array([[1, 2, 3]], np.uint8))[0] == (1 << 16) + (2 << 8) + 3


def test_bad_rgb_input_gives_clear_errors():
    with pytest.raises(ValueError, match="uint8"):
        check_rgb_uint8(np.zeros((3, 3), dtype=np.float64))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        check_rgb_uint8(np.zeros((3, 4), dtype=np.uint8))
    with pytest.raises(ValueError, match="NaN"):
        to_uint8_rgb(np.array([[np.nan, 0, 0]]))


def test_to_uint8_rgb_rounds_half_even_and_clips():
    out = to_uint8_rgb(np.array([[0.5, 1.5, 254.6], [-3.0, 300.0, 2.5]]))
    np.testing.assert_array_equal(out, [[0, 2, 255], [0, 255, 2]])
    np.testing.assert_array_equal(to_uint8_rgb(np.array([[1.0, 0.0, 0.5]]), scale=255), [[255, 0, 128]])


def test_srgb_grid_levels():
    g = srgb_grid(32)
    assert g.shape == (32768, 3) and g.dtype == np.uint8
    axis = np.unique(g[:, 0])
    np.testing.assert_array_equal(axis, np.round(np.linspace(0, 255, 32)).astype(np.uint8))
    assert np.all(np.diff(rgb_index(g)) > 0)  # r-major, ascending index
    with pytest.raises(ValueError):
        srgb_grid(1)


lab_values = st.tuples(st.floats(0, 100), st.floats(-128, 128), st.floats(-128, 128))


@settings(max_examples=40, deadline=None)
@given(lab_values, lab_values, lab_values)
def test_hyab_is_a_metric(x, y, z):
    x, y, z = (np.array(v) for v in (x, y, z))
    dxy, dyx = hyab(x, y), hyab(y, x)
    assert hyab(x, x) == 0.0
    assert dxy >= 0 and dxy == dyx
    assert hyab(x, z) <= dxy + hyab(y, z) + 1e-9
    eu = np.linalg.norm(x - y)
    assert eu - 1e-9 <= dxy <= math.sqrt(2) * eu + 1e-9  # the pre-filter bounds used everywhere


def test_lens_modes():
    lab = np.array([[50, 10, 0], [50, 0, 10], [50, -10, 0], [50, 0, -10], [50, 0, 0]], dtype=float)
    xi = math.pi / 8
    l2 = lens(lab, xi, "atan2")
    np.testing.assert_allclose(l2[:, 0], [10, 10, 10, 10, 0])
    np.testing.assert_allclose(l2[:, 1], [xi, math.pi / 2 + xi, math.pi + xi, 3 * math.pi / 2 + xi, xi])
    la = lens(lab, xi, "arctan")
    # the literal arctan folds opposite hues together: a* = ±10 both give ξ
    np.testing.assert_allclose(la[:, 1], [xi, math.pi / 2 + xi, xi, -math.pi / 2 + xi, xi])
    rgb = np.random.default_rng(0).integers(0, 256, (2000, 3)).astype(np.uint8)
    h = lens(srgb_to_lab(rgb), xi, "atan2")[:, 1]
    assert h.min() >= 0 and h.max() < 2 * math.pi
    with pytest.raises(ValueError, match="hue_mode"):
        lens(lab, xi, "degrees")
