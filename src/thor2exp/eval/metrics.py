"""Metrics of one evaluation: accuracies per condition (micro-average over objects, spec §6.7), per class, the
confusion matrix (torchmetrics), seeded 95 % bootstrap intervals, the exact McNemar test and the expected
calibration error with its reliability bins.

Bootstrap over objects: resampling n objects with replacement and counting the correct ones draws
Binomial(n, k/n) exactly (each draw is correct with probability k/n, independently), so the B resampled
accuracies are drawn as ``rng.binomial(n, k/n, B) / n``: the same distribution as index resampling, in O(B).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["accuracy", "bootstrap_interval", "mcnemar_exact", "calibration", "condition_groups",
           "accuracy_table", "per_class", "confusion", "DEFAULT_CONDITIONS", "HIST_BINS", "confidence_histogram",
           "agreement", "fusion_diagnostics"]

#: Condition groups reported when every key is present in the records' tags (UW-IS: environment × occlusion,
#: each alone, light, category; OCID: camera). "All" is always reported.
DEFAULT_CONDITIONS: tuple[tuple[str, ...], ...] = (("environment", "occlusion"), ("environment",), ("occlusion",),
                                                     ("light",), ("category",), ("camera",))


def _tm():
    import torch
    from torchmetrics.functional.classification import multiclass_accuracy, multiclass_confusion_matrix

    return torch, multiclass_accuracy, multiclass_confusion_matrix


def accuracy(pred: np.ndarray, target: np.ndarray, n_classes: int) -> float:
    """Micro-averaged accuracy (torchmetrics ``multiclass_accuracy(average="micro")``); NaN for no objects."""
    if len(target) == 0:
        return float("nan")
    torch, mca, _ = _tm()
    return float(mca(torch.from_numpy(np.asarray(pred, np.int64)), torch.from_numpy(np.asarray(target, np.int64)),
                     num_classes=n_classes, average="micro", validate_args=False))


def bootstrap_interval(correct: int, n: int, seed: Sequence[int] | int, resamples: int = 1000,
                       level: float = 0.95) -> list[float] | None:
    """Percentile bootstrap interval of an accuracy k/n over objects (module docstring); None for n = 0."""
    if n == 0:
        return None
    rng = np.random.default_rng(seed)
    acc = rng.binomial(int(n), correct / n, size=int(resamples)) / n
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(acc, [a, 1.0 - a])
    return [float(lo), float(hi)]


def mcnemar_exact(correct_a: np.ndarray, correct_b: np.ndarray) -> dict[str, Any]:
    """Exact (binomial) McNemar test on paired correctness: b = a right & b wrong, c = a wrong & b right;
    two-sided p = min(1, 2 · P[X ≤ min(b, c)]) with X ~ Binomial(b + c, 1/2); p = 1 when b + c = 0."""
    from scipy.stats import binom

    ca, cb = np.asarray(correct_a, bool), np.asarray(correct_b, bool)
    b, c = int(np.count_nonzero(ca & ~cb)), int(np.count_nonzero(~ca & cb))
    p = 1.0 if b + c == 0 else float(min(1.0, 2.0 * binom.cdf(min(b, c), b + c, 0.5)))
    return {"n": int(len(ca)), "a_only_correct": b, "b_only_correct": c, "p_value": p}


def calibration(prob: np.ndarray, correct: np.ndarray, n_bins: int = 15) -> dict[str, Any]:
    """Top-label expected calibration error with ``n_bins`` equal-width bins (0, 1]: Σ_b n_b/n · |acc_b − conf_b|;
    per bin its count, mean confidence and accuracy (the reliability diagram)."""
    p = np.asarray(prob, np.float64)
    ok = np.asarray(correct, bool)
    n = len(p)
    if n == 0:
        return {"ece": None, "n_bins": n_bins, "bins": []}
    b = np.clip(np.ceil(p * n_bins).astype(np.int64) - 1, 0, n_bins - 1)
    cnt = np.bincount(b, minlength=n_bins)
    conf = np.bincount(b, p, minlength=n_bins)
    acc = np.bincount(b, ok.astype(np.float64), minlength=n_bins)
    nz = cnt > 0
    mconf = np.where(nz, conf / np.where(nz, cnt, 1), np.nan)
    macc = np.where(nz, acc / np.where(nz, cnt, 1), np.nan)
    ece = float(np.sum(np.abs(macc[nz] - mconf[nz]) * cnt[nz]) / n)
    bins = [{"lo": i / n_bins, "hi": (i + 1) / n_bins, "count": int(cnt[i]),
             "confidence": None if not nz[i] else float(mconf[i]), "accuracy": None if not nz[i] else float(macc[i])}
            for i in range(n_bins)]
    return {"ece": ece, "n_bins": n_bins, "bins": bins}


def condition_groups(tags: Sequence[Mapping[str, Any]], conditions: Sequence[Sequence[str]] = DEFAULT_CONDITIONS
                     ) -> dict[str, dict[str, np.ndarray]]:
    """Group name (``"environment,occlusion"``) -> value (``"lounge,high"``) -> row indices, for the groups
    whose keys every record's tags hold; ``{"All": {"All": all rows}}`` first. Values sort as strings."""
    n = len(tags)
    out: dict[str, dict[str, np.ndarray]] = {"All": {"All": np.arange(n)}}
    cols: dict[str, tuple[np.ndarray, np.ndarray] | None] = {}
    missing = object()

    def column(k: str):
        if k not in cols:
            vals = [t.get(k, missing) for t in tags]
            if any(v is missing for v in vals):
                cols[k] = None
            else:
                uniq, inv = np.unique(np.array([str(v) for v in vals], dtype=object).astype(str), return_inverse=True)
                cols[k] = (uniq, inv.astype(np.int64))
        return cols[k]

    for keys in conditions:
        keys = tuple(keys)
        if n == 0:
            continue
        cs = [column(k) for k in keys]
        if any(c is None for c in cs):
            continue
        code = np.zeros(n, dtype=np.int64)
        for uniq, inv in cs:
            code = code * len(uniq) + inv
        order = np.argsort(code, kind="stable")
        sc = code[order]
        starts = np.flatnonzero(np.r_[True, sc[1:] != sc[:-1]])
        ends = np.r_[starts[1:], n]
        group: dict[str, np.ndarray] = {}
        for a, b in zip(starts, ends):
            c, parts = int(sc[a]), []
            for uniq, _ in reversed(cs):
                parts.append(str(uniq[c % len(uniq)]))
                c //= len(uniq)
            group[",".join(reversed(parts))] = order[a:b]
        out[",".join(keys)] = dict(sorted(group.items()))
    return out


