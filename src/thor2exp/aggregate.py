"""``thor2-aggregate SWEEP_DIR``: a ``thor2-run`` sweep -> the paper-style tables (docs/experiments.md).

A job folder is any folder under SWEEP_DIR holding ``.hydra/config.yaml`` (Hydra writes it before the job runs) or
``run_summary.json`` (written when the job finished). Rows = method (THOR, M2 only, THOR2) × ablation, columns =
the conditions of the evaluation (All, environment × occlusion, ...) and, for the procedural objects, the
same-shape / different-colour groups; a cell is mean ± std (sample std, ddof = 1) over the seeds. A second table
gives the 95 % bootstrap interval pooled over seeds (:func:`pooled_intervals`: the objects, the same in every seed,
are resampled; each resampled object counts with its correctness averaged over the seeds).

Comparability: every finished run must have the same experiment, evaluation dataset and class list, and the runs of
one row the same descriptor / colour-network keys; otherwise :class:`IncomparableRuns` names the field and both
values. A job folder without ``run_summary.json`` (failed or still running) and a seed that one row has and another
lacks are listed in the footer, never averaged in.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

from .errors import DiskFullError, Thor2Error
from .runinfo import atomic_write_bytes
from .runinfo import atomic_write_text

__all__ = ["IncomparableRuns", "Table", "collect", "build_table", "pooled_intervals", "write_table", "main"]

METHOD_NAMES = {"thor": "THOR", "m2_only": "M2 only", "thor2": "THOR2", "vit": "ViT"}
_METHOD_ORDER = ("thor", "m2_only", "thor2", "vit")
#: ablations that only select methods: their rows are the plain method rows
_METHOD_ABLATIONS = ("thor", "m2_only", "thor2")


class IncomparableRuns(Thor2Error):
    """The runs of a sweep differ in something that makes averaging them meaningless."""


@dataclass(frozen=True)
class Run:
    folder: Path
    seed: int | None
    ablation: str
    summary: Mapping[str, Any] | None  # None: the job did not finish


@dataclass(frozen=True)
class Table:
    experiment: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, tuple[tuple[float | None, float | None, int], ...]], ...]  # label, (mean, std, n)
    seeds: tuple[int, ...]
    footer: tuple[str, ...]
    #: per row, per column: the pooled 95 % bootstrap interval (lo, hi) or None (:func:`pooled_intervals`)
    intervals: tuple[tuple[tuple[float, float] | None, ...], ...] = ()
    resamples: int = 0


def collect(sweep_dir: str | Path) -> list[Run]:
    root = Path(sweep_dir)
    if not root.is_dir():
        raise Thor2Error(f"{root}: not a folder; pass a thor2-run multirun folder (e.g. outputs/run_multirun/<stamp>)")
    folders = sorted({p.parent for p in root.rglob("run_summary.json")}
                     | {p.parent.parent for p in root.rglob(".hydra/config.yaml")}, key=str)
    runs = []
    for f in folders:
        summ_p = f / "run_summary.json"
        summary = json.loads(summ_p.read_text()) if summ_p.is_file() else None
        if summary is not None:
            seed, ablation = summary.get("seed"), str(summary.get("ablation", "thor2"))
        else:
            cfg_p = f / ".hydra" / "config.yaml"
            cfg = yaml.safe_load(cfg_p.read_text()) if cfg_p.is_file() else {}
            if not isinstance(cfg, dict) or "seed" not in cfg:
                continue  # not a thor2-run job folder
            seed, ablation = cfg.get("seed"), str(cfg.get("ablation", "thor2"))
        runs.append(Run(f, None if seed is None else int(seed), ablation, summary))
    if not runs:
        raise Thor2Error(f"{root}: no thor2-run job folders (run_summary.json or .hydra/config.yaml) under it")
    return runs


def _check_same(runs: Sequence[Run], field: str, get, scope: str) -> None:
    first = runs[0]
    v0 = get(first.summary)
    for r in runs[1:]:
        v = get(r.summary)
        if v != v0:
            raise IncomparableRuns(f"{scope}: {first.folder} and {r.folder} differ in {field}: {v0!r} vs {v!r}; "
                                   f"aggregate only runs of one experiment on one dataset")


def _row_label(method: str, ablation: str) -> str:
    name = METHOD_NAMES.get(method, method)
    return name if ablation in _METHOD_ABLATIONS else f"{name} [{ablation}]"


def _mean_std(values: Sequence[float]) -> tuple[float | None, float | None, int]:
    n = len(values)
    if n == 0:
        return None, None, 0
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return mean, std, n


def build_table(runs: Sequence[Run]) -> Table:
    done = [r for r in runs if r.summary is not None]
    footer: list[str] = [f"failed / unfinished: seed {r.seed} ablation {r.ablation} ({r.folder}: no run_summary.json)"
                         for r in runs if r.summary is None]
    if not done:
        raise Thor2Error("no finished run in the sweep (no run_summary.json); nothing to aggregate")
    _check_same(done, "experiment", lambda s: s.get("experiment"), "sweep")
    _check_same(done, "dataset", lambda s: s.get("dataset"), "sweep")
    _check_same(done, "class list", lambda s: s.get("class_names"), "sweep")
    by_abl: dict[str, list[Run]] = {}
    for r in done:
        by_abl.setdefault(r.ablation, []).append(r)
    for abl, rs in by_abl.items():
        _check_same(rs, "descriptor / colour-network keys", lambda s: s.get("keys"), f"ablation {abl}")
        seen: dict[int | None, Path] = {}
        for r in rs:
            if r.seed in seen:
                raise IncomparableRuns(f"ablation {abl}: seed {r.seed} appears twice ({seen[r.seed]} and {r.folder});"
                                       f" aggregate one sweep at a time")
            seen[r.seed] = r.folder
    columns: list[str] = []
    cells: dict[tuple[str, str], dict[str, dict[int, float]]] = {}
    for r in done:
        acc = dict(r.summary["accuracy"])
        groups = r.summary.get("shape_groups") or {}
        for method, row in acc.items():
            vals = dict(row)
            for g, cell in (groups.get(method) or {}).items():
                vals["same-shape groups" if g == "same_shape_groups" else g] = cell.get("accuracy")
            key = (method, r.ablation)
            for col, v in vals.items():
                if col not in columns:
                    columns.append(col)
                if v is not None:
                    cells.setdefault(key, {}).setdefault(col, {})[int(r.seed)] = float(v)
    # All first, the same-shape summary column next, then the conditions in their order of appearance
    order = [c for c in ("All", "same-shape groups") if c in columns] + \
            [c for c in columns if c not in ("All", "same-shape groups") and not c.startswith("shape:")] + \
            [c for c in columns if c.startswith("shape:")]
    all_seeds = sorted({int(r.seed) for r in done})
    abl_order = sorted(by_abl, key=lambda a: (a not in _METHOD_ABLATIONS, a))
    rows = []
    for abl in abl_order:
        for method in sorted({m for (m, a) in cells if a == abl},
                             key=lambda m: (_METHOD_ORDER.index(m) if m in _METHOD_ORDER else 99, m)):
            c = cells[(method, abl)]
            rows.append((_row_label(method, abl), tuple(_mean_std(list(c.get(col, {}).values())) for col in order)))
            have = set(c.get("All", {}))
            missing = [s for s in all_seeds if s not in have]
            if missing:
                footer.append(f"{_row_label(method, abl)}: seed(s) {missing} missing (mean over {sorted(have)} only)")
    # the runs' own warnings (e.g. that the ViT row is a tiny ViT, not the paper's ViT-B/16), once each
    footer += [f"note {n}" for n in sorted({str(n) for r in done for n in (r.summary.get("notes") or [])})]
    row_keys = [(method, abl) for abl in abl_order
                for method in sorted({m for (m, a) in cells if a == abl},
                                     key=lambda m: (_METHOD_ORDER.index(m) if m in _METHOD_ORDER else 99, m))]
    intervals, notes = pooled_intervals(done, row_keys, order, resamples=POOLED_RESAMPLES, seed=POOLED_SEED)
    footer += notes
    experiment = str(done[0].summary.get("experiment"))
    return Table(experiment, tuple(order), tuple(rows), tuple(all_seeds), tuple(footer), intervals, POOLED_RESAMPLES)


#: resamples and seed of the pooled bootstrap (fixed: the same sweep gives the same table)
POOLED_RESAMPLES = 1000
POOLED_SEED = 0


def _predictions(folder: Path) -> tuple[list[str], list[dict[str, str]]] | None:
    """Header and evaluated rows of a run folder's ``06_eval/predictions.csv`` (None when it has none)."""
    path = folder / "06_eval" / "predictions.csv"
    if not path.is_file():
        return None
    with path.open(newline="") as f:
        rd = csv.DictReader(f)
        rows = [r for r in rd if r.get("status") == "evaluated"]
        return list(rd.fieldnames or []), rows


