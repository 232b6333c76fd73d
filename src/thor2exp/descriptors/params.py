"""Frozen parameter dataclasses of the descriptor stage (defaults = THOR reference values).

Config keys equal field names: they form the ``descriptors`` block of ``conf/descriptor/*.yaml`` (whose top level
is :class:`thor2exp.describe.DescribeParams`), so
``thor2exp.config.build_params(DescriptorParams, cfg.descriptor.descriptors, "descriptor.descriptors")`` gives a
validated object.
Every field is checked in ``__post_init__``; a bad value raises :class:`~thor2exp.errors.ConfigError`
naming the key and the fix.

Spec references are to ``thor-reference-spec.md`` (§4.2 slicing, §4.3 diagrams, §4.4 images, §4.5 padding,
§8.2 A10-A14 / §8.3 TOPS2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from ..errors import ConfigError

CONSTRUCTIONS = ("thor", "ph0")
PH0_ESSENTIAL = ("drop", "bbox_diagonal")
IMAGE_BACKENDS = ("table", "persim", "gudhi")
PLACEMENTS = ("absolute", "left")
PHI_NORMS = ("none", "slice_fraction", "strip_fraction")
DELTAS = ("network", "identity")


def _check_choice(where: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"{where}={value!r} is not one of {list(allowed)}; pick one of those values.")


def _check_positive(where: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{where}={value!r} must be a finite number > 0.")


@dataclass(frozen=True)
class SliceParams:
    """Rounding of the aligned cloud before slicing (spec §4.2, §0.3).

    ``np.round(v, d)`` semantics (rint of the scaled binary value, half-to-even): x and y to
    ``xy_decimals`` (2 → 0.01 scaled units), z to ``z_decimals`` (1 → slice thickness σ1 = 0.1 scaled
    units = 4 cm for metric input). Layers are the sorted unique rounded z values.
    """

    xy_decimals: int = 2
    z_decimals: int = 1

    def __post_init__(self) -> None:
        for name in ("xy_decimals", "z_decimals"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 8:
                raise ConfigError(f"slices.{name}={v!r} must be an integer in [0, 8] (THOR: xy 2, z 1).")


@dataclass(frozen=True)
class DiagramParams:
    """Per-slice diagram construction (spec §4.3).

    * ``column_start``, ``column_stop``, ``column_width``: the column grid is exactly
      ``np.arange(column_start, column_stop, column_width)`` (THOR: 31 values 0, 0.025, ..., 0.75, some of
      them 1 ulp off their decimal value). Each rounded x is ceiling-binned to it with
      ``digitize(x, B, right=True)``; an x above the last grid value raises ``ExtentOverflow``.
    * ``max_persistence``: the test-time filter keeps pairs with death − birth ≤ this (THOR 0.75).
    * ``construction``: ``"thor"`` = THOR's column encoding (birth = column, death = column + y-extent);
      ``"ph0"`` = true 0-dimensional persistent homology of the slice's rounded (x, y) under the Rips
      (= single-linkage) filtration, births 0, deaths = Euclidean MST edge lengths (an ablation).
    * ``ph0_essential``: what the one essential (never dying) class of ``"ph0"`` becomes: ``"drop"`` (default)
      or ``"bbox_diagonal"`` (a pair (0, diagonal of the slice's xy bounding box)).
    """

    column_start: float = 0.0
    column_stop: float = 0.775
    column_width: float = 0.025
    max_persistence: float = 0.75
    construction: str = "thor"
    ph0_essential: str = "drop"

    def __post_init__(self) -> None:
        _check_positive("diagrams.column_width", self.column_width)
        _check_positive("diagrams.max_persistence", self.max_persistence)
        if not (math.isfinite(self.column_start) and math.isfinite(self.column_stop)
                and self.column_stop > self.column_start):
            raise ConfigError(
                f"diagrams.column_start/column_stop=({self.column_start!r}, {self.column_stop!r}) must be finite "
                "with column_stop > column_start (THOR: 0.0, 0.775).")
        if len(self.columns()) > 4096:
            raise ConfigError("diagrams.column_width is too small for the column range (more than 4096 columns).")
        _check_choice("diagrams.construction", self.construction, CONSTRUCTIONS)
        _check_choice("diagrams.ph0_essential", self.ph0_essential, PH0_ESSENTIAL)

    def columns(self) -> np.ndarray:
        """The column grid B, (n_columns,) float64, built by the same numpy call as THOR (fresh array)."""
        return np.arange(self.column_start, self.column_stop, self.column_width)


@dataclass(frozen=True)
class ImageGrid:
    """Persistence-image geometry (spec §4.4; THOR's effective persim 0.3.1 grid).

    Pixels of width ``pixel`` tile ``birth_range`` × ``pers_range`` (THOR: 32 × 32, edges −0.025 + 0.025 k);
    an isotropic Gaussian of ``variance`` (σ² = 0.00025 scaled units², σ ≈ 0.0158) per pair, integrated over each
    pixel, weighted by the pair's persistence. ``backend``: ``"table"`` (the separable, exact implementation,
    default), ``"persim"`` (persim's PersistenceImager, the oracle; slow) or ``"gudhi"`` (gudhi's
    PersistenceImage evaluated at the pixel centres × pixel area; an approximation, see
    docs/DEVIATIONS.md).
    """

    birth_range: tuple[float, float] = (-0.025, 0.775)
    pers_range: tuple[float, float] = (-0.025, 0.775)
    pixel: float = 0.025
    variance: float = 0.00025
    backend: str = "table"

    def __post_init__(self) -> None:
        _check_positive("image.pixel", self.pixel)
        _check_positive("image.variance", self.variance)
        for name in ("birth_range", "pers_range"):
            r = getattr(self, name)
            if (not isinstance(r, tuple) or len(r) != 2 or not all(math.isfinite(float(v)) for v in r)
                    or not r[1] > r[0]):
                raise ConfigError(f"image.{name}={r!r} must be a pair (lo, hi) of finite numbers with hi > lo.")
        _check_choice("image.backend", self.backend, IMAGE_BACKENDS)
        if self.shape[0] * self.shape[1] > 1 << 20:
            raise ConfigError("image.pixel is too small for the image ranges (more than 2^20 pixels).")

    @property
    def shape(self) -> tuple[int, int]:
        """(n_birth_pixels, n_pers_pixels); THOR (32, 32)."""
        return (_pixel_count(self.birth_range, self.pixel), _pixel_count(self.pers_range, self.pixel))

    def birth_edges(self) -> np.ndarray:
        """(n_birth_pixels + 1,) float64 pixel edges on the birth axis."""
        return _edges(self.birth_range, self.pixel)

    def pers_edges(self) -> np.ndarray:
        """(n_pers_pixels + 1,) float64 pixel edges on the persistence axis."""
        return _edges(self.pers_range, self.pixel)


def _pixel_count(rng: tuple[float, float], pixel: float) -> int:
    # Covering pixel count; a span that is a multiple of the pixel (up to roundoff) is not rounded up.
    span = float(rng[1]) - float(rng[0])
    return max(1, int(math.ceil(span / pixel - 1e-9)))


def _edges(rng: tuple[float, float], pixel: float) -> np.ndarray:
    # Pixels start at rng[0]; a span that is not a pixel multiple is padded symmetrically (persim's rule).
    n = _pixel_count(rng, pixel)
    pad = (n * pixel - (float(rng[1]) - float(rng[0]))) / 2.0
    lo = float(rng[0]) - pad
    return np.linspace(lo, lo + n * pixel + pixel, n + 1, endpoint=False, dtype=np.float64)


@dataclass(frozen=True)
class Tops2Params:
    """TOPS2 colour embeddings (THOR2 §II-B; spec §8.2 A10-A14, §8.3).

    * ``strip_width`` σ2 (scaled units): the strip grid is ``np.arange(column_start, column_stop, strip_width)``
      of the diagram params, with the same ceiling rule as the diagram columns on the same rounded x. 0.025
      (default) → n_s_max = 31 and strip j ↔ the diagram pair with birth B[j]; 0.05 → 16; 0.1 → 8 (the x in
      (0.7, 0.75] then fall into the last strip, see docs/DEVIATIONS.md).
    * ``placement``: ``"absolute"`` (row j of C^i = strip j, A11) or ``"left"`` (rows shifted so that the slice's
      first occupied strip is row 0).
    * ``phi_norm``: ``"none"`` (literal point counts, the paper), ``"slice_fraction"`` (C^i divided by the slice's
      point count) or ``"strip_fraction"`` (each Φ^j divided by its strip's point count), A12.
    * ``delta``: the similarity matrix of E^i = (C^i Δ)ᵀ: ``"network"`` (the colour network's Δ, THOR2 §II-B,
      A9) or ``"identity"`` (Δ = I, so E^i = C^iᵀ: the raw strip colour counts, no colour similarity; the
      ``tops2_no_delta`` ablation).
    """

    #: fields left out of cache keys at their default (added after keys existed; :mod:`thor2exp.hashing`)
    KEY_OPTIONAL_FIELDS: ClassVar[tuple[str, ...]] = ("delta",)

    strip_width: float = 0.025
    placement: str = "absolute"
    phi_norm: str = "none"
    delta: str = "network"

    def __post_init__(self) -> None:
        _check_positive("tops2.strip_width", self.strip_width)
        _check_choice("tops2.placement", self.placement, PLACEMENTS)
        _check_choice("tops2.phi_norm", self.phi_norm, PHI_NORMS)
        _check_choice("tops2.delta", self.delta, DELTAS)


@dataclass(frozen=True)
class DescriptorParams:
    """Everything the fused TOPS + TOPS2 computation needs (config group ``descriptor``).

    ``max_layers``: images/embeddings are produced for the first ``max_layers`` slices only (THOR test: 7;
    ``None`` keeps every slice, as THOR's training does). The true slice count is always reported, and the
    extent check and the test-time filter always look at every slice (as THOR does).
    """

    slices: SliceParams = field(default_factory=SliceParams)
    diagrams: DiagramParams = field(default_factory=DiagramParams)
    image: ImageGrid = field(default_factory=ImageGrid)
    tops2: Tops2Params = field(default_factory=Tops2Params)
    max_layers: int | None = 7

    def __post_init__(self) -> None:
        for name, cls in (("slices", SliceParams), ("diagrams", DiagramParams), ("image", ImageGrid),
                          ("tops2", Tops2Params)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"descriptor.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}.")
        m = self.max_layers
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < 1):
            raise ConfigError(f"descriptor.max_layers={m!r} must be a positive integer or null (keep all slices).")

    def n_strips(self) -> int:
        """n_s_max, the number of strips (rows of C^i): 31 for the defaults."""
        return len(strip_grid(self.diagrams, self.tops2))


def strip_grid(diagrams: DiagramParams, tops2: Tops2Params) -> np.ndarray:
    """The strip grid G = ``np.arange(column_start, column_stop, strip_width)``, (n_s_max,) float64."""
    return np.arange(diagrams.column_start, diagrams.column_stop, tops2.strip_width)
