"""Has a trained model converged? Accuracy in its three BatchNorm modes and the first BatchNorm's statistics.

A THOR MLP (:class:`~thor2exp.models.mlp.ThorMLP`) is used in eval mode: every BatchNorm normalises with its
*running* statistics, which Keras' momentum (0.99; PyTorch 0.01) moves 1 % per step from their initial values
(mean 0, variance 1). A model that has trained too few steps, or whose running statistics lag its weights, is
accurate with batch statistics and poor in eval mode. :func:`convergence_report` measures, on the model's own
training and validation rows:

* ``eval``: accuracy in eval mode (running statistics, as the evaluation uses the model);
* ``batch``: accuracy with every BatchNorm normalising with the statistics of the batch (batches of the training
  batch size drawn in a fixed shuffled order, ``numpy.random.default_rng(0)``, as training draws shuffled batches;
  dropout off so that the figure is deterministic) -- what the training loop saw;
* ``recalibrated``: accuracy in eval mode after :func:`population_bn_statistics` replaced every BatchNorm's
  running mean / variance by the population values over the training rows;

and the first BatchNorm's ``running / actual variance ratio``: the median over its channels of the running variance
divided by the variance of its inputs (the first Dense layer's outputs) over the training rows (1 = converged; the
first layer's inputs carry no dropout, so nothing but the running average separates the two).

:func:`verdict` applies the criteria of issue #20: a model is ``not_converged`` when its eval-mode validation
accuracy trails the recalibrated one by more than :data:`MAX_GAP_POINTS` points, or when the ratio lies outside
:data:`RATIO_RANGE`. Every pass here is ``torch.no_grad`` over rows in dataset order: the same model and rows give
the same figures, bit for bit.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .mlp import ThorMLP

__all__ = ["MAX_GAP_POINTS", "RATIO_RANGE", "batch_norms", "population_bn_statistics", "set_bn_statistics",
           "bn_state", "accuracy", "first_bn_variance_ratio", "convergence_report", "verdict"]

#: eval-mode validation accuracy may trail the recalibrated one by at most this many percentage points.
MAX_GAP_POINTS = 10.0
#: the first BatchNorm's running / actual variance ratio must lie in this closed range.
RATIO_RANGE = (0.8, 1.25)

#: ``rows(positions) -> (x (n, D) float32, y (n,) int64)``: some of a model's rows (positions in 0..count-1).
Rows = Callable[[np.ndarray], "tuple[torch.Tensor, torch.Tensor]"]


def batch_norms(model: ThorMLP) -> list[torch.nn.BatchNorm1d]:
    """The model's BatchNorm layers in forward order (hidden blocks, then the output BN when there is one)."""
    return [*model.norms] + ([model.out_norm] if model.out_norm is not None else [])


def bn_state(model: ThorMLP) -> dict[str, torch.Tensor]:
    """The running statistics of every BatchNorm as ``state_dict`` names -> copies (``norms.0.running_mean``...)."""
    return {k: v.detach().clone() for k, v in model.state_dict().items()
            if k.endswith(("running_mean", "running_var"))}


def set_bn_statistics(model: ThorMLP, stats: Mapping[str, torch.Tensor]) -> None:
    """Copy running means / variances (names as :func:`bn_state`) into ``model``'s BatchNorm buffers."""
    own = dict(model.named_buffers())
    with torch.no_grad():
        for k, v in stats.items():
            if k not in own:
                raise KeyError(f"{k}: not a buffer of this model")
            own[k].copy_(v)


def _chunks(n: int, size: int, order: np.ndarray | None = None):
    idx = np.arange(n) if order is None else order
    for start in range(0, n, size):
        yield idx[start:start + size]


@torch.no_grad()
def population_bn_statistics(model: ThorMLP, rows: Rows, n: int, chunk: int = 1024) -> dict[str, torch.Tensor]:
    """Population mean / variance of every BatchNorm's inputs over ``n`` training rows, as inference sees them.

    Layer by layer: BatchNorm k's inputs are computed with the BatchNorms before it already normalising with
    their population statistics (eval mode, dropout off), so the result is what eval-mode inference on the
    training rows feeds each layer. Sums in float64; the variance is the unbiased one (n − 1), as PyTorch's
    running variance. ``model`` is not changed (returns the statistics; :func:`set_bn_statistics` applies
    them). One pass over the rows: the first Dense layer's outputs (n × 512 floats) are kept in memory.
    """
    if n < 2:
        raise ValueError("population_bn_statistics needs at least 2 rows")
    was_training = model.training
    model.eval()
    try:
        h = torch.cat([model.linears[0](rows(p)[0]) for p in _chunks(n, chunk)])
        out: dict[str, torch.Tensor] = {}
        layers = list(zip(model.linears, model.norms))
        for i, (_, bn) in enumerate(layers):
            mean, var = _moments(h)
            out[f"norms.{i}.running_mean"], out[f"norms.{i}.running_var"] = mean, var
            h = F.relu(F.batch_norm(h, mean, var, bn.weight, bn.bias, False, 0.0, bn.eps))
            h = layers[i + 1][0](h) if i + 1 < len(layers) else model.out(h)
        if model.out_norm is not None:
            out["out_norm.running_mean"], out["out_norm.running_var"] = _moments(h)
        return out
    finally:
        model.train(was_training)


