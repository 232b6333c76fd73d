"""Mapper colour network: full build (incl. the 256³ membership), query speed, loading.

* ``lab``: sRGB -> CIELAB of all 256³ colours in 1 Mi chunks (:func:`all_srgb_lab` below), seconds and the peak RSS
  (measured first, in a fresh process); target < 1 GB.
* ``build``: ``ColorNetwork.build`` with the defaults (32³ grid; ``--quick``: 16³) and 2 k-d tree threads,
  wall seconds and the peak RSS of this process; targets <= 120 s and <= 4 GB.
* ``membership``: ``set_ids`` / ``membership`` / ``phi`` of 1,000,000 random colours (median of repeats);
  target <= 50 ms for ``membership``.
* ``load``: ``ColorNetwork.load`` of the saved artifact (median of 5); target <= 1 s.

``python benchmarks/run.py colornet [--quick]``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.util import median_time, peak_rss_mb, result


def all_srgb_lab() -> np.ndarray:
    """CIELAB (float64) of all 256³ sRGB colours, (16777216, 3), row ``i`` = colour ``index_rgb(i)``, converted in
    the library's default chunks. Memory: the output (384 MiB) plus one chunk of temporaries."""
    from thor2exp.color.lab import DEFAULT_CHUNK, N_SRGB, index_rgb, srgb_to_lab

    out = np.empty((N_SRGB, 3), dtype=np.float64)
    for start in range(0, N_SRGB, DEFAULT_CHUNK):
        stop = min(start + DEFAULT_CHUNK, N_SRGB)
        out[start:stop] = srgb_to_lab(index_rgb(np.arange(start, stop, dtype=np.int64)))
    return out


def run(quick: bool) -> list[dict]:
    from thor2exp.color import ColorNetwork, ColorNetworkParams

    rows = []
    rss0 = peak_rss_mb()
    t0 = time.perf_counter()
    lab = all_srgb_lab()
    lab_s = time.perf_counter() - t0
    rss_lab = peak_rss_mb()
    del lab
    rows.append(result("sRGB -> Lab, all 256^3 colours (1Mi chunks)", lab_s, "s"))
    rows.append(result("  peak RSS during it (process incl. imports)", rss_lab, "MiB", target="< 1024 MiB",
                       ok=rss_lab < 1024, before=rss0))

    params = ColorNetworkParams(grid_levels=16) if quick else ColorNetworkParams()
    t0 = time.perf_counter()
    net = ColorNetwork.build(params, workers=2)
    build_s = time.perf_counter() - t0
    rss = peak_rss_mb()
    label = f"{params.grid_levels}^3 grid"
    rows.append(result(f"build ({label}, incl. 256^3 membership)", build_s, "s", target="<= 120 s",
                       ok=build_s <= 120))
    for stage, sec in net.meta["build_timings"].items():
        rows.append(result(f"  build step: {stage}", sec, "s"))
    rows.append(result("build peak RSS", rss, "MiB", target="<= 4096 MiB", ok=rss <= 4096))
    rows.append(result("regions n_c", net.n_regions, ""))
    rows.append(result("edges (cyclic)", len(net.edges), "", cyclic=int(net.edge_kind.sum())))
    rows.append(result("coverage of 256^3", 100 * net.coverage, "%"))
    rows.append(result("membership sets", net.set_table.shape[0], ""))

    rgb = np.random.default_rng(0).integers(0, 256, (1_000_000, 3)).astype(np.uint8)
    t_ids = median_time(lambda: net.set_ids(rgb), repeat=15)
    t_mem = median_time(lambda: net.membership(rgb), repeat=15)
    t_phi = median_time(lambda: net.phi(rgb), repeat=7)
    rows.append(result("set_ids(1M colours)", 1000 * t_ids, "ms", target="<= 50 ms", ok=t_ids <= 0.05))
    rows.append(result("membership(1M colours) -> bool (1M, n_c)", 1000 * t_mem, "ms", target="<= 50 ms",
                       ok=t_mem <= 0.05))
    rows.append(result("phi(1M colours) -> float64 (1M, n_c)", 1000 * t_phi, "ms"))

    with tempfile.TemporaryDirectory() as tmp:
        path = net.save(Path(tmp) / net.key)
        size = sum(p.stat().st_size for p in path.iterdir()) / 2**20
        t_load = median_time(lambda: ColorNetwork.load(path), repeat=5, warmup=1)
    rows.append(result("load artifact", t_load, "s", target="<= 1 s", ok=t_load <= 1.0))
    rows.append(result("artifact size", size, "MiB"))
    return rows
