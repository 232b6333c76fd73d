"""Parameter dataclasses: spec defaults, validation, config round trip."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from thor2exp.config import build_params, params_to_dict
from thor2exp.descriptors import (DescriptorParams, DiagramParams, ImageGrid, SliceParams, Tops2Params,
                                  strip_grid)
from thor2exp.errors import ConfigError


def test_defaults_are_the_reference_values():
    p = DescriptorParams()
    assert (p.slices.xy_decimals, p.slices.z_decimals) == (2, 1)
    assert p.diagrams.max_persistence == 0.75 and p.diagrams.construction == "thor"
    assert p.image.shape == (32, 32)
    np.testing.assert_allclose(p.image.birth_edges(), -0.025 + 0.025 * np.arange(33), atol=1e-15)
    np.testing.assert_allclose(p.image.pers_edges(), -0.025 + 0.025 * np.arange(33), atol=1e-15)
    assert p.image.variance == 0.00025 and p.max_layers == 7
    assert p.n_strips() == 31


@pytest.mark.parametrize("width,n", [(0.025, 31), (0.05, 16), (0.1, 8)])
def test_strip_counts(width, n):
    p = DescriptorParams(tops2=Tops2Params(strip_width=width))
    assert p.n_strips() == n == len(strip_grid(p.diagrams, p.tops2))


@pytest.mark.parametrize("cls,kwargs", [
    (SliceParams, {"xy_decimals": -1}),
    (SliceParams, {"z_decimals": 1.5}),
    (DiagramParams, {"column_width": 0.0}),
    (DiagramParams, {"construction": "rips"}),
    (DiagramParams, {"column_stop": -1.0}),
    (DiagramParams, {"ph0_essential": "keep"}),
    (ImageGrid, {"variance": -1.0}),
    (ImageGrid, {"birth_range": (1.0, 0.0)}),
    (ImageGrid, {"backend": "cuda"}),
    (Tops2Params, {"phi_norm": "max"}),
    (Tops2Params, {"placement": "right"}),
    (DescriptorParams, {"max_layers": 0}),
])
def test_bad_values_raise_config_error_naming_the_key(cls, kwargs):
    with pytest.raises(ConfigError) as e:
        cls(**kwargs)
    assert next(iter(kwargs)).split("_")[0] in str(e.value)


def test_config_round_trip_and_unknown_key():
    cfg = {"slices": {"z_decimals": 1}, "image": {"birth_range": [-0.025, 0.775]},
           "tops2": {"strip_width": 0.05, "phi_norm": "slice_fraction"}, "max_layers": None}
    p = build_params(DescriptorParams, cfg, "descriptor")
    assert p.tops2.strip_width == 0.05 and p.max_layers is None and p.image.birth_range == (-0.025, 0.775)
    assert build_params(DescriptorParams, params_to_dict(p), "descriptor") == p
    with pytest.raises(ConfigError, match="strip_widht"):
        build_params(DescriptorParams, {"tops2": {"strip_widht": 0.05}}, "descriptor")


def test_params_are_frozen_and_hashable():
    p = DescriptorParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.max_layers = 3  # type: ignore[misc]
    assert hash(p) == hash(DescriptorParams())
