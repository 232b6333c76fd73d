"""Recognition for a robot: frame in -> labels out, end to end (``thor2exp.robot.recognize.Recognizer``).

A synthetic 1280 x 720 frame with six objects (``thor2exp.testing.geometry.demo_frame``, 0.5 mm depth noise),
described by a warm :class:`~thor2exp.describer.FrameDescriber` with 2 worker processes (the 2 cores), then
THOR2 (M1 + M2, A17 fusion) with THOR's rule step: real :class:`~thor2exp.models.mlp.ThorMLP` models (THOR's
architecture, random weights; the speed does not depend on the weights) for every family × view set × L = 1..7
at the real input sizes (M1 7 × 1024, M2 7 × (1024 + n_c · 31)), 17 classes, run by the project's
:class:`~thor2exp.eval.library.LibraryPredictor` as ``Recognizer.load`` sets it up: one forward pass per
(family, view set, L) with every object that needs it, the passes of different models on 2 threads (the
default ``model_threads=2``), torch on 1 thread each (a few rows per call: torch's own threads only add
synchronisation, ~100x slower per call on a loaded machine). ``median_stage_models_1thread_ms``: the same passes
one after another (``model_threads=1``), measured frame by frame alternating with the default recogniser.

* ``median_recognize_frame_ms`` (target <= 60 ms) and ``p95_recognize_frame_ms``: wall time of one
  ``recognizer(rgb, depth, labels, K)`` call;
* the stage breakdown of those calls (medians): ``describe`` (clouds + descriptors + view facts, in the workers),
  ``features`` (X_L rows), ``models`` (the forward passes), ``decision`` (the rule step and the fusion);
* the describe stage split into ``clouds`` and ``descriptors`` (+ view facts), timed in one process, one thread,
  on the same six objects (the workers do the same work, two objects at a time).

The colour network is the small test network (``thor2exp.testing.color.small_network``), so n_c is smaller
than the default network's; M2's forward pass is then slightly cheaper than with the paper's network.
``python benchmarks/run.py recognize [--quick]``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import statistics
import tempfile
import time

import numpy as np

from benchmarks.util import RandomThorLibrary, result

CLASSES = tuple(f"class_{i:02d}" for i in range(17))


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs), q))


def run(quick: bool = False) -> list[dict]:
    import torch

    torch.set_num_threads(1)  # 6 rows per model call: one thread (2 threads cost ~100x more on a loaded machine)
    from thor2exp.camera import Intrinsics
    from thor2exp.testing.color import small_network
    from thor2exp.describe import DescribeParams, describe_cloud
    from thor2exp.describer import FrameDescriber
    from thor2exp.eval.evaluate import EvalParams
    from thor2exp.geometry import instance_boxes, object_cloud
    from thor2exp.testing.geometry import demo_frame
    from thor2exp.robot.recognize import Recognizer

    rep = 10 if quick else 60
    K = Intrinsics.uwis()
    rgb, depth, labels, _ = demo_frame(0, K, noise_m=0.0005)
    with tempfile.TemporaryDirectory() as tmp:
        palette = small_network(tmp)
    params = DescribeParams()
    from thor2exp.eval.library import LibraryPredictor

    models = RandomThorLibrary(CLASSES, int(palette.n_regions)).model_library()
    possible = np.random.default_rng(0).random((len(CLASSES), 8)) < 0.5
    rows: list[dict] = []
    describer = FrameDescriber(params, palette, workers=2)
    # the forward passes as Recognizer.load runs them (model_threads=2), and on 1 thread for comparison;
    # the two recognisers alternate frame by frame, so both see the same machine load
    recs = {t: Recognizer(describer, LibraryPredictor(models, threads=t), EvalParams(methods=("thor2",)), possible)
            for t in (2, 1)}
    for rec in recs.values():
        for _ in range(3):
            out = rec(rgb, depth, labels, K)
    n_ok = sum(r.recognised for r in out)
    assert [r.label for r in recs[2](rgb, depth, labels, K)] == [r.label for r in out]
    walls = {t: [] for t in recs}
    stages = {t: {k: [] for k in ("describe", "features", "models", "decision")} for t in recs}
    for _ in range(rep):
        for t, rec in recs.items():
            t0 = time.perf_counter()
            rec(rgb, depth, labels, K)
            walls[t].append(time.perf_counter() - t0)
            for k in stages[t]:
                stages[t][k].append(rec.last_timing[k])
    for rec in recs.values():
        rec.predictor.close()
    describer.close()
    stages_1 = stages[1]
    walls, stages = walls[2], stages[2]
    med = statistics.median(walls) * 1e3
    rows.append(result("median_recognize_frame_ms", med, "ms", "<= 60 ms", med <= 60, objects=len(out),
                       recognised=n_ok, repeats=rep, note="1280x720, 6 objects, FrameDescriber 2 workers, THOR2"))
    rows.append(result("p95_recognize_frame_ms", _pct(walls, 95) * 1e3, "ms"))
    for k, v in stages.items():
        rows.append(result(f"median_stage_{k}_ms", statistics.median(v) * 1e3, "ms"))
    rows.append(result("median_stage_models_1thread_ms", statistics.median(stages_1["models"]) * 1e3, "ms",
                       note="the same passes one after another (LibraryPredictor threads=1)"))
    # the describe stage split, in one process (one thread): clouds, then descriptors + view facts
    boxes = instance_boxes(labels)
    tc, td = [], []
    for _ in range(max(3, rep // 6)):
        t0 = time.perf_counter()
        clouds = [object_cloud(rgb, depth, labels, k, K, params.cloud, box=boxes[k]) for k in sorted(boxes)]
        t1 = time.perf_counter()
        for c in clouds:
            describe_cloud(c, params, palette)
        td.append(time.perf_counter() - t1)
        tc.append(t1 - t0)
    rows.append(result("median_stage_clouds_one_process_ms", statistics.median(tc) * 1e3, "ms",
                       note="6 objects, one thread (the workers share this 2-ways)"))
    rows.append(result("median_stage_descriptors_one_process_ms", statistics.median(td) * 1e3, "ms",
                       note="TOPS + TOPS2 + view facts of 6 objects, one thread"))
    return rows
