"""Colour space, HyAB distance and the Mapper colour network of THOR2 (paper §III-A, spec §8.1, A1–A9).

Public API::

    from thor2exp.color import ColorNetwork, ColorNetworkParams, get_or_build
    net = get_or_build(ColorNetworkParams(), "outputs/colornet")   # cached under outputs/colornet/<key>/
    phi = net.phi(rgb_uint8)            # (N, n_c) float64, rows sum to 1 (or 0 for uncovered colours)
    ids = net.set_ids(rgb_uint8)        # (N,) uint16; phi == net.set_phi[ids]
    net.delta                           # (n_c, n_c) float64 similarity matrix Δ

See ``docs/color.md``.
"""

from .lab import hyab, lens, srgb_grid, srgb_to_lab, to_uint8_rgb
from .network import ColorNetwork, ColorNetworkParams, default_cache_dir, get_or_build

__all__ = [
    "ColorNetwork",
    "ColorNetworkParams",
    "default_cache_dir",
    "get_or_build",
    "hyab",
    "lens",
    "srgb_grid",
    "srgb_to_lab",
    "to_uint8_rgb",
]
