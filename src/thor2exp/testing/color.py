"""A quick small colour network for tests (this package's and other stages').

``small_network()`` builds the Mapper on an 8³ sRGB grid (eps from spec A5: 1.1 × the grid's largest 1-NN HyAB
spacing ≈ 21.2) with the THOR2 cover, and the full 256³ membership lookup, in a few seconds. It has ~20
regions and covers > 99 % of all colours. Pass ``cache_dir`` (e.g. a session-scoped temporary folder) to build
it once and load it (well under a second) afterwards.
"""

from __future__ import annotations

import os

from ..color.network import ColorNetwork, ColorNetworkParams, get_or_build

#: Parameters of :func:`small_network`.
SMALL_PARAMS = ColorNetworkParams(grid_levels=8)


def small_network(cache_dir: str | os.PathLike | None = None, workers: int = 1) -> ColorNetwork:
    """The small test network (module docstring); cached under ``cache_dir/<key>/`` when given."""
    if cache_dir is None:
        return ColorNetwork.build(SMALL_PARAMS, workers=workers)
    return get_or_build(SMALL_PARAMS, cache_dir, workers=workers)