def _column_mask(col: str, rows: Sequence[Mapping[str, str]], header: Sequence[str],
                 shape_classes: Mapping[str, Sequence[str]]):
    """Which objects a table column covers (a bool array), or None when predictions.csv cannot tell."""
    import numpy as np

    if col == "All":
        return np.ones(len(rows), dtype=bool)
    if col == "same-shape groups" or col.startswith("shape:"):
        key = "same_shape_groups" if col == "same-shape groups" else col
        if key not in shape_classes:
            return None
        members = set(shape_classes[key])
        return np.array([r["true_class"] in members for r in rows], dtype=bool)
    if "=" not in col:
        return None
    keys, values = col.split("=", 1)
    keys, values = keys.split(","), values.split(",")
    if len(keys) != len(values) or any(k not in header for k in keys):
        return None
    return np.array([all(r[k] == v for k, v in zip(keys, values)) for r in rows], dtype=bool)


def pooled_intervals(runs: Sequence[Run], row_keys: Sequence[tuple[str, str]], columns: Sequence[str], *,
                     resamples: int = POOLED_RESAMPLES, seed: int = POOLED_SEED, level: float = 0.95
                     ) -> tuple[tuple[tuple[tuple[float, float] | None, ...], ...], list[str]]:
    """The percentile bootstrap interval of every (row, column) accuracy, pooled over the seeds of the row.

    For row (method, ablation) the runs of that ablation give a correctness matrix C (seeds × objects) from their
    ``06_eval/predictions.csv`` (objects matched by frame and instance; every seed must have evaluated the same
    objects). Each resample draws the column's objects with replacement (``numpy.random.default_rng([seed, row,
    column])``) and takes the mean of C over the seeds and the drawn objects; the interval is the (1 ± level) / 2
    quantiles of ``resamples`` such means. Its centre is the table's mean over seeds. Returns the intervals
    (None where a run lacks predictions.csv, the objects differ or predictions.csv cannot tell a column's
    objects) and footer notes naming why a row has none."""
    import numpy as np

    preds = {r.folder: _predictions(r.folder) for r in runs}
    out, notes = [], []
    a = (1.0 - level) / 2.0
    for ri, (method, abl) in enumerate(row_keys):
        label = _row_label(method, abl)
        rs = [r for r in runs if r.ablation == abl and method in (r.summary or {}).get("accuracy", {})]
        missing = [str(r.folder) for r in rs if preds[r.folder] is None or f"{method}_label" not in preds[r.folder][0]]
        none = tuple(None for _ in columns)
        if not rs or missing:
            where = f"{missing[0]}" + (f" and {len(missing) - 1} more" if len(missing) > 1 else "") if missing else "-"
            notes.append(f"{label}: no pooled bootstrap interval (no 06_eval/predictions.csv with {method}_label in "
                         f"{where})")
            out.append(none)
            continue
        header, rows0 = preds[rs[0].folder]
        ident = lambda rows: [(r["frame_id"], r["instance_id"], r["true_class"]) for r in rows]
        order0 = sorted(range(len(rows0)), key=lambda i: ident(rows0)[i])
        ref = [ident(rows0)[i] for i in order0]
        mat = []
        for r in rs:
            rows = preds[r.folder][1]
            o = sorted(range(len(rows)), key=lambda i: ident(rows)[i])
            if [ident(rows)[i] for i in o] != ref:
                mat = None
                break
            mat.append([rows[i][f"{method}_label"] == rows[i]["true_class"] for i in o])
        if mat is None:
            notes.append(f"{label}: no pooled bootstrap interval (the seeds evaluated different objects)")
            out.append(none)
            continue
        per_object = np.asarray(mat, dtype=np.float64).mean(axis=0)
        rows_sorted = [rows0[i] for i in order0]
        shape_classes = {g: cell["classes"] for g, cell in
                         ((rs[0].summary.get("shape_groups") or {}).get(method) or {}).items() if "classes" in cell}
        cells = []
        for ci, col in enumerate(columns):
            mask = _column_mask(col, rows_sorted, header, shape_classes)
            p = per_object[mask] if mask is not None else np.empty(0)
            if len(p) == 0:
                cells.append(None)
                continue
            rng = np.random.default_rng([int(seed), ri, ci])
            means = p[rng.integers(0, len(p), size=(int(resamples), len(p)))].mean(axis=1)
            lo, hi = np.quantile(means, [a, 1.0 - a])
            cells.append((float(lo), float(hi)))
        out.append(tuple(cells))
    return tuple(out), notes


