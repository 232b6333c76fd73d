"""A seeded depth-sensor model: ideal rendered depth -> RealSense-like raw depth.

The UW-IS Occluded test set was recorded with a commodity active-stereo camera (Intel RealSense, spec §7) whose
raw depth is quantised, noisy and full of missing pixels. Rendered depth is perfect, so cluttered test scenes pass it
through this model before it is written as a uint16 millimetre PNG. The model is an *approximation* of an
active-stereo sensor (no speckle simulation, no IR projector pattern, no lateral noise); each effect is a separate,
documented step with its own parameter so that tests can check it in isolation (docs/scenes.md, "Sensor model").

Steps, in this order (all random draws come from one ``np.random.default_rng(seed)`` in a fixed order):

1. **Axial noise** that grows with the square of the distance, as stereo depth error does:
   ``sigma(z) = noise_floor_m + z**2 * noise_subpixel_px / (focal_px * baseline_m)`` (metres), one Gaussian draw
   per pixel.
2. **Quantisation**: ``"disparity"`` rounds the disparity ``d = f b / z`` to multiples of ``disparity_step_px`` (so the
   depth step grows as ``z**2 * step / (f b)``, as on a real stereo camera); ``"uniform"`` rounds ``z`` to multiples of
   ``uniform_step_m``; ``"none"`` keeps floats. Writing the PNG adds the 1 mm rounding of the file format on top.
3. **Edge dropouts**: pixels within ``edge_width_px`` of a depth discontinuity of the *ideal* depth (a jump larger than
   ``edge_jump_m + edge_jump_rel * z`` between pixels of the window) are dropped with probability
   ``edge_dropout_prob``; ``edge_side="far"`` restricts the band to the farther (background) side of the jump, like the
   stereo occlusion shadow, ``"both"`` drops on both sides (flying-pixel removal).
4. **Holes**: blob-shaped missing regions covering ``hole_fraction`` of the valid pixels: a Gaussian-blurred white-noise
   field (blur sigma ``hole_size_px``) thresholded at its ``1 - hole_fraction`` quantile over the valid pixels.
5. **Random dropouts**: every pixel independently with probability ``dropout_rate``.
6. **Range**: depths outside ``[min_range_m, max_range_m]`` become invalid.

Invalid depth is 0 throughout (input and output), as in the UW-IS depth PNGs.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ConfigError

_QUANTIZATION = ("disparity", "uniform", "none")
_EDGE_SIDES = ("both", "far")


@dataclass(frozen=True)
class SensorParams:
    """Depth-sensor model parameters (defaults: a RealSense D435-like camera at 1280 x 720).

    Units: metres, pixels of the depth image, probabilities in [0, 1]. ``focal_px`` and ``baseline_m`` describe the
    stereo pair (D435: 50 mm baseline; ~640 px focal length at 1280 px width), not the colour camera.
    """

    enabled: bool = True
    min_range_m: float = 0.2
    max_range_m: float = 6.0
    focal_px: float = 640.0
    baseline_m: float = 0.05
    quantization: str = "disparity"
    disparity_step_px: float = 0.03125  # 1/32 px sub-pixel disparity resolution -> ~1 mm steps at 1 m
    uniform_step_m: float = 0.001
    noise_subpixel_px: float = 0.08  # RMS disparity error -> sigma(1 m) = 2.5 mm, sigma(2 m) = 10 mm
    noise_floor_m: float = 0.0
    edge_jump_m: float = 0.02
    edge_jump_rel: float = 0.02
    edge_width_px: int = 2
    edge_dropout_prob: float = 0.5
    edge_side: str = "both"
    hole_fraction: float = 0.01
    hole_size_px: float = 6.0
    dropout_rate: float = 0.003

    def __post_init__(self) -> None:
        if self.quantization not in _QUANTIZATION:
            raise ConfigError(f"sensor.quantization: {self.quantization!r} is not one of {list(_QUANTIZATION)}")
        if self.edge_side not in _EDGE_SIDES:
            raise ConfigError(f"sensor.edge_side: {self.edge_side!r} is not one of {list(_EDGE_SIDES)}")
        if not (0.0 <= self.min_range_m < self.max_range_m):
            raise ConfigError(
                f"sensor: need 0 <= min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}")
        for name in ("focal_px", "baseline_m", "disparity_step_px", "uniform_step_m", "hole_size_px"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"sensor.{name} must be > 0, got {getattr(self, name)}")
        for name in ("noise_subpixel_px", "noise_floor_m", "edge_jump_m", "edge_jump_rel"):
            if getattr(self, name) < 0:
                raise ConfigError(f"sensor.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("edge_dropout_prob", "dropout_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"sensor.{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if not 0.0 <= self.hole_fraction < 1.0:
            raise ConfigError(f"sensor.hole_fraction must be in [0, 1), got {self.hole_fraction}")
        if self.edge_width_px < 0:
            raise ConfigError(f"sensor.edge_width_px must be >= 0, got {self.edge_width_px}")

    def noise_sigma(self, z_m: np.ndarray | float) -> np.ndarray:
        """Axial noise standard deviation (metres) at depth ``z_m`` (metres)."""
        z = np.asarray(z_m, dtype=np.float64)
        return self.noise_floor_m + z * z * self.noise_subpixel_px / (self.focal_px * self.baseline_m)

    def quantization_step(self, z_m: np.ndarray | float) -> np.ndarray:
        """Local depth step (metres) of the quantiser at ``z_m`` (first-order for ``"disparity"``; 0 for ``"none"``)."""
        z = np.asarray(z_m, dtype=np.float64)
        if self.quantization == "disparity":
            return z * z * self.disparity_step_px / (self.focal_px * self.baseline_m)
        if self.quantization == "uniform":
            return np.full_like(z, self.uniform_step_m)
        return np.zeros_like(z)


@dataclass(frozen=True)
class SensorResult:
    """Output of :func:`apply_sensor`; all arrays (H, W).

    ``depth``: float32 metres, 0 = invalid. The masks say why a pixel that had ideal depth became invalid
    (a pixel can be in several): ``edge_band`` (bool, the discontinuity band before the random draw),
    ``edge_dropout``, ``holes``, ``dropout`` (bool), ``out_of_range`` (bool).
    """

    depth: np.ndarray
    edge_band: np.ndarray
    edge_dropout: np.ndarray
    holes: np.ndarray
    dropout: np.ndarray
    out_of_range: np.ndarray


def _window_min_max(z: np.ndarray, valid: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of the valid depths in a (2 width + 1)^2 window around each pixel (inf / -inf if none)."""
    k = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
    big = np.float32(np.finfo(np.float32).max)
    z_for_min = np.where(valid, z, big).astype(np.float32)
    z_for_max = np.where(valid, z, -big).astype(np.float32)
    zmin = cv2.erode(z_for_min, k, borderType=cv2.BORDER_REPLICATE)
    zmax = cv2.dilate(z_for_max, k, borderType=cv2.BORDER_REPLICATE)
    return zmin, zmax


