"""sRGB (8-bit) -> CIELAB (D65), the HyAB colour distance and the chroma/hue lens (spec A2, A3; THOR2 §III-A).

All functions are pure and vectorised. CIELAB values are float64 unless stated otherwise: L* in [0, 100],
a*, b* roughly in [-128, 128]; the maximum chroma over the sRGB gamut is ≈ 133.806 (pure blue).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

#: Number of colours converted per colour-science call (1 Mi colours ≈ 0.5 s and ~150 MB of temporaries).
DEFAULT_CHUNK = 1 << 20

#: Number of distinct 8-bit sRGB colours, 256³.
N_SRGB = 1 << 24

HUE_MODES = ("atan2", "arctan")


def colour_science():
    """The ``colour`` (colour-science) module, imported lazily and without its optional-package warnings."""
    # colour-science prints a warning about optional packages on import; it is noise here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def d65_xy() -> np.ndarray:
    """CIE 1931 2° D65 chromaticity (0.3127, 0.3290), the illuminant of both sRGB and the CIELAB white."""
    ccs = colour_science().CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]
    return np.asarray(ccs["D65"], dtype=np.float64)


def check_rgb_uint8(rgb: np.ndarray, name: str = "rgb") -> np.ndarray:
    """Validate an (N, 3) uint8 sRGB array and return it C-contiguous.

    Raises ``ValueError`` with the fix when the dtype or shape is wrong (float colours must be rounded first,
    see :func:`to_uint8_rgb`).
    """
    arr = np.asarray(rgb)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of 8-bit sRGB colours, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(
            f"{name}: expected dtype uint8 (0..255 per channel), got {arr.dtype}; convert averaged or float "
            "colours with thor2exp.color.to_uint8_rgb(colors) (rounds half-to-even, clips to 0..255)"
        )
    return np.ascontiguousarray(arr)


def to_uint8_rgb(colors: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Round float colours (e.g. voxel averages) to 8-bit sRGB: ``clip(rint(colors * scale), 0, 255)`` (spec A8).

    ``colors``: (N, 3) in 0..255 (``scale=1``) or in 0..1 (``scale=255``). Rounding is half-to-even (np.rint).
    Returns (N, 3) uint8.
    """
    arr = np.asarray(colors, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"colors: expected shape (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("colors: contains NaN or inf; drop or fill those points before rounding")
    return np.clip(np.rint(arr * scale), 0, 255).astype(np.uint8)


def rgb_index(rgb: np.ndarray) -> np.ndarray:
    """Linear index ``(r << 16) | (g << 8) | b`` of each (N, 3) uint8 colour into a 256³ table. Returns (N,) intp."""
    rgb = check_rgb_uint8(rgb)
    idx = rgb[:, 0].astype(np.intp)
    idx <<= 16
    idx |= rgb[:, 1].astype(np.intp) << 8
    idx |= rgb[:, 2]
    return idx


def index_rgb(index: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rgb_index`: (N,) integer indices in [0, 256³) -> (N, 3) uint8 colours."""
    index = np.asarray(index, dtype=np.int64)
    out = np.empty((index.shape[0], 3), dtype=np.uint8)
    out[:, 0] = index >> 16
    out[:, 1] = (index >> 8) & 255
    out[:, 2] = index & 255
    return out


def srgb_tables() -> tuple[np.ndarray, np.ndarray]:
    """colour-science's sRGB decoding of the 256 code values (IEC 61966-2-1), (256,) float64, and its
    RGB -> XYZ matrix (3, 3) (non-negative entries)."""
    colour = colour_science()
    space = colour.RGB_COLOURSPACES["sRGB"]
    decoded = np.asarray(space.cctf_decoding(np.arange(256, dtype=np.float64) / 255.0), dtype=np.float64)
    return decoded, np.asarray(space.matrix_RGB_to_XYZ, dtype=np.float64)


def srgb_float_decode(v: np.ndarray) -> np.ndarray:
    """colour-science's sRGB decoding (IEC 61966-2-1) of real values ``v`` in [0, 1], any shape."""
    colour = colour_science()
    return np.asarray(colour.RGB_COLOURSPACES["sRGB"].cctf_decoding(np.asarray(v, dtype=np.float64)),
                      dtype=np.float64)


def linear_to_lab(lin: list[np.ndarray], matrix: np.ndarray, dtype: type) -> np.ndarray:
    """CIELAB (D65) ``dtype`` (N, 3) of linear-light RGB given as three (N,) columns ``lin``, through the 3 x 3
    RGB -> XYZ ``matrix`` (evaluated element by element, so every row rounds the same wherever it sits)."""
    colour = colour_science()
    # XYZ = M · linear, written out per element (position-independent rounding, unlike BLAS kernels)
    xyz = np.stack([lin[0] * matrix[k, 0] + lin[1] * matrix[k, 1] + lin[2] * matrix[k, 2] for k in range(3)],
                   axis=-1)
    return np.asarray(colour.XYZ_to_Lab(xyz, d65_xy()), dtype=dtype)


def srgb_to_lab(rgb: np.ndarray, chunk: int = DEFAULT_CHUNK, dtype: type = np.float64) -> np.ndarray:
    """8-bit sRGB -> CIELAB (illuminant D65, 2° observer) through colour-science (spec A2).

    IEC 61966-2-1 decoding -> linear RGB -> XYZ (colour-science's sRGB matrix, D65 white) -> CIELAB with the
    D65 white (``colour.XYZ_to_Lab``). The decoding of the 256 code values is tabulated once with
    colour-science's own ``cctf_decoding``; the result equals ``colour.sRGB_to_XYZ`` + ``colour.XYZ_to_Lab``
    to ~1e-14. ``rgb``: (N, 3) uint8. Returns (N, 3) ``dtype`` (L*, a*, b*). Works in chunks of ``chunk``
    colours, so all 256³ colours need only the output array plus ~100 MB (colour-science on all of them at
    once peaks at 3.3 GB). Colour-science's sRGB matrix is the rounded IEC one, so greys have a tiny chroma
    (~0.005), not 0.
    """
    rgb = check_rgb_uint8(rgb)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    decoded, matrix = srgb_tables()
    out = np.empty((rgb.shape[0], 3), dtype=dtype)
    for start in range(0, rgb.shape[0], chunk):
        part = rgb[start:start + chunk]
        out[start:start + chunk] = linear_to_lab([decoded[part[:, i]] for i in range(3)], matrix, dtype)
    return out


def srgb_float_to_lab(rgb01: np.ndarray) -> np.ndarray:
    """Real-valued sRGB in [0, 1] (N, 3) -> CIELAB (N, 3) float64, the same route as :func:`srgb_to_lab`."""
    rgb01 = np.asarray(rgb01, dtype=np.float64)
    if rgb01.ndim != 2 or rgb01.shape[1] != 3:
        raise ValueError(f"rgb01: expected shape (N, 3), got {rgb01.shape}")
    _, matrix = srgb_tables()
    lin = srgb_float_decode(rgb01)
    return linear_to_lab([lin[:, i] for i in range(3)], matrix, np.float64)


def hyab(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """HyAB colour difference |ΔL*| + sqrt(Δa*² + Δb*²) (Abasi et al. 2020; THOR2 eq. 2).

    ``lab1``, ``lab2``: broadcastable arrays with last axis (L*, a*, b*). Returns their broadcast shape without
    the last axis. It is a metric, and Euclidean(Lab) <= HyAB <= sqrt(2) · Euclidean(Lab), which is what makes
    Euclidean k-d tree searches usable as exact pre-filters throughout this package.
    """
    d = np.asarray(lab1) - np.asarray(lab2)
    return np.abs(d[..., 0]) + np.sqrt(d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])


def lens(lab: np.ndarray, xi: float = math.pi / 8, hue_mode: str = "atan2") -> np.ndarray:
    """The Mapper lens f_l = (chroma, hue + ξ) of THOR2 eq. 1 (spec A3).

    ``lab``: (N, 3). Returns (N, 2) float64: column 0 chroma sqrt(a*² + b*²) (CIELAB units), column 1 a hue
    angle in radians:

    * ``"atan2"`` (default, spec A3): (atan2(b*, a*) + ξ) mod 2π, in [0, 2π). With 8 intervals ξ = π/8 centres
      them on the a*/b* axes and diagonals.
    * ``"arctan"``: the paper's literal ξ + arctan(b*/a*), in (ξ − π/2, ξ + π/2]; opposite hues coincide.
      a* = 0 gives ±π/2 (sign of b*), a* = b* = 0 gives 0.
    """
    lab = np.asarray(lab, dtype=np.float64)
    if lab.ndim != 2 or lab.shape[1] != 3:
        raise ValueError(f"lab: expected shape (N, 3), got {lab.shape}")
    a, b = lab[:, 1], lab[:, 2]
    out = np.empty((lab.shape[0], 2), dtype=np.float64)
    out[:, 0] = np.sqrt(a * a + b * b)
    if hue_mode == "atan2":
        out[:, 1] = np.mod(np.arctan2(b, a) + xi, 2.0 * math.pi)
    elif hue_mode == "arctan":
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.arctan(b / a)
        h[np.isnan(h)] = 0.0
        out[:, 1] = h + xi
    else:
        raise ValueError(f"hue_mode must be one of {HUE_MODES}, got {hue_mode!r}")
    return out


def srgb_grid(levels: int) -> np.ndarray:
    """The regular sub-grid of sRGB on which the Mapper is built (spec A1): ``round(linspace(0, 255, n))`` per
    channel, all n³ combinations, r-major (index = (i_r · n + i_g) · n + i_b). Returns (n³, 3) uint8."""
    if not isinstance(levels, (int, np.integer)) or levels < 2 or levels > 256:
        raise ValueError(f"grid levels must be an integer in [2, 256], got {levels!r}")
    axis = np.round(np.linspace(0.0, 255.0, int(levels))).astype(np.uint8)
    r, g, b = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.stack([r.ravel(), g.ravel(), b.ravel()], axis=1)


def lab_to_srgb_uint8(lab: np.ndarray) -> np.ndarray:
    """(N, 3) CIELAB (D65) -> (N, 3) uint8 sRGB, clipped to the gamut and rounded (for drawing)."""
    colour = colour_science()
    if lab.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    rgb = colour.XYZ_to_sRGB(colour.Lab_to_XYZ(np.asarray(lab, dtype=np.float64), d65_xy()))
    return np.clip(np.rint(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)