def _cell(mean, std, n) -> str:
    if mean is None:
        return "–"
    return f"{100 * mean:.1f}" if std is None else f"{100 * mean:.1f} ± {100 * std:.1f}"


def to_markdown(t: Table) -> str:
    lines = ["| method | " + " | ".join(t.columns) + " |", "|---|" + "---|" * len(t.columns)]
    for label, cells in t.rows:
        lines.append(f"| {label} | " + " | ".join(_cell(*c) for c in cells) + " |")
    lines.append("")
    lines.append(f"Accuracy (%), mean ± std over seeds {list(t.seeds)} (experiment {t.experiment}).")
    if any(c is not None for row in t.intervals for c in row):
        lines += ["", "| method | " + " | ".join(t.columns) + " |", "|---|" + "---|" * len(t.columns)]
        for (label, _), row in zip(t.rows, t.intervals):
            lines.append(f"| {label} | " + " | ".join(_interval(c) for c in row) + " |")
        lines += ["", f"95 % bootstrap interval (%) pooled over seeds {list(t.seeds)}: {t.resamples} resamples of the "
                      f"objects, each counted with its correctness averaged over the seeds."]
    lines += [f"- {f}" for f in t.footer]
    return "\n".join(lines) + "\n"


def _interval(c: tuple[float, float] | None) -> str:
    return "–" if c is None else f"[{100 * c[0]:.1f}, {100 * c[1]:.1f}]"


