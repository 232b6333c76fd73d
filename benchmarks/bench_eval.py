"""The evaluation module: objects per second of THOR's decision + the THOR2 fusion + the metrics.

100,000 fabricated records (17 classes, THOR's return codes / view sets in their chooseModel pairs, L from the
layer rule: 75 % L = 7, the rest 1..7) in 2 environments × 3 occlusion levels.

* ``eval_decision_fusion_metrics``: everything after the forward passes (per-set argmax, the two-set rule for M1
  and M2, the A17 fusion, the per-set fusion, accuracies per condition with bootstrap intervals, per class,
  confusion matrices, McNemar, ECE) for the three methods, from fabricated softmax outputs. Target >= 20,000
  objects/s on 2 cores.
* ``eval_with_forward_passes``: the same plus both libraries' forward passes (real ThorMLP models, THOR's
  architecture, random weights) on X_Lmax rows of the real sizes (M1 7 × 1024, M2 7 × (1024 + 23 · 31)); the
  descriptor rows are one fabricated block of 10,000 reused for every chunk (making them is not timed).

``python benchmarks/run.py eval [--quick]`` (quick: 10,000 records, 2,000 for the forward passes; full: 100,000
records, 10,000 for the forward passes). The forward passes run through the project's
:class:`~thor2exp.eval.library.LibraryPredictor` (one pass per (family, view set, L) over both set slots,
:func:`~thor2exp.eval.decision.predict_families`), and the row reports the FLOPs they need (counted from the
plan: 2 × (L·d·512 + 512·256 + 256·128 + 128·64 + 64·17) per object, family and chosen set; on these records
1.67 sets and L = 6.25 on average, so ~29.6 MFLOP per object, 99 % of it in the first layers) and the FLOP rate
reached. 20,000 objects/s with forward passes would need ~0.59 TFLOP/s of float32 GEMM, about twice the AVX-512
FMA peak of 2 cores at ~2.5 GHz (2 × 64 FLOP/cycle); one core reaches ~70-100 GFLOP/s here. So that target is
out of reach on 2 CPU cores at float32 and is reported, not met.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from benchmarks.util import RandomThorLibrary, result

N_C = 23
CLASSES = tuple(f"class_{i:02d}" for i in range(17))
PAIRS = [((0,), 0), ((0, 1), 11), ((0, 1), 31), ((1, 2), 12), ((1, 2), 32), ((2,), 21), ((0,), 22), ((0, 1), 4),
         ((1, 2), 4)]


def _objects(n: int, rng):
    from thor2exp.eval.evaluate import ObjectInfo
    from thor2exp.eval.decision import VIEW_SETS

    y = rng.integers(0, len(CLASSES), n)
    pick = rng.integers(0, len(PAIRS), n)
    lay = np.where(rng.random(n) < 0.75, 7, rng.integers(1, 8, n))
    env = rng.integers(0, 2, n)
    occ = rng.integers(0, 3, n)
    envs, occs = ("warehouse", "lounge"), ("none", "low", "high")
    tags = [{"environment": envs[e], "occlusion": occs[o]} for e, o in zip(env.tolist(), occ.tolist())]
    objs = []
    for i in range(n):
        sets, code = PAIRS[int(pick[i])]
        v = SimpleNamespace(model_sets=tuple(VIEW_SETS[s] for s in sets), layers=int(lay[i]), return_code=code)
        objs.append(ObjectInfo(f"f{i // 6:06d}", i % 6 + 1, CLASSES[int(y[i])], tags[i], v))
    return objs, y


class _Fixed:
    """Predictor returning pre-made softmax rows (row i of x holds the object's position in column 0)."""

    class_names = CLASSES

    def __init__(self, probs):
        self.probs = probs

    def per_layer_dim(self, family):
        return 1

    def has(self, family, view_set, layers):
        return True

    def predict(self, family, view_set, layers, x):
        return self.probs[family][x[:, 0].astype(np.int64)]


def _decide_and_measure(n: int, rng) -> tuple[float, float]:
    from thor2exp.eval.evaluate import EvalParams, finish_evaluation, plan_evaluation, predict_batch
    from thor2exp.eval.rules import load_table, rule_matrix

    objs, _ = _objects(n, rng)
    table = load_table("uwis.yaml")
    possible = rule_matrix(CLASSES, type(table)({c: table.codes[u] for c, u in zip(CLASSES, sorted(table.codes))},
                                                "bench"))
    logits = {f: rng.normal(size=(n, len(CLASSES))).astype(np.float32) * 2 for f in ("m1", "m2")}
    probs = {f: np.exp(v) / np.exp(v).sum(1, keepdims=True) for f, v in logits.items()}
    params = EvalParams(fusion="final", bootstrap_resamples=1000)
    t0 = time.perf_counter()
    ep = plan_evaluation(objs, CLASSES, params, 7)
    t_plan = time.perf_counter() - t0
    x = {f: np.arange(n, dtype=np.float32)[:, None].repeat(7, axis=1) for f in ("m1", "m2")}
    pred = _Fixed(probs)
    t1 = time.perf_counter()
    predict_batch(ep, pred, np.arange(len(ep.rows)), x)
    res = finish_evaluation(ep, params, possible)
    # the per-set fusion as a second THOR2 variant on the same predictions
    from thor2exp.eval.decision import fuse_sets

    fuse_sets(ep.probs["m1"], ep.probs["m2"], ep.plan, possible, "per_set")
    t_dec = time.perf_counter() - t1
    assert res.metrics["counts"]["evaluated"] == n
    return t_plan, t_dec


def _forward_flop(plan, dims) -> float:
    """FLOPs (2 per multiply-add) of every chosen (family, set) pass of the plan, THOR's MLP (512-256-128-64-17)."""
    rest = 512 * 256 + 256 * 128 + 128 * 64 + 64 * len(CLASSES)
    n_sets = (plan.sets >= 0).sum(axis=1)
    return float(sum(2.0 * (n_sets * (plan.layers.astype(np.float64) * d * 512 + rest)).sum()
                     for d in dims.values()))


def run(quick: bool = False) -> list[dict]:
    import torch

    torch.set_num_threads(1)  # the decision / metrics part: tiny torch ops, threads only add overhead (measured)
    rng = np.random.default_rng(0)
    n = 10_000 if quick else 100_000
    _decide_and_measure(1000, np.random.default_rng(9))  # imports and first calls (torchmetrics, scipy) untimed
    t_plan, t_dec = _decide_and_measure(n, rng)
    rows = [result("eval_decision_fusion_metrics", n / t_dec, "objects/s", ">= 20000", n / t_dec >= 20000,
                   records=n, seconds=round(t_dec, 3), plan_seconds=round(t_plan, 3),
                   note="1 torch thread; plan = building the decision arrays from the records' view facts")]

    from thor2exp.eval.evaluate import EvalParams, finish_evaluation, plan_evaluation, predict_batch

    from thor2exp.eval.library import LibraryPredictor

    torch.set_num_threads(2)  # the forward passes: the 2 cores
    nf = 2_000 if quick else 10_000  # the forward passes dominate: ~30 MFLOP per object
    chunk = min(nf, 10_000)
    objs, _ = _objects(nf, np.random.default_rng(1))
    rl = RandomThorLibrary(CLASSES, N_C)
    fw = LibraryPredictor(rl.model_library())
    block = {f: np.random.default_rng(2).random((chunk, 7 * d), dtype=np.float32) for f, d in rl.dims.items()}
    params = EvalParams(bootstrap_resamples=1000)
    ep = plan_evaluation(objs, CLASSES, params, 7)
    flop = _forward_flop(ep.plan, rl.dims)
    t0 = time.perf_counter()
    t_fwd = 0.0
    for i in range(0, nf, chunk):
        pos = np.arange(i, min(i + chunk, nf))
        tf = time.perf_counter()
        predict_batch(ep, fw, pos, {f: b[:len(pos)] for f, b in block.items()})
        t_fwd += time.perf_counter() - tf
    res = finish_evaluation(ep, params, None)
    total = time.perf_counter() - t0
    assert res.metrics["counts"]["evaluated"] == nf
    rows.append(result("eval_with_forward_passes", nf / total, "objects/s", ">= 20000", nf / total >= 20000,
                       records=nf, seconds=round(total, 3), forward_seconds=round(t_fwd, 3),
                       mflop_per_object=round(flop / nf / 1e6, 2), forward_gflop_per_s=round(flop / t_fwd / 1e9, 1),
                       note="both libraries' ThorMLP forward passes at the real input sizes (LibraryPredictor, one "
                            "pass per family, view set and L), 2 torch threads"))
    return rows
