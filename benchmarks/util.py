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