def to_csv(t: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "condition", "mean", "std", "n_seeds", "pooled_ci95_lo", "pooled_ci95_hi"])
    intervals = t.intervals or tuple(tuple(None for _ in t.columns) for _ in t.rows)
    for (label, cells), ivs in zip(t.rows, intervals):
        for col, (m, s, n), iv in zip(t.columns, cells, ivs):
            w.writerow([label, col, "" if m is None else f"{m:.6f}", "" if s is None else f"{s:.6f}", n,
                        "" if iv is None else f"{iv[0]:.6f}", "" if iv is None else f"{iv[1]:.6f}"])
    return buf.getvalue()


def _tex(s: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("_", r"\_"), ("&", r"\&"), ("%", r"\%"), ("#", r"\#")):
        s = s.replace(a, b)
    return s


def to_latex(t: Table) -> str:
    lines = [r"\begin{tabular}{l" + "c" * len(t.columns) + "}", r"\toprule",
             "Method & " + " & ".join(_tex(c) for c in t.columns) + r" \\", r"\midrule"]
    for label, cells in t.rows:
        lines.append(_tex(label) + " & " + " & ".join(_cell(*c).replace("±", r"$\pm$").replace("–", "--")
                                                      for c in cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    if any(c is not None for row in t.intervals for c in row):
        lines += ["", r"% 95 % bootstrap interval pooled over seeds (objects resampled)",
                  r"\begin{tabular}{l" + "c" * len(t.columns) + "}", r"\toprule",
                  "Method & " + " & ".join(_tex(c) for c in t.columns) + r" \\", r"\midrule"]
        for (label, _), row in zip(t.rows, t.intervals):
            lines.append(_tex(label) + " & " + " & ".join(_interval(c).replace("–", "--") for c in row) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def plot_bars(t: Table, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cols = list(t.columns)
    x = np.arange(len(cols))
    width = 0.8 / max(1, len(t.rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(cols) * max(1, len(t.rows)) / 2), 4.0), dpi=100)
    for i, (label, cells) in enumerate(t.rows):
        means = [np.nan if m is None else 100 * m for m, _, _ in cells]
        errs = [0.0 if s is None else 100 * s for _, s, _ in cells]
        ax.bar(x + (i - (len(t.rows) - 1) / 2) * width, means, width, yerr=errs, capsize=3, label=label)
    ax.set_xticks(x)
    ax.set_xticklabels(cols, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"{t.experiment}: mean ± std over seeds {list(t.seeds)}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_table(t: Table, out_dir: str | Path, plot: bool = True) -> dict[str, str]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out / "table.md", "csv": out / "table.csv", "latex": out / "table.tex"}
    atomic_write_text(paths["markdown"], to_markdown(t))
    atomic_write_text(paths["csv"], to_csv(t))
    atomic_write_text(paths["latex"], to_latex(t))
    res = {k: str(v) for k, v in paths.items()}
    if plot:
        res["png"] = str(plot_bars(t, out / "table.png"))
    return res


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="thor2-aggregate", description="a thor2-run sweep -> mean ± std tables")
    ap.add_argument("sweep_dir", help="the multirun folder (or any folder holding thor2-run job folders)")
    ap.add_argument("--out", default=None, help="where table.{md,csv,tex,png} go (default: SWEEP_DIR)")
    ap.add_argument("--no-plot", action="store_true", help="skip the PNG bar chart")
    a = ap.parse_args(argv)
    try:
        table = build_table(collect(a.sweep_dir))
        paths = write_table(table, a.out or a.sweep_dir, plot=not a.no_plot)
    except Thor2Error as e:
        if isinstance(e, DiskFullError) and e.key is None:
            e = DiskFullError(e.path, "--out")  # where the tables go (SWEEP_DIR by default)
        print(f"thor2-aggregate: {e}", file=sys.stderr)
        return 2
    print(to_markdown(table), end="")
    print("files: " + ", ".join(paths.values()))
    return 0