def _moments(h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    d = h.double()
    mean = d.mean(0)
    var = ((d - mean) ** 2).sum(0) / (d.shape[0] - 1)
    return mean.to(h.dtype), var.to(h.dtype)


@torch.no_grad()
def accuracy(model: ThorMLP, rows: Rows, n: int, mode: str = "eval", batch_size: int = 32) -> float | None:
    """Top-1 accuracy over ``n`` rows: ``mode="eval"`` (running statistics) or ``"batch"`` (every BatchNorm
    normalises with the statistics of its batch of ``batch_size`` rows, batches drawn in the fixed shuffled order
    ``default_rng(0).permutation(n)``; a last batch of one row uses the running statistics, as in training;
    dropout off). None for no rows."""
    if n == 0:
        return None
    if mode not in ("eval", "batch"):
        raise ValueError(f"mode={mode!r}: eval or batch")
    was_training = model.training
    saved = {k: v.detach().clone() for k, v in model.named_buffers()}  # num_batches_tracked too
    moms = [bn.momentum for bn in batch_norms(model)]
    model.eval()
    try:
        if mode == "batch":
            for bn in batch_norms(model):
                bn.train()
                bn.momentum = 0.0  # batch statistics, running buffers untouched
        correct = 0
        order = np.random.default_rng(0).permutation(n) if mode == "batch" else None
        for p in _chunks(n, batch_size if mode == "batch" else 1024, order):
            x, y = rows(p)
            correct += int((model(x).argmax(1) == y).sum())
        return correct / n
    finally:
        for bn, m in zip(batch_norms(model), moms):
            bn.momentum = m
        set_bn_statistics(model, saved)  # batch mode moved num_batches_tracked
        model.train(was_training)


@torch.no_grad()
def first_bn_variance_ratio(model: ThorMLP, rows: Rows, n: int, chunk: int = 1024) -> float:
    """Median over the first BatchNorm's channels of running variance / variance of its inputs over the rows."""
    h = torch.cat([model.linears[0](rows(p)[0]) for p in _chunks(n, chunk)])
    _, var = _moments(h)
    ratio = model.norms[0].running_var.double() / var.double().clamp_min(1e-30)
    return float(ratio.median())


def convergence_report(model: ThorMLP, train: tuple[Rows, int], val: tuple[Rows, int],
                       batch_size: int = 32) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The figures of the module docstring for one model, and its recalibrated BatchNorm statistics.

    ``train`` / ``val``: (rows, count) of the model's training and validation rows (X_l, its own input width).
    Returns ``(report, stats)``: ``report`` = {``accuracy``: {train, val} × {eval, batch, recalibrated},
    ``bn_ratio``, ``not_converged``, ``reasons``}; ``stats`` = :func:`population_bn_statistics` of the training rows.
    ``model`` is left as it was (its own running statistics, its mode)."""
    (tr, n_tr), (va, n_va) = train, val
    acc: dict[str, dict[str, float | None]] = {"train": {}, "val": {}}
    for split, (rows, n) in (("train", (tr, n_tr)), ("val", (va, n_va))):
        acc[split]["eval"] = accuracy(model, rows, n, "eval")
        acc[split]["batch"] = accuracy(model, rows, n, "batch", batch_size)
    ratio = first_bn_variance_ratio(model, tr, n_tr)
    stats = population_bn_statistics(model, tr, n_tr)
    saved = bn_state(model)
    set_bn_statistics(model, stats)
    try:
        for split, (rows, n) in (("train", (tr, n_tr)), ("val", (va, n_va))):
            acc[split]["recalibrated"] = accuracy(model, rows, n, "eval")
    finally:
        set_bn_statistics(model, saved)
    reasons = verdict(acc, ratio)
    return {"accuracy": acc, "bn_ratio": ratio, "not_converged": bool(reasons), "reasons": reasons}, stats


def verdict(acc: Mapping[str, Mapping[str, float | None]], ratio: float,
            max_gap_points: float = MAX_GAP_POINTS, ratio_range: Sequence[float] = RATIO_RANGE) -> list[str]:
    """Reasons why a model has not converged (empty: it has), from :func:`convergence_report`'s figures."""
    reasons = []
    ev, rc = acc["val"].get("eval"), acc["val"].get("recalibrated")
    if ev is not None and rc is not None and 100.0 * (rc - ev) > max_gap_points:
        reasons.append(f"eval-mode val accuracy {100 * ev:.1f} % trails the recalibrated-BN {100 * rc:.1f} % by "
                       f"{100 * (rc - ev):.1f} points (> {max_gap_points:g})")
    lo, hi = ratio_range
    if not (np.isfinite(ratio) and lo <= ratio <= hi):
        reasons.append(f"first BatchNorm running / actual variance ratio {ratio:.3g} outside [{lo:g}, {hi:g}]")
    return reasons
