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

* ``demo <family>/<view set> L=1..6``: the demo's six (family, view set) groups at their own sizes (training rows
  922 / 922 / 1,638 per set, 230 / 230 / 410 validation rows, L_max = 6, 16 classes, M2 width 1024 + 23 x 31), one
  process, one thread, trained as ``thor2-train`` does (Lightning, per-epoch validation, keep_freed_memory): wall and
  CPU ms per training step over whole epochs (validation included), and the seconds THOR's 100 epochs cost.
* ``demo ... glibc default``: the same for the largest group without :func:`thor2exp.models.runtime.keep_freed_memory`
  (what that setting saves).
* ``demo two groups at once``: the two largest groups in two processes side by side (what ``jobs=2`` runs): ms per
  step of each (memory bandwidth is shared).
* ``demo training estimate``: the sum of the six groups' 100-epoch CPU seconds / 2 processes (a perfect split; the
  plan of :mod:`thor2exp.models.schedule` is within ~1 % of it), for one seed.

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


#: the demo's groups: (family, view set, training rows, validation rows); M1 1024, M2 1024 + 23 * 31 per layer
DEMO_GROUPS = (("m1", "front", 922, 230), ("m1", "side", 922, 230), ("m1", "top", 1638, 410),
               ("m2", "front", 922, 230), ("m2", "side", 922, 230), ("m2", "top", 1638, 410))
DEMO_LAYERS, DEMO_CLASSES, DEMO_EPOCHS = 6, 16, 100


def _demo_group(family: str, n_train: int, n_val: int, epochs: int, keep: bool) -> dict:
    """Train one demo-sized group for ``epochs`` epochs as thor2-train does; wall / CPU ms per training step."""
    import lightning as L
    import torch

    from thor2exp.data.cache import ChunkedArray
    from thor2exp.data.datamodules import DescriptorDataset, make_dataloader
    from thor2exp.models import LibraryModule
    from thor2exp.models.runtime import keep_freed_memory

    if keep:
        keep_freed_memory()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    n = n_train + n_val
    img = rng.random((n, DEMO_LAYERS, 32, 32), dtype=np.float32) * 1e-3
    emb = rng.random((n, DEMO_LAYERS, N_C, N_S), dtype=np.float32)
    labels = rng.integers(0, DEMO_CLASSES, n).astype(np.int64)
    kind = "tops" if family == "m1" else "tops2"
    images, embs = ChunkedArray([img], "images"), ChunkedArray([emb], "embeddings") if kind == "tops2" else None
    mk = lambda rows: DescriptorDataset(images, rows, labels[rows], DEMO_LAYERS, kind, embs)
    tr, va = mk(np.arange(n_train)), mk(np.arange(n_train, n))
    per_layer = 1024 + (N_C * N_S if kind == "tops2" else 0)
    L.seed_everything(0, verbose=False)
    module = LibraryModule(per_layer, list(range(1, DEMO_LAYERS + 1)), DEMO_CLASSES, model={}, train={"epochs": epochs},
                           seed=0)
    marks: dict[str, float] = {}

    class Timer(L.Callback):
        def on_train_start(self, trainer, pl_module):
            marks["w0"], marks["c0"] = time.perf_counter(), time.process_time()

        def on_train_end(self, trainer, pl_module):
            marks["w1"], marks["c1"] = time.perf_counter(), time.process_time()

    trainer = L.Trainer(max_epochs=epochs, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                        callbacks=[Timer()])
    trainer.fit(module, make_dataloader(tr, 32, shuffle=True, seed=0), make_dataloader(va, 32))
    steps = int(trainer.global_step)
    return {"steps": steps, "wall_ms": 1000 * (marks["w1"] - marks["w0"]) / steps,
            "cpu_ms": 1000 * (marks["c1"] - marks["c0"]) / steps}


def _demo_pair(args) -> dict:
    return _demo_group(*args)


def _demo_rows(quick: bool) -> list[dict]:
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    epochs = 1 if quick else 3
    rows, total_cpu_s = [], 0.0
    ctx = get_context("spawn")
    for fam, vs, n_tr, n_va in DEMO_GROUPS:
        with ProcessPoolExecutor(1, mp_context=ctx) as pool:  # a fresh process per group, as a jobs>1 worker
            r = pool.submit(_demo_pair, (fam, n_tr, n_va, epochs, True)).result()
        steps_100 = DEMO_EPOCHS * -(-n_tr // 32)
        total_cpu_s += r["cpu_ms"] * steps_100 / 1000
        rows.append(result(f"demo {fam}/{vs} L=1..{DEMO_LAYERS} ({n_tr} rows, batch 32)", r["wall_ms"], "ms/step",
                           cpu_ms_per_step=round(r["cpu_ms"], 2), epochs_timed=epochs,
                           seconds_100_epochs=round(r["wall_ms"] * steps_100 / 1000, 1)))
    with ProcessPoolExecutor(1, mp_context=ctx) as pool:
        r = pool.submit(_demo_pair, ("m2", 1638, 410, epochs, False)).result()
    rows.append(result("demo m2/top L=1..6, glibc default (no keep_freed_memory)", r["wall_ms"], "ms/step",
                       cpu_ms_per_step=round(r["cpu_ms"], 2), epochs_timed=epochs))
    with ProcessPoolExecutor(2, mp_context=ctx) as pool:
        futs = [pool.submit(_demo_pair, (f, n, v, epochs, True)) for f, n, v in (("m2", 1638, 410), ("m1", 1638, 410))]
        both = [f.result() for f in futs]
    rows.append(result("demo two groups at once (m2/top + m1/top, 2 processes): m2/top", both[0]["wall_ms"],
                       "ms/step", cpu_ms_per_step=round(both[0]["cpu_ms"], 2), m1_top_ms_per_step=round(
                           both[1]["wall_ms"], 2)))
    rows.append(result("demo training estimate, one seed (6 groups x 100 epochs, CPU / 2 processes)",
                       total_cpu_s / 2, "s", target="two seeds + the rest <= 45 min"))
    return rows


def run(quick: bool) -> list[dict]:
    import torch

    rows = [result("sgemm 2048^2 float32 (before)", _sgemm_gflops(), "GFLOP/s", threads=torch.get_num_threads())]
    rows += _demo_rows(quick)
    n = N_QUICK if quick else N_FULL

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