def accuracy_table(pred: np.ndarray, target: np.ndarray, n_classes: int,
                   groups: Mapping[str, Mapping[str, np.ndarray]], seed: int, method_index: int,
                   resamples: int = 1000) -> dict[str, dict[str, dict[str, Any]]]:
    """Per group and value: accuracy (torchmetrics), n, correct and the seeded bootstrap interval."""
    correct = np.asarray(pred) == np.asarray(target)
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for gi, (g, vals) in enumerate(groups.items()):
        out[g] = {}
        for vi, (v, rows) in enumerate(vals.items()):
            k, n = int(np.count_nonzero(correct[rows])), int(len(rows))
            out[g][v] = {"accuracy": accuracy(pred[rows], target[rows], n_classes), "n": n, "correct": k,
                         "ci95": bootstrap_interval(k, n, [int(seed), method_index, gi, vi], resamples)}
    return out


def per_class(pred: np.ndarray, target: np.ndarray, class_names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per true class: accuracy (recall; torchmetrics ``average=None``), n and correct (classes with n = 0 get
    accuracy None)."""
    torch, mca, _ = _tm()
    c = len(class_names)
    n = np.bincount(np.asarray(target, np.int64), minlength=c)
    k = np.bincount(np.asarray(target, np.int64)[np.asarray(pred) == np.asarray(target)], minlength=c)
    if len(target):
        acc = mca(torch.from_numpy(np.asarray(pred, np.int64)), torch.from_numpy(np.asarray(target, np.int64)),
                  num_classes=c, average=None).numpy()
    else:
        acc = np.zeros(c)
    return {name: {"accuracy": None if n[i] == 0 else float(acc[i]), "n": int(n[i]), "correct": int(k[i])}
            for i, name in enumerate(class_names)}


def confusion(pred: np.ndarray, target: np.ndarray, n_classes: int) -> np.ndarray:
    """(C, C) int64 confusion matrix, rows = true class, columns = predicted (torchmetrics)."""
    if len(target) == 0:
        return np.zeros((n_classes, n_classes), dtype=np.int64)
    torch, _, mcm = _tm()
    return mcm(torch.from_numpy(np.asarray(pred, np.int64)), torch.from_numpy(np.asarray(target, np.int64)),
               num_classes=n_classes).numpy().astype(np.int64)


#: equal-width bins of the confidence histograms over [0, 1]
HIST_BINS = 20


def confidence_histogram(prob: np.ndarray, correct: np.ndarray, n_bins: int = HIST_BINS) -> dict[str, Any]:
    """Counts of right and wrong decisions per confidence bin ((i/n, (i+1)/n], the first bin includes 0), their
    medians and the share of decisions with confidence >= 0.999 (a saturated model piles up in the last bin)."""
    p = np.asarray(prob, np.float64)
    ok = np.asarray(correct, bool)
    b = np.clip(np.ceil(p * n_bins).astype(np.int64) - 1, 0, n_bins - 1) if len(p) else np.zeros(0, np.int64)
    med = lambda a: None if len(a) == 0 else float(np.median(a))
    return {"edges": [i / n_bins for i in range(n_bins + 1)],
            "right": np.bincount(b[ok], minlength=n_bins).tolist(),
            "wrong": np.bincount(b[~ok], minlength=n_bins).tolist(),
            "median_right": med(p[ok]), "median_wrong": med(p[~ok]), "median": med(p),
            "share_ge_0999": None if len(p) == 0 else float(np.mean(p >= 0.999)), "n": int(len(p))}


def agreement(right_1: np.ndarray, right_2: np.ndarray) -> dict[str, Any]:
    """The agreement table of two families' correctness: both right / only the first / only the second / neither,
    and the oracle (right if either is: the ceiling of any rule that picks one of the two decisions)."""
    a, b = np.asarray(right_1, bool), np.asarray(right_2, bool)
    n = int(len(a))
    either = int(np.count_nonzero(a | b))
    return {"both_right": int(np.count_nonzero(a & b)), "only_m1": int(np.count_nonzero(a & ~b)),
            "only_m2": int(np.count_nonzero(~a & b)), "neither": int(np.count_nonzero(~a & ~b)), "n": n,
            "oracle_correct": either, "oracle_accuracy": None if n == 0 else either / n}


def fusion_diagnostics(y: np.ndarray, family_labels: Mapping[str, np.ndarray], family_probs: Mapping[str, np.ndarray],
                       decided_by: Mapping[str, np.ndarray], groups: Mapping[str, Mapping[str, np.ndarray]]
                       ) -> dict[str, Any]:
    """metrics.json's ``fusion`` block (docs/eval.md): per family the confidence histogram of its right and wrong
    decisions; per method how many objects each family decided (0 = M1, 1 = M2, -1 = both together: mean /
    product fusion); with both families the oracle accuracy and the agreement table, for All and every
    condition group."""
    y = np.asarray(y, np.int64)
    right = {f: np.asarray(family_labels[f]) == y for f in family_labels}
    out: dict[str, Any] = {
        "confidence": {f: confidence_histogram(family_probs[f], right[f]) for f in family_labels},
        "decided_by": {m: {"m1": int(np.count_nonzero(d == 0)), "m2": int(np.count_nonzero(d == 1)),
                           "m1+m2": int(np.count_nonzero(d == -1))} for m, d in decided_by.items()},
    }
    if "m1" in right and "m2" in right:
        out["agreement"] = {g: {v: agreement(right["m1"][rows], right["m2"][rows]) for v, rows in vals.items()}
                            for g, vals in groups.items()}
        out["oracle"] = {g: {v: {"accuracy": cell["oracle_accuracy"], "n": cell["n"],
                                 "correct": cell["oracle_correct"]} for v, cell in vals.items()}
                         for g, vals in out["agreement"].items()}
    return out


def finite_or_none(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x
