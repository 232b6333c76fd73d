"""Training speed of THOR's view-set MLPs (spec §5.3) on the CPU, through the real training path.

A fabricated library of 50,000 descriptors (``--quick``: 640) is written as memory-mapped ``.npy`` files
(7 × 32 × 32 float32 persistence images, M2 also 7 × n_c × 31 colour embeddings with n_c = 23, which gives the
~6.4 M parameters of an M2 L = 7 model), wrapped in the DataModules' ``DescriptorDataset`` (one gather per
batch from the memory maps, ``nan_to_num``) and ``make_dataloader`` (batch 32, seeded shuffling, the last
partial batch kept), and trained by ``lightning.Trainer`` on ``LibraryModule`` (fused Adam, the Keras recipe).
Every epoch covers all samples (no validation pass).

Rows:

* ``M1 L=7 epoch``: seconds of one epoch of one M1 (TOPS) L = 7 model (3.85 M parameters); target <= 40 s.
* ``M2 L=7 epoch``: the same for one M2 (TOPS2) L = 7 model.
* ``M1 L=1..7 group epoch`` / ``M2 L=1..7 group epoch``: seconds per epoch of all seven models of one
  (family, view set) trained side by side (``group=true``). To keep the run short these two time the first
  ``GROUP_BATCHES`` batches and scale to the epoch (marked ``extrapolated`` in the row); ``--quick`` times the
  whole (small) epoch.
* ``sgemm``: GFLOP/s of a 2048² float32 matmul in the same process (how busy / fast the machine is), before and
  after; every row records ``torch.get_num_threads()``. On an oversubscribed machine (more runnable processes
  than cores) run it with ``OMP_NUM_THREADS=1``: two threads that wait for each other at every small kernel then
  cost up to ~25x (measured: 1.75 s vs 71 ms per M1 step at load average 7 on 2 cores).

``python benchmarks/run.py train [--quick]``.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.util import result

N_FULL, N_QUICK = 50_000, 640
N_C, N_S, LAYERS, CLASSES = 23, 31, 7, 17
GROUP_BATCHES = 200


def _sgemm_gflops(n: int = 2048, repeat: int = 5) -> float:
    import torch

    a, b = torch.rand(n, n), torch.rand(n, n)
    a @ b
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n ** 3 / statistics.median(times) / 1e9


def _fabricate(root: Path, n: int) -> dict:
    """Memory-mapped images / embeddings / labels of ``n`` fabricated descriptors (two files each, as two units)."""
    rng = np.random.default_rng(0)
    half = n // 2
    out = {"images": [], "embeddings": []}
    for u, (lo, hi) in enumerate(((0, half), (half, n))):
        img = np.lib.format.open_memmap(root / f"images{u}.npy", "w+", np.float32, (hi - lo, LAYERS, 32, 32))
        emb = np.lib.format.open_memmap(root / f"emb{u}.npy", "w+", np.float32, (hi - lo, LAYERS, N_C, N_S))
        for i in range(0, hi - lo, 4096):
            k = min(4096, hi - lo - i)
            img[i:i + k] = rng.random((k, LAYERS, 32, 32), dtype=np.float32)
            emb[i:i + k] = rng.random((k, LAYERS, N_C, N_S), dtype=np.float32)
        img.flush(), emb.flush()
        del img, emb
        out["images"].append(np.load(root / f"images{u}.npy", mmap_mode="r"))
        out["embeddings"].append(np.load(root / f"emb{u}.npy", mmap_mode="r"))
    out["labels"] = rng.integers(0, CLASSES, n).astype(np.int64)
    return out


def _epoch_seconds(arrays: dict, kind: str, layer_counts: list[int], limit_batches: int | None) -> tuple[float, int]:
    import lightning as L

    from thor2exp.data.cache import ChunkedArray
    from thor2exp.data.datamodules import DescriptorDataset, make_dataloader
    from thor2exp.models import LibraryModule

    images = ChunkedArray(arrays["images"], "images")
    emb = ChunkedArray(arrays["embeddings"], "embeddings") if kind == "tops2" else None
    n = len(arrays["labels"])
    ds = DescriptorDataset(images, np.arange(n), arrays["labels"], max(layer_counts), kind, emb)
    loader = make_dataloader(ds, 32, shuffle=True, seed=0)
    per_layer = 1024 + (N_C * N_S if kind == "tops2" else 0)
    L.seed_everything(0, verbose=False)
    module = LibraryModule(per_layer, layer_counts, CLASSES, model={}, train={"epochs": 1}, seed=0)
    times: dict[str, float] = {}

    class Timer(L.Callback):
        def on_train_epoch_start(self, trainer, pl_module):
            times["t0"] = time.perf_counter()

        def on_train_epoch_end(self, trainer, pl_module):
            times["t1"] = time.perf_counter()

    kw = {"limit_train_batches": limit_batches} if limit_batches else {}
    trainer = L.Trainer(max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                        limit_val_batches=0, callbacks=[Timer()], **kw)
    trainer.fit(module, loader)
    n_batches = limit_batches or len(loader)
    return times["t1"] - times["t0"], n_batches


def run(quick: bool) -> list[dict]:
    import torch

    n = N_QUICK if quick else N_FULL
    rows = [result("sgemm 2048^2 float32 (before)", _sgemm_gflops(), "GFLOP/s", threads=torch.get_num_threads())]
    with tempfile.TemporaryDirectory(prefix="thor2exp-bench-train-") as tmp:
        arrays = _fabricate(Path(tmp), n)
        full_batches = -(-n // 32)
        for fam, kind in (("M1", "tops"), ("M2", "tops2")):
            sec, nb = _epoch_seconds(arrays, kind, [7], None)
            target = "<= 40 s" if fam == "M1" else None
            rows.append(result(f"{fam} L=7 epoch ({n} samples, batch 32)", sec, "s", target=target,
                               ok=(sec <= 40) if fam == "M1" and not quick else None, batches=nb,
                               ms_per_step=round(1000 * sec / nb, 3), threads=torch.get_num_threads()))
        for fam, kind in (("M1", "tops"), ("M2", "tops2")):
            limit = None if quick else GROUP_BATCHES
            sec, nb = _epoch_seconds(arrays, kind, list(range(1, 8)), limit)
            epoch = sec * full_batches / nb
            label = f"{fam} L=1..7 group epoch ({n} samples" + (f", extrapolated from {nb} batches)" if limit else ")")
            rows.append(result(label, epoch, "s", batches_timed=nb, ms_per_step=round(1000 * sec / nb, 3),
                               threads=torch.get_num_threads()))
    rows.append(result("sgemm 2048^2 float32 (after)", _sgemm_gflops(), "GFLOP/s", threads=torch.get_num_threads()))
    return rows
