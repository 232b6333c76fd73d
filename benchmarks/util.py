"""Small helpers shared by the benchmark modules (timing, peak memory, result rows)."""

from __future__ import annotations

import resource
import statistics
import time
from typing import Any, Callable


def result(metric: str, value: float, unit: str, target: str | None = None, ok: bool | None = None,
           **extra: Any) -> dict[str, Any]:
    """One benchmark row. ``target`` is the human-readable goal (e.g. "<= 5 ms"), ``ok`` whether it is met."""
    row = {"metric": metric, "value": float(value), "unit": unit}
    if target is not None:
        row["target"] = target
    if ok is not None:
        row["ok"] = bool(ok)
    row.update(extra)
    return row


def median_time(fn: Callable[[], Any], repeat: int = 20, warmup: int = 2) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeat`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class RandomThorLibrary:
    """A Predictor (``thor2exp.eval.decision``) over full-size ThorMLPs with random weights (eval mode), one per
    (family in m1 / m2, view set in front / side / top, L = 1..7): the real forward-pass cost without a trained
    library. ``n_c`` colour regions set the M2 width, 1024 + n_c * 31 per layer."""

    max_layers = 7

    def __init__(self, class_names: tuple[str, ...], n_c: int):
        import torch

        from thor2exp.models.mlp import ThorMLP

        self.class_names = tuple(class_names)
        self.dims = {"m1": 1024, "m2": 1024 + n_c * 31}
        self.models = {}
        for f, d in self.dims.items():
            for s in ("front", "side", "top"):
                for L in range(1, 8):
                    m = ThorMLP(L * d, len(self.class_names), seed=L)
                    m.eval()
                    self.models[(f, s, L)] = m
        self.torch = torch

    def per_layer_dim(self, family):
        return self.dims[family]

    def has(self, family, view_set, layers):
        return (family, view_set, layers) in self.models

    def predict(self, family, view_set, layers, x):
        import numpy as np

        with self.torch.inference_mode():
            return self.models[(family, view_set, layers)].predict_proba(self.torch.from_numpy(
                np.ascontiguousarray(x, dtype=np.float32))).numpy()

    def model_library(self):
        """The same models as a :class:`thor2exp.models.library.ModelLibrary` (in memory, not written), for the
        project's own :class:`thor2exp.eval.library.LibraryPredictor`."""
        from pathlib import Path

        from thor2exp.models.library import LoadedModel, ModelLibrary

        root = Path("random-library")
        models = {k: LoadedModel(m, {"class_names": list(self.class_names), "family": k[0], "view_set": k[1],
                                     "layers": k[2], "per_layer_dim": self.dims[k[0]]},
                                 root / k[0] / k[1] / f"L{k[2]}")
                  for k, m in self.models.items()}
        return ModelLibrary(root, models)
