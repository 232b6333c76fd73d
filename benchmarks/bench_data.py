"""Descriptor cache and DataModules: pre-computation throughput and loading speed.

* ``precompute``: descriptors per second computed by ``thor2exp.cache.prepare`` for synthetic views
  (a fabricated library of 3 ray-cast boxes at THOR's 800 x 600 camera, 432 views x 4 flips; the real
  ``describe_synthetic_view``; TOPS only and TOPS + TOPS2 with the small 8³-grid test colour network), with
  1 and 2 worker processes (2 cores); best of 2 runs, every run's seconds in the row. Worker start-up
  (spawn + imports, ~1 s per worker) is included.
* ``load``: a cache entry of 100,000 descriptors (7 × 32 × 32 float32 images + metadata, 348 units of 288 as on
  the reference sphere, 2.9 GB) fabricated from random arrays, then (a) ``open_entry`` (size check) + the
  metadata arrays in memory + the library rows + the memory maps of every image (what ``setup()`` loads),
  target <= 2 s; the 80/20 split and the one-off sklearn import are reported apart; (b) reading every
  descriptor into memory (from the page cache, just written) and a random batch of 32; (c) a full CRC-32
  verification (what a ``prepare_data`` hit costs).

``python benchmarks/run.py data [--quick]`` (quick: 10,000 descriptors, fewer views).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.util import peak_rss_mb, result


def _fabricate_entry(root: Path, n_total: int, per_unit: int = 288, layers: int = 7):
    """Write a complete cache entry of random descriptors with the synthetic stage's array layout."""
    from thor2exp import cache
    from thor2exp.cache.core import write_json

    rng = np.random.default_rng(0)
    n_units = -(-n_total // per_unit)
    units = [f"o{u // 33:03d}_p{10 + 5 * (u % 33):03d}" for u in range(n_units)]
    entry = root / "synthetic_views" / "bench"
    meta = {"format": cache.CACHE_FORMAT, "format_version": cache.CACHE_FORMAT_VERSION, "stage": "synthetic_views",
            "stage_version": 1, "key": "bench", "units": units}
    left = n_total
    for u, name in enumerate(units):
        n = min(per_unit, left)
        left -= n
        j = np.arange(n)
        arrays = {
            "images": rng.random((n, layers, 32, 32), dtype=np.float32),
            "n_layers": np.full(n, layers, np.int16),
            "need_to_flip": np.zeros(n, bool),
            "class_id": np.full(n, u // 33, np.int16),
            "azimuth": ((j // 4) * 5).astype(np.int16),
            "polar": np.full(n, 10 + 5 * (u % 33), np.int16),
            "flip": (j % 4).astype(np.int8),
        }
        cache.write_unit(entry / "units", name, cache.UnitResult(arrays))
    write_json(entry / "meta.json", {**meta, "status": "complete"})
    write_json(entry / "COMPLETE", {"key": "bench"})
    return entry


def _bench_load(quick: bool) -> list[dict]:
    from thor2exp import cache
    from thor2exp.cache.core import write_json
    from thor2exp.data.library import library_rows, stratified_split

    n_total = 10_000 if quick else 100_000
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_data_") as tmp:
        t0 = time.perf_counter()
        entry_path = _fabricate_entry(Path(tmp), n_total)
        t_write = time.perf_counter() - t0
        gb = sum(p.stat().st_size for p in entry_path.rglob("*.npy")) / 1e9

        t0 = time.perf_counter()
        import sklearn.model_selection  # noqa: F401  (a one-off per process, reported apart)
        t_sklearn = time.perf_counter() - t0

        t0 = time.perf_counter()
        entry = cache.open_entry(entry_path)
        meta = {k: entry.small(k) for k in ("class_id", "azimuth", "polar", "flip")}
        samples = np.stack([meta["class_id"], meta["azimuth"], meta["polar"], meta["flip"]], 1).astype(np.int64)
        lib = library_rows(samples[::-1], **meta)  # an arbitrary sample order, resolved against the rows
        images = entry.array("images")
        t_setup = time.perf_counter() - t0
        t0 = time.perf_counter()
        tr, va = stratified_split(lib.labels, 0.2, 2022)
        t_split = time.perf_counter() - t0
        assert len(lib) == n_total and len(tr) + len(va) == n_total and images.shape[0] == n_total

        t0 = time.perf_counter()
        total = 0.0
        for start in range(0, n_total, 8192):
            block = images.take(np.arange(start, min(start + 8192, n_total)))
            total += float(block[:, 0, 0, 0].sum())
        t_read = time.perf_counter() - t0

        t0 = time.perf_counter()
        perm = np.random.default_rng(1).permutation(n_total)[:32 * 200]
        for b in range(200):
            images.take(perm[32 * b:32 * (b + 1)])
        t_batch = (time.perf_counter() - t0) / 200

        t0 = time.perf_counter()
        cache.open_entry(entry_path, verify="checksum")
        t_crc = time.perf_counter() - t0

    tag = f"{n_total // 1000}k"
    rows.append(result(f"load/write_{tag}", t_write, "s", data_gb=round(gb, 3)))
    rows.append(result(f"load/open_mmap_{tag}", t_setup, "s", target="<= 2 s", ok=t_setup <= 2.0))
    rows.append(result(f"load/split_80_20_{tag}", t_split, "s"))
    rows.append(result("load/sklearn_import_once", t_sklearn, "s"))
    rows.append(result(f"load/read_all_{tag}", t_read, "s", gb_per_s=round(gb / t_read, 2)))
    rows.append(result("load/random_batch_32", t_batch * 1e3, "ms"))
    rows.append(result(f"load/verify_crc32_{tag}", t_crc, "s", gb_per_s=round(gb / t_crc, 2)))
    return rows


def _bench_precompute(quick: bool) -> list[dict]:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from fabricate import make_synthetic_library  # the readers' test fabricator (ray-cast boxes)

    from thor2exp.data.datamodules import describe_params, prepare_stage
    from thor2exp.data.stages import SyntheticDescriptorStage

    kw = _LIB_KW[quick]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_data_pre_") as tmp:
        tmp = Path(tmp)
        make_synthetic_library(tmp / "lib", **kw)
        n_views = len(kw["objects"]) * len(kw["azimuths"]) * len(kw["polars"])
        describe = describe_params(None)
        runs = [("tops", None, 1), ("tops", None, 2)]
        net = _small_colornet(tmp / "cache_colornet")
        if net is not None:
            runs += [("tops2", net, 1), ("tops2", net, 2)]
        repeats = 1 if quick else 2  # best of: other processes on the 2 shared cores only ever slow a run down
        for kind, net_params, workers in runs:
            stage = SyntheticDescriptorStage(tmp / "lib", describe, net_params, tmp / "cache_colornet")
            rates, secs = [], []
            for r in range(repeats):
                t0 = time.perf_counter()
                rep = prepare_stage(stage, tmp / f"cache_{kind}_{workers}_{r}", workers=workers, progress=False)
                dt = time.perf_counter() - t0
                rates.append(rep.n_records / dt)
                secs.append(round(dt, 2))
            extra = {"views": n_views, "descriptors": rep.n_records, "skipped_views": rep.skips.total,
                     "seconds_per_run": secs, "image": "x".join(map(str, kw["size"]))}
            if net_params is not None:
                extra["colornet_grid_levels"] = net_params.grid_levels
            rows.append(result(f"precompute/{kind}_{workers}worker", max(rates), "descr/s", **extra))
    return rows


def _small_colornet(cache_dir: Path):
    """A small colour network for the TOPS2 rows (the colour engineer's test network when available)."""
    try:
        from thor2exp.testing.color import small_network
    except ImportError:
        return None
    net = small_network()
    net.save(cache_dir / net.key)
    return net.params


# Fabricated libraries: boxes of YCB-like sizes, rendered at THOR's 800 x 600 camera (quick: 400 x 300).
_BOXES = (("box_a", (0.10, 0.06, 0.04), (200, 30, 30)), ("box_b", (0.12, 0.12, 0.02), (40, 60, 210)),
          ("box_c", (0.05, 0.05, 0.09), (40, 190, 60)))
_LIB_KW = {
    True: dict(objects=_BOXES[:2], azimuths=(0, 60, 120, 180), polars=(40, 140), size=(400, 300)),
    False: dict(objects=_BOXES, azimuths=tuple(range(0, 360, 15)), polars=(30, 50, 70, 110, 130, 150),
                size=(800, 600)),
}


def run(quick: bool = False) -> list[dict]:
    rows = _bench_load(quick)
    rows += _bench_precompute(quick)
    rows.append(result("peak_rss", peak_rss_mb(), "MiB"))
    return rows
