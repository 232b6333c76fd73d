"""The probability transforms behind the THOR2 fusion rules (docs/eval.md "Fusion rules"), as pure array functions.

Nothing here reads a file or a label of the evaluated objects: the rules that need data (``calibrated``,
``percentile``) take a :class:`FusionFit`, computed from the library's own validation rows
(:mod:`thor2exp.eval.validation`) or, in tests, fabricated.

* :func:`log_probs`: log p of softmax outputs, p clipped at the smallest normal float32 (1.2e-38) so that an
  underflowed 0 stays finite (log = -87.3); NaN (no second view set) stays NaN.
* :func:`product_probs`: the renormalised product of two class distributions, p ∝ p1 · p2 (a sum of
  log-probabilities), per view set.
* :func:`temper`: temperature scaling, p_T ∝ exp(log p / T). THOR's MLPs end in BatchNorm + softmax, so
  log p = z − logsumexp(z) for the BN outputs z, and exp(log p / T) renormalised = softmax(z / T): tempering the
  log-probabilities is exactly temperature scaling of the logits (up to the 1.2e-38 clip of underflowed p).
* :func:`fit_temperature`: the T in [T_MIN, T_MAX] minimising the mean negative log-likelihood of the true classes
  of (validation) rows; a deterministic bounded 1-D search over log T (scipy ``minimize_scalar(method="bounded")``).
* :func:`percentile_rank`: the mid-rank percentile of confidences among a sorted reference sample,
  F(c) = (#{v < c} + ½ #{v = c}) / n.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError

__all__ = ["LOG_P_FLOOR", "T_MIN", "T_MAX", "log_probs", "normalise_log", "product_probs", "temper", "nll",
           "fit_temperature", "percentile_rank", "FusionFit"]

#: the smallest normal float32: a softmax output that underflowed to 0 is clipped to it before the log
LOG_P_FLOOR = float(np.finfo(np.float32).tiny)
#: bounds of the fitted temperature (a fit at a bound is reported as such in metrics.json)
T_MIN, T_MAX = 0.01, 100.0


def log_probs(probs: np.ndarray) -> np.ndarray:
    """float64 log of probabilities clipped below at :data:`LOG_P_FLOOR`; NaN stays NaN."""
    p = np.asarray(probs, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.log(np.maximum(p, LOG_P_FLOOR))  # maximum keeps NaN


def normalise_log(logits: np.ndarray, dtype=np.float32) -> np.ndarray:
    """Softmax over the last axis of unnormalised log-probabilities (float64 arithmetic, ``dtype`` result); a row
    with a NaN is all NaN."""
    z = np.asarray(logits, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        m = np.max(z, axis=-1, keepdims=True)
        e = np.exp(z - m)
        out = e / np.sum(e, axis=-1, keepdims=True)
    return out.astype(dtype)


def product_probs(p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """p ∝ p1 · p2 over the last axis (the sum of the log-probabilities, renormalised); shapes (..., C)."""
    return normalise_log(log_probs(p1) + log_probs(p2))


def temper(probs: np.ndarray, temperature: float) -> np.ndarray:
    """p_T ∝ exp(log p / T) over the last axis (= softmax(z / T) of the logits, module docstring); T > 0."""
    t = float(temperature)
    if not (t > 0 and math.isfinite(t)):
        raise ConfigError(f"temperature {temperature!r}: a positive finite number")
    return normalise_log(log_probs(probs) / t)


def nll(logp: np.ndarray, y: np.ndarray, temperature: float = 1.0) -> float:
    """Mean negative log-likelihood of classes ``y`` (n,) under p_T of log-probabilities ``logp`` (n, C).

    Per row (m − z_y) + log1p(Σ_{j ≠ argmax} exp(z_j − m)) with m = max z: a nearly certain right row keeps its tiny
    positive loss instead of rounding to 0 (the search then still sees which temperature is sharper)."""
    z = np.asarray(logp, dtype=np.float64) / float(temperature)
    rows = np.arange(len(z))
    top = z.argmax(axis=1)
    m = z[rows, top]
    e = np.exp(z - m[:, None])
    e[rows, top] = 0.0
    return float(np.mean((m - z[rows, np.asarray(y, dtype=np.int64)]) + np.log1p(e.sum(axis=1))))


def fit_temperature(logp: np.ndarray, y: np.ndarray, bounds: tuple[float, float] = (T_MIN, T_MAX)
                    ) -> dict[str, Any]:
    """The temperature minimising :func:`nll` on rows ``logp`` (n, C) with true classes ``y`` (n,).

    A bounded scalar search over u = log T (``scipy.optimize.minimize_scalar(method="bounded")``, xatol 1e-6:
    deterministic); returns {temperature, nll_before (T = 1), nll_after, n, at_bound}. Where every row is right
    with p → 1 the optimum is the lower bound (sharpening never hurts a perfect validation set)."""
    from scipy.optimize import minimize_scalar

    logp = np.asarray(logp, dtype=np.float64)
    y = np.asarray(y, dtype=np.int64)
    if logp.ndim != 2 or len(logp) != len(y) or len(y) == 0:
        raise ConfigError(f"fit_temperature: {len(y)} labels for log-probabilities of shape {logp.shape}; need "
                          f"at least one validation row")
    if not np.isfinite(logp).all():
        raise ConfigError("fit_temperature: non-finite validation log-probabilities")
    lo, hi = math.log(bounds[0]), math.log(bounds[1])
    res = minimize_scalar(lambda u: nll(logp, y, math.exp(u)), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-6})
    t = float(math.exp(res.x))
    at_bound = bool(abs(res.x - lo) < 1e-3 or abs(res.x - hi) < 1e-3)
    return {"temperature": t, "nll_before": nll(logp, y, 1.0), "nll_after": nll(logp, y, t), "n": int(len(y)),
            "at_bound": at_bound, "bounds": [float(bounds[0]), float(bounds[1])]}


def percentile_rank(reference_sorted: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Mid-rank percentile of ``values`` among the ascending ``reference_sorted`` (n,): (#{v < c} + ½ #{v = c}) / n
    in [0, 1]; NaN stays NaN. Ties count half, so a confidence equal to every reference value gets 0.5."""
    ref = np.asarray(reference_sorted)
    if ref.ndim != 1 or len(ref) == 0:
        raise ConfigError("percentile_rank: an empty reference sample (no validation confidences)")
    v = np.asarray(values, dtype=ref.dtype)
    below = np.searchsorted(ref, v, side="left")
    upto = np.searchsorted(ref, v, side="right")
    out = (below + 0.5 * (upto - below)) / float(len(ref))
    return np.where(np.isnan(v), np.nan, out)


@dataclass(frozen=True)
class FusionFit:
    """What the fitted fusion rules know about a library: per family its temperature (``calibrated``) and its
    ascending validation confidences (``percentile``: the top-1 probability of every validation row under every
    model of the family). ``info``: what metrics.json records (source rows, NLL, cache entry)."""

    temperature: Mapping[str, float]
    confidences: Mapping[str, np.ndarray]
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        conf = {}
        for f, c in self.confidences.items():
            a = np.sort(np.asarray(c, dtype=np.float32).reshape(-1))
            if len(a) == 0 or not np.isfinite(a).all():
                raise ConfigError(f"fusion fit: family {f} has no (or non-finite) validation confidences")
            conf[f] = a
        object.__setattr__(self, "confidences", conf)
        object.__setattr__(self, "temperature", {f: float(t) for f, t in self.temperature.items()})

    def require(self, families: tuple[str, ...], what: str) -> None:
        src = self.temperature if what == "temperature" else self.confidences
        missing = [f for f in families if f not in src]
        if missing:
            raise ConfigError(f"fusion fit: no validation {what} for {missing}")
