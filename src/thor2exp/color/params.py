"""Parameters of the Mapper colour network (spec §8.1, A1–A9) and its cache key.

:class:`ColorNetworkParams` (frozen; a bad value raises ConfigError naming ``colornet.<key>``), :func:`params_key`
(the artifact / cache key) and :func:`default_cache_dir`. The build steps are in :mod:`thor2exp.color.mapper`,
the network object in :mod:`thor2exp.color.network`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import ConfigError
from ..hashing import stable_hash
from .lab import HUE_MODES

__all__ = ["ALGORITHM_VERSION", "REDUNDANT_MODES", "EXTEND_RULES", "Progress", "ColorNetworkParams", "params_key",
           "default_cache_dir"]

#: Bump when the algorithm changes in a way that changes the artifact (part of the cache key).
ALGORITHM_VERSION = 1
REDUNDANT_MODES = ("none", "duplicates", "subsets")
EXTEND_RULES = ("core", "clustered")

#: ``progress(stage, done, total)``: optional callback for long build steps.
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class ColorNetworkParams:
    """Parameters of the Mapper colour network. Defaults are THOR2's values and the spec's proposals.

    grid_levels: sRGB levels per channel of the clustering sub-grid (spec A1; 32 -> 32,768 colours).
    eps: DBSCAN radius in HyAB units; ``None`` = ``eps_factor`` × the grid's largest 1-NN HyAB spacing (A5),
        which keeps every cube's slice of the gamut connected (≈ 6.06 for n = 32, ≈ 10.5 for n = 16).
    eps_factor: the factor of the automatic eps (A5: 1.1).
    min_samples: DBSCAN min_samples, counting the point itself (A5: 3, Kepler-Mapper's default). Kepler-Mapper
        also skips cubes with fewer points than this.
    n_cubes: intervals of the (chroma, hue) lens (THOR2: 3 and 8).
    perc_overlap: gains g1, g2 of the cover (THOR2: 10 % and 25 %), each in [0, 1).
    xi: hue offset ξ in radians (THOR2: π/8).
    hue_mode: ``"atan2"`` ((atan2(b*, a*) + ξ) mod 2π, A3) or ``"arctan"`` (the paper's literal ξ + arctan(b*/a*)).
    redundant: ``"duplicates"`` (remove nodes with identical member sets, kmapper), ``"subsets"`` (also remove
        nodes whose members are a strict subset of another node's; their colours go to the smallest superset)
        or ``"none"``.
    cyclic_edges: add the A7 edges between the first and last hue intervals.
    extend_rule: how a colour that is not a grid colour joins a cube's cluster (A8): ``"core"`` = the cluster of
        its HyAB-nearest *core* grid colour of that cube, if within eps (DBSCAN's border-point rule);
        ``"clustered"`` = the cluster of its nearest clustered (core or border) grid colour within eps.
        Grid colours always keep exactly their Mapper clusters.
    """

    grid_levels: int = 32
    eps: float | None = None
    eps_factor: float = 1.1
    min_samples: int = 3
    n_cubes: tuple[int, int] = (3, 8)
    perc_overlap: tuple[float, float] = (0.10, 0.25)
    xi: float = math.pi / 8
    hue_mode: str = "atan2"
    redundant: str = "duplicates"
    cyclic_edges: bool = True
    extend_rule: str = "core"

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"colornet.{name}={getattr(self, name)!r}: {why}")

        if isinstance(self.grid_levels, bool) or not isinstance(self.grid_levels, (int, np.integer)) \
                or not 2 <= self.grid_levels <= 256:
            raise bad("grid_levels", "must be an integer in [2, 256] (spec A1 default 32)")
        if self.eps is not None and (not isinstance(self.eps, (int, float)) or isinstance(self.eps, bool)
                                     or not math.isfinite(self.eps) or self.eps <= 0):
            raise bad("eps", "must be a positive number (HyAB units) or null for the automatic value (spec A5)")
        if not isinstance(self.eps_factor, (int, float)) or not math.isfinite(self.eps_factor) \
                or self.eps_factor <= 0:
            raise bad("eps_factor", "must be a positive number (spec A5 default 1.1)")
        if isinstance(self.min_samples, bool) or not isinstance(self.min_samples, (int, np.integer)) \
                or self.min_samples < 1:
            raise bad("min_samples", "must be an integer >= 1 (spec A5 default 3)")
        if len(self.n_cubes) != 2 or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1
                                         for n in self.n_cubes):
            raise bad("n_cubes", "must be two integers >= 1: (chroma intervals, hue intervals), e.g. [3, 8]")
        if len(self.perc_overlap) != 2 or any(not isinstance(g, (int, float)) or not 0 <= g < 1
                                              for g in self.perc_overlap):
            raise bad("perc_overlap", "must be two fractions in [0, 1), e.g. [0.10, 0.25]")
        if not isinstance(self.xi, (int, float)) or not math.isfinite(self.xi):
            raise bad("xi", "must be a finite angle in radians (THOR2: pi/8 = 0.39269908169872414)")
        if self.hue_mode not in HUE_MODES:
            raise bad("hue_mode", f"must be one of {list(HUE_MODES)}")
        if self.redundant not in REDUNDANT_MODES:
            raise bad("redundant", f"must be one of {list(REDUNDANT_MODES)}")
        if not isinstance(self.cyclic_edges, bool):
            raise bad("cyclic_edges", "must be true or false")
        if self.extend_rule not in EXTEND_RULES:
            raise bad("extend_rule", f"must be one of {list(EXTEND_RULES)}")


def params_key(params: ColorNetworkParams) -> str:
    """Cache / artifact key: a stable hash of the stage name, algorithm version and parameters."""
    return stable_hash("colornet", ALGORITHM_VERSION, params)


def default_cache_dir() -> Path:
    """The default cache folder, ``outputs/colornet`` relative to the working directory."""
    return Path("outputs") / "colornet"
