"""A library's convergence at a glance: the per-model convergence table and the learning-curve figure.

Both read only the model folders' ``model.json`` (``convergence`` and ``history``, written by ``thor2-train``), so
they describe every model of a library, whether this run trained it or reused it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

from ..runinfo import save_png

__all__ = ["convergence_table", "plot_learning_curves", "format_not_converged"]

FAMILY_ORDER = ("m1", "m2")
VIEW_SET_ORDER = ("front", "side", "top")


def convergence_table(infos: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``{"models": [...], "not_converged": [...], "n_models", "n_not_converged", "n_unknown"}`` from model.json
    documents: one row per model (family, view set, L, steps, the accuracies, the BN ratio, the verdict);
    ``not_converged`` lists ``family/view_set/L<l>`` with its reasons. A model trained before the figures were
    recorded counts as unknown (not as converged)."""
    rows, bad, unknown = [], [], 0
    for info in sorted(infos, key=lambda i: (str(i.get("family")), str(i.get("view_set")), int(i.get("layers", 0)))):
        name = f"{info.get('family')}/{info.get('view_set')}/L{info.get('layers')}"
        conv = info.get("convergence")
        if not conv:
            unknown += 1
            rows.append({"model": name, "convergence": None})
            continue
        rows.append({"model": name, "steps": info.get("steps"), "accuracy": conv["accuracy"],
                     "bn_ratio": conv["bn_ratio"], "not_converged": conv["not_converged"]})
        if conv["not_converged"]:
            bad.append({"model": name, "reasons": list(conv["reasons"])})
    return {"models": rows, "not_converged": bad, "n_models": len(rows), "n_not_converged": len(bad),
            "n_unknown": unknown}


def format_not_converged(table: Mapping[str, Any]) -> list[str]:
    """The printed lines: the count, then one line per model that has not converged."""
    n, k, u = table["n_models"], table["n_not_converged"], table["n_unknown"]
    head = (f"convergence  {n - k - u} of {n} models converged, {k} not_converged"
            + (f", {u} without figures (trained before they were recorded)" if u else "")
            + " (criteria: eval-mode val accuracy within 10 points of the recalibrated-BN one, first BN running / "
              "actual variance in [0.8, 1.25])")
    return [head] + [f"  not_converged {b['model']}: {'; '.join(b['reasons'])}" for b in table["not_converged"]]


def plot_learning_curves(infos: Sequence[Mapping[str, Any]], path: str | Path, title: str | None = None) -> Path | None:
    """Eval-mode validation accuracy per epoch of every model, small multiples family (rows) × view set (columns),
    one line per L. Returns the path, or None when no model has a history."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    by_panel: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for info in infos:
        if (info.get("history") or {}).get("val_acc"):
            by_panel.setdefault((str(info["family"]), str(info["view_set"])), []).append(info)
    if not by_panel:
        return None
    fams = [f for f in FAMILY_ORDER if any(k[0] == f for k in by_panel)] + sorted(
        {k[0] for k in by_panel} - set(FAMILY_ORDER))
    sets = [v for v in VIEW_SET_ORDER if any(k[1] == v for k in by_panel)] + sorted(
        {k[1] for k in by_panel} - set(VIEW_SET_ORDER))
    fig, axes = plt.subplots(len(fams), len(sets), figsize=(3.6 * len(sets), 2.7 * len(fams)), sharex=True,
                             sharey=True, squeeze=False)
    cmap = plt.get_cmap("viridis")
    for r, fam in enumerate(fams):
        for col, vs in enumerate(sets):
            ax = axes[r][col]
            models = sorted(by_panel.get((fam, vs), []), key=lambda i: int(i["layers"]))
            top = max((int(i["layers"]) for i in models), default=1)
            for info in models:
                acc = [100.0 * a for a in info["history"]["val_acc"] if a is not None]
                conv = info.get("convergence") or {}
                style = "--" if conv.get("not_converged") else "-"
                ax.plot(range(1, len(acc) + 1), acc, style, lw=1.2,
                        color=cmap(0.9 * (int(info["layers"]) - 1) / max(top - 1, 1)),
                        label=f"L{info['layers']}" + (" (not conv.)" if conv.get("not_converged") else ""))
            ax.set_title(f"{fam} / {vs}", fontsize=9)
            ax.set_ylim(0, 100)
            ax.grid(alpha=0.3)
            if r == len(fams) - 1:
                ax.set_xlabel("epoch")
            if col == 0:
                ax.set_ylabel("val accuracy, eval mode (%)")
            if models:
                ax.legend(fontsize=6, loc="lower right", ncol=2)
    fig.suptitle(title or "learning curves: eval-mode validation accuracy per epoch (dashed: not converged)",
                 fontsize=10)
    fig.tight_layout()
    return save_png(fig, path)