def edge_band(depth_m: np.ndarray, params: SensorParams) -> np.ndarray:
    """Pixels (H, W) bool within ``edge_width_px`` of a depth discontinuity of ``depth_m`` (metres, 0 = invalid).

    A pixel p is in the band when some valid pixel q of its window satisfies ``|z_p - z_q| > thr(z_p)``
    (``edge_side="both"``) or ``z_p - z_q > thr(z_p)`` (``"far"``, p on the background side), with
    ``thr(z) = edge_jump_m + edge_jump_rel * z``. Invalid pixels are never in the band.
    """
    z = np.asarray(depth_m, dtype=np.float32)
    valid = z > 0
    if params.edge_width_px == 0:
        return np.zeros(z.shape, bool)
    zmin, zmax = _window_min_max(z, valid, int(params.edge_width_px))
    thr = params.edge_jump_m + params.edge_jump_rel * z
    far = (z - zmin) > thr
    if params.edge_side == "far":
        band = far
    else:
        band = far | ((zmax - z) > thr)
    return band & valid


def hole_mask(shape: tuple[int, int], valid: np.ndarray, params: SensorParams,
              rng: np.random.Generator) -> np.ndarray:
    """Blob-shaped holes (H, W) bool covering ``hole_fraction`` of the ``valid`` pixels (one draw of H*W normals)."""
    field = rng.standard_normal(shape).astype(np.float32)
    if params.hole_fraction <= 0 or not valid.any():
        return np.zeros(shape, bool)
    field = cv2.GaussianBlur(field, (0, 0), sigmaX=params.hole_size_px, sigmaY=params.hole_size_px,
                             borderType=cv2.BORDER_REFLECT)
    thr = np.quantile(field[valid], 1.0 - params.hole_fraction)
    return (field > thr) & valid


