"""Properties of the depth-sensor model (thor2exp.render.sensor)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from thor2exp.errors import ConfigError
from thor2exp.render.sensor import (
    SensorParams,
    apply_sensor,
    depth_to_millimetres,
    edge_band,
    quantize_depth,
)

QUIET = dict(noise_subpixel_px=0.0, noise_floor_m=0.0, hole_fraction=0.0, dropout_rate=0.0, edge_dropout_prob=0.0)


def _plane(z: float, shape=(120, 160)) -> np.ndarray:
    return np.full(shape, z, np.float64)


def test_disparity_quantisation_lands_on_the_disparity_grid(rng):
    p = SensorParams(**QUIET)
    z = rng.uniform(0.3, 3.0, size=(50, 60))
    out = apply_sensor(z, p, seed=0).depth.astype(np.float64)
    fb = p.focal_px * p.baseline_m
    k = fb / out / p.disparity_step_px  # must be (float32-rounded) integers
    assert np.allclose(k, np.rint(k), atol=1e-2)
    # the local step grows as z^2: distinct levels near 2.5 m are ~ (2.5/0.5)^2 = 25x further apart than near 0.5 m
    near = np.unique(quantize_depth(np.linspace(0.5, 0.52, 2000), p))
    far = np.unique(quantize_depth(np.linspace(2.5, 2.52, 2000), p))
    ratio = np.median(np.diff(far)) / np.median(np.diff(near))
    assert 20 < ratio < 30
    assert np.isclose(np.median(np.diff(near)), p.quantization_step(0.51), rtol=0.05)


def test_uniform_quantisation_step(rng):
    p = SensorParams(quantization="uniform", uniform_step_m=0.004, **QUIET)
    out = apply_sensor(rng.uniform(0.5, 2.0, size=(40, 40)), p, seed=1).depth.astype(np.float64)
    steps = out / 0.004
    assert np.allclose(steps, np.rint(steps), atol=1e-4)
    assert np.abs(out - quantize_depth(out, p)).max() < 1e-6


def test_no_quantisation_and_no_noise_is_identity(rng):
    p = SensorParams(quantization="none", **QUIET)
    z = rng.uniform(0.5, 2.0, size=(30, 30))
    assert np.allclose(apply_sensor(z, p, seed=3).depth, z.astype(np.float32))


def test_noise_grows_with_distance():
    p = SensorParams(quantization="none", hole_fraction=0.0, dropout_rate=0.0, edge_dropout_prob=0.0)
    stds = []
    for z in (0.5, 1.0, 2.0):
        out = apply_sensor(_plane(z), p, seed=7).depth.astype(np.float64)
        stds.append(out[out > 0].std())
    assert stds[0] < stds[1] < stds[2]
    for z, s in zip((0.5, 1.0, 2.0), stds):
        assert s == pytest.approx(float(p.noise_sigma(z)), rel=0.05)
    assert stds[2] / stds[1] == pytest.approx(4.0, rel=0.1)  # sigma ~ z^2


@pytest.mark.parametrize("rate", [0.01, 0.05])
def test_dropout_fraction_near_configured_rate(rate):
    p = SensorParams(**{**QUIET, "dropout_rate": rate})
    r = apply_sensor(_plane(1.0, (200, 300)), p, seed=11)
    frac = float((r.depth == 0).mean())
    n = 200 * 300
    assert abs(frac - rate) < 5 * np.sqrt(rate * (1 - rate) / n)
    assert np.array_equal(r.depth == 0, r.dropout)


@pytest.mark.parametrize("fraction", [0.02, 0.1])
def test_hole_fraction_near_configured_rate_and_blobby(fraction):
    p = SensorParams(**{**QUIET, "hole_fraction": fraction, "hole_size_px": 4.0})
    r = apply_sensor(_plane(1.2, (180, 240)), p, seed=5)
    frac = float(r.holes.mean())
    assert frac == pytest.approx(fraction, abs=0.002)
    assert np.array_equal(r.depth == 0, r.holes)
    # holes are blobs, not salt: most hole pixels have a hole neighbour
    h = r.holes
    neighbour = np.zeros_like(h)
    neighbour[1:] |= h[:-1]
    neighbour[:-1] |= h[1:]
    neighbour[:, 1:] |= h[:, :-1]
    neighbour[:, :-1] |= h[:, 1:]
    assert (neighbour & h).sum() > 0.8 * h.sum()


def _step_scene() -> np.ndarray:
    z = _plane(1.5, (100, 160))
    z[30:70, 50:110] = 0.9  # a box in front of a wall: a 0.6 m discontinuity around the box
    return z


def test_edge_dropouts_sit_at_depth_discontinuities():
    p = SensorParams(**{**QUIET, "edge_dropout_prob": 1.0, "edge_width_px": 2})
    z = _step_scene()
    r = apply_sensor(z, p, seed=2)
    dropped = r.depth == 0
    assert dropped.any()
    assert np.array_equal(dropped, r.edge_band)
    # every dropped pixel is within 2 px (Chebyshev) of the box outline; the flat interiors keep their depth
    rows, cols = np.nonzero(dropped)
    d_r = np.minimum(np.abs(rows - 29.5), np.abs(rows - 69.5))
    d_c = np.minimum(np.abs(cols - 49.5), np.abs(cols - 109.5))
    inside_r = (rows >= 28) & (rows <= 71)
    inside_c = (cols >= 48) & (cols <= 111)
    near_outline = ((d_r <= 2.5) & inside_c) | ((d_c <= 2.5) & inside_r)
    assert near_outline.all()
    assert (r.depth[40:60, 60:100] > 0).all() and (r.depth[:20] > 0).all()
    # the full outline is covered: both sides of each edge, 2 px wide each
    assert dropped[29, 80] and dropped[30, 80] and dropped[28, 80] and dropped[31, 80]
    assert not dropped[26, 80] and not dropped[33, 80]


def test_edge_side_far_drops_only_the_background_side():
    p = SensorParams(**{**QUIET, "edge_dropout_prob": 1.0, "edge_width_px": 2, "edge_side": "far"})
    z = _step_scene()
    band = edge_band(z.astype(np.float32), p)
    assert band.any()
    assert np.all(z[band] == 1.5)  # only wall pixels, none of the box
    assert band[28, 80] and not band[30, 80]


def test_edge_dropout_probability_is_respected():
    p = SensorParams(**{**QUIET, "edge_dropout_prob": 0.5, "edge_width_px": 3})
    r = apply_sensor(_step_scene(), p, seed=9)
    n_band = r.edge_band.sum()
    frac = r.edge_dropout.sum() / n_band
    assert abs(frac - 0.5) < 5 * np.sqrt(0.25 / n_band)
    assert not (r.edge_dropout & ~r.edge_band).any()


def test_flat_tilted_surface_has_no_edges():
    rows = np.arange(120)[:, None] * np.ones((1, 160))
    z = 0.8 + 0.004 * rows  # a table seen at an angle: smooth, no discontinuity
    assert not edge_band(z.astype(np.float32), SensorParams()).any()


def test_range_limits_and_invalid_input():
    p = SensorParams(**QUIET, min_range_m=0.5, max_range_m=2.0)
    z = np.array([[0.3, 1.0, 2.5, 0.0, np.nan, np.inf]])
    r = apply_sensor(z, p, seed=0)
    assert r.depth[0, 1] > 0
    assert (r.depth[0, [0, 2, 3, 4, 5]] == 0).all()
    assert r.out_of_range[0, 0] and r.out_of_range[0, 2] and not r.out_of_range[0, 3]


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_seeded_and_deterministic(seed):
    p = SensorParams(hole_fraction=0.05, dropout_rate=0.02)
    z = _step_scene()
    a, b = apply_sensor(z, p, seed), apply_sensor(z, p, seed)
    assert np.array_equal(a.depth, b.depth)
    c = apply_sensor(z, p, seed + 1)
    assert not np.array_equal(a.depth, c.depth)
    assert a.depth.dtype == np.float32 and (a.depth >= 0).all()


def test_disabled_sensor_passes_depth_through(rng):
    z = rng.uniform(0.5, 2, (10, 10))
    out = apply_sensor(z, SensorParams(enabled=False), seed=0).depth
    assert np.array_equal(out, z.astype(np.float32))


def test_millimetre_conversion():
    mm = depth_to_millimetres(np.array([[0.0, 0.2604, 1.0, 70.0, np.nan]]))
    assert mm.dtype == np.uint16
    assert mm.tolist() == [[0, 260, 1000, 0, 0]]


@pytest.mark.parametrize("bad", [dict(quantization="dots"), dict(edge_side="left"), dict(dropout_rate=1.5),
                                 dict(hole_fraction=1.0), dict(min_range_m=3.0, max_range_m=2.0),
                                 dict(baseline_m=0.0)])
def test_bad_params_raise_config_error(bad):
    with pytest.raises(ConfigError):
        dataclasses.replace(SensorParams(), **bad)


def test_wrong_shape_raises():
    with pytest.raises(ConfigError):
        apply_sensor(np.ones((2, 2, 1)), SensorParams(), seed=0)
