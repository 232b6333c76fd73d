"""Small deterministic stand-ins for tests and benchmarks (not used by the library itself).

* :class:`FakePalette` satisfies :class:`~thor2exp.descriptors.Palette` with a known Δ: colours are
  quantised to 4 levels per channel (64 colour sets, id = 16·(r>>6) + 4·(g>>6) + (b>>6)) and each set has a
  given φ row.
* :func:`aligned_cloud` fabricates a THOR-like final aligned cloud (min x = min y = min z = 0, x ≤ 0.75).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_SETS = 64


def color_set_id(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 → (N,) uint16 set id 16·(r>>6) + 4·(g>>6) + (b>>6) in [0, 64)."""
    q = np.asarray(rgb, dtype=np.uint16) >> 6
    return (q[:, 0] * 16 + q[:, 1] * 4 + q[:, 2]).astype(np.uint16)


@dataclass(frozen=True)
class FakePalette:
    """A palette with a known similarity matrix ``delta`` (n_c, n_c) and φ rows ``set_phi`` (64, n_c)."""

    delta: np.ndarray
    set_phi: np.ndarray

    def set_ids(self, rgb: np.ndarray) -> np.ndarray:
        return color_set_id(rgb)

    def phi(self, rgb: np.ndarray) -> np.ndarray:
        return self.set_phi[color_set_id(rgb)]

    @classmethod
    def random(cls, n_c: int, seed: int) -> "FakePalette":
        """Random symmetric Δ with unit diagonal; each set in 1-3 regions (unit mass), set 0 in none."""
        rng = np.random.default_rng(seed)
        a = rng.uniform(0.0, 1.0, (n_c, n_c))
        delta = (a + a.T) / 2.0
        np.fill_diagonal(delta, 1.0)
        phi = np.zeros((N_SETS, n_c))
        for s in range(1, N_SETS):
            k = int(rng.integers(1, min(3, n_c) + 1))
            phi[s, rng.choice(n_c, size=k, replace=False)] = 1.0 / k
        return cls(delta=delta, set_phi=phi)


def aligned_cloud(rng: np.random.Generator, n: int, extent: tuple[float, float, float] = (0.7, 0.3, 0.6)
                  ) -> np.ndarray:
    """(n, 3) float64 points uniform in a box of ``extent`` (scaled units), translated to min 0 on every axis."""
    p = rng.random((n, 3)) * np.asarray(extent, dtype=np.float64)
    return p - p.min(axis=0)
