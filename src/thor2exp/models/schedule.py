"""Which models train together, and in which order, when ``thor2-train jobs=N`` runs N processes.

A (family, view set) group trains its models l = 1..L_max side by side (:mod:`thor2exp.models.group`); the
groups differ in cost by up to ~4x (M2's inputs are 1.7x M1's, the top set has ~1.8x the rows of the others), so
N processes that each take whole groups idle while the last, largest one finishes (for the demo's six groups on
two processes the longest-first order of whole groups takes 7.5 % longer than a perfect split). :func:`plan_units` splits the
largest groups into sub-groups of models until the longest-first schedule is within ``tolerance`` of a perfect
split of the total. A model trains exactly as it would alone or in any group (same initial weights, dropout
masks, batch order; tested bit for bit), so the plan changes when each model trains, never its weights.

Cost model (per epoch, in multiply-adds): the first Dense layer of model l dominates a step (forward, weight
gradient and Adam all scale with its l·d inputs), so a model costs ``rows · (l + 1) · d`` (the + 1 stands for the
per-model work of the small layers, BatchNorm and dropout, and each sub-group adds one X_Lmax gather per step).
"""

from __future__ import annotations

from typing import Sequence

__all__ = ["unit_cost", "longest_first", "plan_units"]


def unit_cost(rows: int, per_layer_dim: int, layers: Sequence[int]) -> int:
    """Cost of one epoch of the models ``layers`` trained together (module docstring)."""
    return int(rows) * int(per_layer_dim) * (sum(int(v) + 1 for v in layers) + max(int(v) for v in layers) // 4 + 1)


def longest_first(costs: Sequence[int], n_jobs: int) -> tuple[list[int], int]:
    """The order (indices, largest first) and the makespan of greedy longest-first scheduling on ``n_jobs``."""
    order = sorted(range(len(costs)), key=lambda i: (-costs[i], i))
    loads = [0] * max(1, int(n_jobs))
    for i in order:
        k = loads.index(min(loads))
        loads[k] += costs[i]
    return order, max(loads) if costs else 0


def _halves(layers: Sequence[int], rows: int, d: int) -> tuple[list[int], list[int]]:
    """Two non-empty sub-groups of ``layers`` with costs as equal as greedy assignment gives (each sorted)."""
    a: list[int] = []
    b: list[int] = []
    for v in sorted(layers, reverse=True):
        if not a:
            a.append(v)
        elif not b or unit_cost(rows, d, b) < unit_cost(rows, d, a):
            b.append(v)
        else:
            a.append(v)
    return sorted(a), sorted(b)


def plan_units(groups: Sequence[tuple[int, int, Sequence[int]]], n_jobs: int, tolerance: float = 0.03,
               max_splits: int = 16) -> list[tuple[int, list[int]]]:
    """Split groups into sub-groups for ``n_jobs`` processes.

    ``groups``: (rows, per_layer_dim, layers) of each group. Returns ``[(group index, layers), ...]`` in the order
    to submit them (largest first). With ``n_jobs <= 1`` every group stays whole."""
    units: list[tuple[int, list[int]]] = [(g, sorted(int(v) for v in layers)) for g, (_, _, layers) in enumerate(groups)
                                          if layers]

    def costs(us):
        return [unit_cost(groups[g][0], groups[g][1], ls) for g, ls in us]

    if n_jobs > 1:
        for _ in range(max_splits):
            c = costs(units)
            total = sum(c)
            _, makespan = longest_first(c, n_jobs)
            if makespan <= (1.0 + tolerance) * total / n_jobs:
                break
            # the largest unit whose split shortens the schedule; else the largest whose split keeps it (a plateau:
            # two equally large units must both be split before the makespan moves)
            better = keep = None
            for i in sorted((j for j, (_, ls) in enumerate(units) if len(ls) >= 2), key=lambda j: (-c[j], j)):
                g, ls = units[i]
                a, b = _halves(ls, groups[g][0], groups[g][1])
                trial = units[:i] + [(g, a), (g, b)] + units[i + 1:]
                span = longest_first(costs(trial), n_jobs)[1]
                if span < makespan:
                    better = trial
                    break
                if span == makespan and keep is None:
                    keep = trial
            if better is None and keep is None:
                break
            units = better if better is not None else keep
    order, _ = longest_first(costs(units), n_jobs)
    return [units[i] for i in order]