def quantize_depth(z_m: np.ndarray, params: SensorParams) -> np.ndarray:
    """Quantise depths ``z_m`` (metres, > 0 where valid, 0 invalid) as configured; returns float64 metres."""
    z = np.asarray(z_m, dtype=np.float64)
    out = np.zeros_like(z)
    pos = z > 0
    if params.quantization == "disparity":
        fb = params.focal_px * params.baseline_m
        k = np.rint(fb / z[pos] / params.disparity_step_px)
        k = np.maximum(k, 1.0)  # disparity 0 would be infinitely far
        out[pos] = fb / (k * params.disparity_step_px)
    elif params.quantization == "uniform":
        out[pos] = np.rint(z[pos] / params.uniform_step_m) * params.uniform_step_m
    else:
        out[pos] = z[pos]
    return out


def apply_sensor(depth_m: np.ndarray, params: SensorParams, seed: int | np.random.Generator) -> SensorResult:
    """Turn an ideal depth image into a raw sensor depth image (module docstring for the steps).

    Parameters
    ----------
    depth_m:
        (H, W) float, ideal depth along the optical axis in metres; 0 (or non-finite) = no surface.
    params:
        The sensor model; ``params.enabled=False`` returns the input (as float32, non-finite -> 0) untouched.
    seed:
        An integer seed or a Generator; the same seed gives bitwise-identical output.

    Returns
    -------
    SensorResult with ``depth`` (H, W) float32 metres, 0 = invalid, plus the per-effect masks.
    """
    z = np.asarray(depth_m, dtype=np.float64)
    if z.ndim != 2:
        raise ConfigError(f"apply_sensor: depth must be a 2-D (H, W) array, got shape {z.shape}")
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    shape = z.shape
    valid = z > 0
    none = np.zeros(shape, bool)
    if not params.enabled:
        return SensorResult(z.astype(np.float32), none, none, none, none.copy(), none.copy())
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    # Draw everything up-front, full size, in a fixed order: the stream never depends on the image content.
    noise = rng.standard_normal(shape)
    u_edge = rng.random(shape)
    u_drop = rng.random(shape)
    holes = hole_mask(shape, valid, params, rng)

    noisy = np.where(valid, z + params.noise_sigma(z) * noise, 0.0)
    noisy = np.where(noisy > 0, noisy, 0.0)
    out = quantize_depth(noisy, params)

    band = edge_band(z.astype(np.float32), params)
    edge_drop = band & (u_edge < params.edge_dropout_prob)
    drop = valid & (u_drop < params.dropout_rate)
    out_of_range = valid & ((out < params.min_range_m) | (out > params.max_range_m))
    out[edge_drop | holes | drop | out_of_range] = 0.0
    return SensorResult(out.astype(np.float32), band, edge_drop, holes, drop, out_of_range)


def depth_to_millimetres(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metres (0 = invalid) -> uint16 millimetres, rounded half-to-even; values beyond 65.535 m become 0."""
    z = np.asarray(depth_m, dtype=np.float64)
    mm = np.rint(np.where(np.isfinite(z) & (z > 0), z, 0.0) * 1000.0)
    mm[(mm > 65535) | (mm < 0)] = 0
    return mm.astype(np.uint16)
