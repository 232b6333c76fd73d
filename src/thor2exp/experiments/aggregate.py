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

from ..errors import DiskFullError, Thor2Error
from ..runinfo import atomic_write_bytes
from ..runinfo import atomic_write_text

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
    #: exact McNemar tests per seed (:func:`mcnemar_tests`): (comparison, objects, {seed: (p, a_only, b_only)})
    mcnemar: tuple[tuple[str, str, Mapping[int, tuple[float, int, int]]], ...] = ()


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
    # an ablation's row that equals the plain row of its method seed by seed in every column (THOR and the ViT
    # under a fusion ablation, which changes only THOR2) is not repeated; the footer names the folded rows
    plain = {m: a for (m, a) in cells if a in _METHOD_ABLATIONS}
    folded = [(m, a) for (m, a) in cells if a not in _METHOD_ABLATIONS and m in plain
              and cells[(m, a)] == cells[(m, plain[m])]]
    rows = []
    row_keys = []
    for abl in abl_order:
        for method in sorted({m for (m, a) in cells if a == abl},
                             key=lambda m: (_METHOD_ORDER.index(m) if m in _METHOD_ORDER else 99, m)):
            if (method, abl) in folded:
                continue
            c = cells[(method, abl)]
            rows.append((_row_label(method, abl), tuple(_mean_std(list(c.get(col, {}).values())) for col in order)))
            row_keys.append((method, abl))
            have = set(c.get("All", {}))
            missing = [s for s in all_seeds if s not in have]
            if missing:
                footer.append(f"{_row_label(method, abl)}: seed(s) {missing} missing (mean over {sorted(have)} only)")
    if folded:
        footer.append("rows equal seed by seed to the plain row of their method, not repeated: "
                      + ", ".join(_row_label(m, a) for m, a in sorted(folded, key=lambda ma: (ma[1], ma[0]))))
    # the runs' own warnings (e.g. that the ViT row is a tiny ViT, not the paper's ViT-B/16), once each
    footer += [f"note {n}" for n in sorted({str(n) for r in done for n in (r.summary.get("notes") or [])})]
    intervals, notes = pooled_intervals(done, row_keys, order, resamples=POOLED_RESAMPLES, seed=POOLED_SEED)
    footer += notes
    footer += _convergence_notes(done)
    footer = [f"note {n}" for n in sorted({str(n) for r in done for n in (r.summary.get("experiment_notes") or [])})
              ] + footer
    experiment = str(done[0].summary.get("experiment"))
    return Table(experiment, tuple(order), tuple(rows), tuple(all_seeds), tuple(footer), intervals, POOLED_RESAMPLES,
                 mcnemar_tests(done))


def _convergence_notes(runs: Sequence[Run]) -> list[str]:
    """One footer line per trained library (seed): how many of its models converged and which did not."""
    seen: dict[str, tuple[int | None, Mapping[str, Any]]] = {}
    for r in runs:
        tr = (r.summary.get("train") or {})
        conv = tr.get("convergence")
        lib = str((r.summary.get("library") or {}).get("dir"))
        if conv and lib not in seen:
            seen[lib] = (r.seed, conv)
    out = []
    for seed, conv in sorted(seen.values(), key=lambda sc: (sc[0] is None, sc[0] or 0)):
        n, k, u = conv.get("n_models", 0), conv.get("n_not_converged", 0), conv.get("n_unknown", 0)
        names = [b["model"] for b in conv.get("not_converged") or []]
        out.append(f"models of seed {seed}: {n - k - u} of {n} converged, {k} not_converged"
                   + (f" ({', '.join(names)})" if names else "") + (f", {u} without figures" if u else ""))
    return out


#: the McNemar comparisons of :func:`mcnemar_tests` (the paper's: THOR2 against each of the others)
MCNEMAR_PAIRS = (("thor", "thor2"), ("m2_only", "thor2"), ("vit", "thor2"))


def mcnemar_tests(runs: Sequence[Run]) -> tuple[tuple[str, str, Mapping[int, tuple[float, int, int]]], ...]:
    """Exact McNemar tests (:func:`thor2exp.eval.metrics.mcnemar_exact`) of THOR2 against THOR, M2 only and the ViT,
    per seed, on all objects and on the same-shape groups' objects, from the runs of the paper's ablation
    (``thor2``: every method) and their ``06_eval/predictions.csv``. Empty when there are none."""
    import numpy as np

    from ..eval.metrics import mcnemar_exact

    out: dict[tuple[str, str], dict[int, tuple[float, int, int]]] = {}
    for r in sorted((r for r in runs if r.ablation == "thor2" and r.seed is not None), key=lambda r: r.seed):
        pred = _predictions(r.folder)
        if pred is None:
            continue
        header, rows = pred
        groups = (r.summary.get("shape_groups") or {}).get("thor2") or {}
        same = set((groups.get("same_shape_groups") or {}).get("classes") or [])
        subsets = [("all objects", [True] * len(rows))]
        if same:
            subsets.append(("same-shape groups", [row["true_class"] in same for row in rows]))
        for a, b in MCNEMAR_PAIRS:
            if f"{a}_label" not in header or f"{b}_label" not in header:
                continue
            ca = np.array([row[f"{a}_label"] == row["true_class"] for row in rows], dtype=bool)
            cb = np.array([row[f"{b}_label"] == row["true_class"] for row in rows], dtype=bool)
            for name, mask in subsets:
                m = np.asarray(mask, dtype=bool)
                res = mcnemar_exact(ca[m], cb[m])
                out.setdefault((f"{METHOD_NAMES[a]} vs {METHOD_NAMES[b]}", name), {})[int(r.seed)] = (
                    float(res["p_value"]), int(res["a_only_correct"]), int(res["b_only_correct"]))
    return tuple((pair, subset, cells) for (pair, subset), cells in out.items())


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


def _interval(c: tuple[float, float] | None) -> str:
    return "–" if c is None else f"[{100 * c[0]:.1f}, {100 * c[1]:.1f}]"


# ---- views: the paper's layout first, every other figure in narrow tables -----------------------------------------

#: the paper's row orders (Table II: environment, then occlusion none / low / high; Table I: lower / upper camera)
_ENV_ORDER = ("warehouse", "lounge")
_OCC_ORDER = ("none", "low", "high", "1", "2", "3")
_CAMERA_NAMES = {"bottom": "Lower camera", "lower": "Lower camera", "top": "Upper camera", "upper": "Upper camera"}
#: the line width the printed tables keep to (columns are split over several tables beyond it)
LINE_WIDTH = 100


@dataclass(frozen=True)
class View:
    """One printed table: a corner label, column labels, rows of formatted cells, an optional group per row
    (Table II's environment, for LaTeX's multirow) and a caption."""

    title: str
    corner: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, tuple[str, ...]], ...]
    caption: str = ""
    groups: tuple[str | None, ...] = ()


def _paper_kind(t: Table) -> str | None:
    if any(c.startswith("environment,occlusion=") for c in t.columns):
        return "table2"
    if any(c.startswith("camera=") for c in t.columns):
        return "table1"
    return None


def _paper_methods(t: Table) -> list[int]:
    """Indices of the rows the paper's tables show: every method row but M2 only (it goes to the detail table)."""
    return [i for i, (label, _) in enumerate(t.rows) if not label.startswith(METHOD_NAMES["m2_only"])]


def _order_key(order: Sequence[str], v: str) -> tuple[int, str]:
    return (order.index(v) if v in order else len(order), v)


def paper_columns(t: Table) -> list[tuple[str, str]]:
    """(condition column, paper row label) of the paper's layout, in the paper's order: Table II's environment ×
    occlusion rows then All; Table I's lower / upper camera. Empty when the sweep has neither."""
    kind = _paper_kind(t)
    if kind == "table2":
        cells = [c.split("=", 1)[1].split(",") for c in t.columns if c.startswith("environment,occlusion=")]
        cells.sort(key=lambda eo: (_order_key(_ENV_ORDER, eo[0]), _order_key(_OCC_ORDER, eo[1])))
        out = [(f"environment,occlusion={e},{o}", f"{e.title()} {o.title()}") for e, o in cells]
        return out + ([("All", "All")] if "All" in t.columns else [])
    if kind == "table1":
        cams = sorted((c.split("=", 1)[1] for c in t.columns if c.startswith("camera=")),
                      key=lambda v: _order_key(("bottom", "lower", "top", "upper"), v))
        return [(f"camera={v}", _CAMERA_NAMES.get(v, f"{v} camera")) for v in cams]
    return []


def paper_view(t: Table) -> View | None:
    """The paper's table for the sweep's dataset: Table II (rows environment × occlusion, then All; columns the
    methods) for UW-IS-style scenes, Table I (rows the methods; columns lower / upper camera) for OCID; None when
    the conditions are neither."""
    kind, cols = _paper_kind(t), paper_columns(t)
    if kind is None or not cols:
        return None
    idx = {c: i for i, c in enumerate(t.columns)}
    methods = _paper_methods(t)
    seeds = f"mean ± std over seeds {list(t.seeds)}" if len(t.seeds) > 1 else f"seed {list(t.seeds)}"
    if kind == "table2":
        rows = tuple((label, tuple(_cell(*t.rows[m][1][idx[c]]) for m in methods)) for c, label in cols)
        groups = tuple(label.split(" ")[0] if c != "All" else None for c, label in cols)
        return View(f"Table II layout: accuracy (%) per environment and occlusion, {seeds}", "Env. / occlusion",
                    tuple(t.rows[m][0] for m in methods), rows,
                    f"Accuracy (%), {seeds} (experiment {t.experiment}); M2 only and every other condition: the "
                    f"detail table below.", groups)
    rows = tuple((t.rows[m][0], tuple(_cell(*t.rows[m][1][idx[c]]) for c, _ in cols)) for m in methods)
    return View(f"Table I layout: accuracy (%) per camera, {seeds}", "Method", tuple(label for _, label in cols),
                rows, f"Accuracy (%), {seeds} (experiment {t.experiment}); M2 only and every other condition: the "
                      f"detail table below.")


def _condition_label(col: str) -> str:
    if col == "same-shape groups":
        return "same-shape groups (pooled)"
    if col.startswith("shape:"):
        return f"  shape group {col[6:]}"
    if "=" in col:
        keys, values = col.split("=", 1)
        return f"{keys.replace(',', ' × ')}: {values.replace(',', ' / ')}"
    return col


def _detail_columns(t: Table) -> list[str]:
    shown = {c for c, _ in paper_columns(t)} - {"All"}
    return [c for c in t.columns if c not in shown]


def detail_view(t: Table) -> View:
    """Every method (M2 only included) on All, the same-shape groups and every condition the paper's table does
    not show, transposed (rows = conditions, columns = methods) so that it stays narrow."""
    idx = {c: i for i, c in enumerate(t.columns)}
    cols = _detail_columns(t)
    rows = tuple((_condition_label(c), tuple(_cell(*cells[idx[c]]) for _, cells in t.rows)) for c in cols)
    return View("Every method on every other condition: accuracy (%), mean ± std over seeds", "Condition",
                tuple(label for label, _ in t.rows), rows)


def interval_view(t: Table) -> View | None:
    """The pooled 95 % bootstrap intervals (:func:`pooled_intervals`) of every method on All, the paper's rows and
    the same-shape groups, transposed like :func:`detail_view`. None when no row has one."""
    if not any(c is not None for row in t.intervals for c in row):
        return None
    idx = {c: i for i, c in enumerate(t.columns)}
    paper = {c: label for c, label in paper_columns(t) if c != "All"}
    cols = [c for c in ("All", "same-shape groups") if c in idx] + list(paper)
    rows = tuple((paper.get(c) or _condition_label(c), tuple(_interval(ivs[idx[c]]) for ivs in t.intervals))
                 for c in cols)
    return View(f"95 % bootstrap interval (%) pooled over seeds {list(t.seeds)}", "Condition",
                tuple(label for label, _ in t.rows), rows,
                f"{t.resamples} resamples of the objects, each counted with its correctness averaged over the seeds; "
                f"every interval of every condition is in table.csv.")


def _chunks(view: View, width: int) -> list[tuple[int, int]]:
    """Column ranges [a, b) of ``view`` such that each printed table fits in ``width`` characters."""
    lw = max([len(view.corner)] + [len(r[0]) for r in view.rows])
    ws = [max([len(c)] + [len(r[1][i]) for r in view.rows]) for i, c in enumerate(view.columns)]
    out, a, used = [], 0, lw + 4
    for i, w in enumerate(ws):
        if i > a and used + w + 3 > width:
            out.append((a, i))
            a, used = i, lw + 4
        used += w + 3
    out.append((a, len(ws)))
    return out


def render_view(view: View, width: int = LINE_WIDTH) -> str:
    """``view`` as aligned markdown, its columns split over several tables when one would exceed ``width``."""
    lw = max([len(view.corner)] + [len(r[0]) for r in view.rows])
    ws = [max([len(c)] + [len(r[1][i]) for r in view.rows]) for i, c in enumerate(view.columns)]
    lines = [f"**{view.title}**", ""]
    for a, b in _chunks(view, width):
        lines.append("| " + view.corner.ljust(lw) + " | " + " | ".join(view.columns[i].rjust(ws[i])
                                                                       for i in range(a, b)) + " |")
        lines.append("|" + "-" * (lw + 2) + "|" + "|".join("-" * (ws[i] + 1) + ":" for i in range(a, b)) + "|")
        for label, cells in view.rows:
            lines.append("| " + label.ljust(lw) + " | " + " | ".join(cells[i].rjust(ws[i]) for i in range(a, b))
                         + " |")
        lines.append("")
    if view.caption:
        import textwrap

        lines += textwrap.wrap(view.caption, width) + [""]
    return "\n".join(lines)


def mcnemar_view(t: Table) -> View | None:
    """The exact McNemar tests of :func:`mcnemar_tests`: rows = comparison × objects, columns = seeds, cells
    ``p (a only / b only)`` with the counts of objects only the first / only the second method got right."""
    if not t.mcnemar:
        return None
    seeds = sorted({s for _, _, cells in t.mcnemar for s in cells})
    rows = tuple((f"{pair}, {subset}", tuple(
        (lambda c: "–" if c is None else f"p={c[0]:.2g} ({c[1]}/{c[2]})")(cells.get(s)) for s in seeds))
        for pair, subset, cells in t.mcnemar)
    return View("Exact McNemar tests per seed: p (objects only the first / only the second got right)",
                "Comparison", tuple(f"seed {s}" for s in seeds), rows)


def views(t: Table) -> list[View]:
    """The printed tables in order: the paper's layout (when the dataset has one), the detail table, the pooled
    intervals, the McNemar tests."""
    return [v for v in (paper_view(t), detail_view(t), interval_view(t), mcnemar_view(t)) if v is not None]


def to_markdown(t: Table, width: int = LINE_WIDTH) -> str:
    """Every view (:func:`views`) as aligned markdown within ``width`` characters, then the footer."""
    import textwrap

    parts = [render_view(v, width) for v in views(t)]
    if not paper_view(t):
        parts.insert(0, textwrap.fill(f"(no paper layout: the conditions have neither environment × occlusion nor "
                                      f"camera; experiment {t.experiment}, seeds {list(t.seeds)})", width) + "\n")

    return "\n".join(parts) + "".join(textwrap.fill(f, width, initial_indent="- ", subsequent_indent="  ",
                                                    break_on_hyphens=False, break_long_words=True) + "\n"
                                      for f in t.footer)


def to_csv(t: Table) -> str:
    """Long form: one line per (method, condition) with mean, std, seeds and the pooled interval."""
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


def _tex_cell(s: str) -> str:
    return _tex(s).replace("±", r"$\pm$").replace("–", "--").replace("×", r"$\times$")


def _view_latex(v: View) -> list[str]:
    lines = [f"% {_tex(v.title)}"]
    if v.groups:  # Table II: the environment as a multirow group, the occlusion level in the second column
        lines += [r"\begin{tabular}{@{}ll|" + "c" * len(v.columns) + "@{}}", r"\toprule",
                  r"Env. & Occlusion & " + " & ".join(_tex_cell(c) for c in v.columns) + r" \\", r"\midrule"]
        prev = None
        for (label, cells), g in zip(v.rows, v.groups):
            if g is None:
                lines += [r"\midrule", r"\multicolumn{2}{c|}{" + _tex(label) + "} & "
                          + " & ".join(_tex_cell(c) for c in cells) + r" \\"]
                continue
            n = sum(1 for x in v.groups if x == g)
            if prev is not None and g != prev:
                lines.append(r"\midrule")
            head = (r"\multirow{" + str(n) + "}{*}{" + _tex(g) + "}") if g != prev else ""
            lines.append(f"{head} & {_tex(label[len(g) + 1:])} & " + " & ".join(_tex_cell(c) for c in cells)
                         + r" \\")
            prev = g
    else:
        lines += [r"\begin{tabular}{@{}l|" + "c" * len(v.columns) + "@{}}", r"\toprule",
                  _tex_cell(v.corner) + " & " + " & ".join(_tex_cell(c) for c in v.columns) + r" \\", r"\midrule"]
        lines += [_tex_cell(label.strip()) + " & " + " & ".join(_tex_cell(c) for c in cells) + r" \\"
                  for label, cells in v.rows]
    return lines + [r"\bottomrule", r"\end{tabular}"]


def to_latex(t: Table) -> str:
    """booktabs tables of every view (Table II with the environment as a multirow group; needs ``multirow``)."""
    out: list[str] = []
    for v in views(t):
        out += _view_latex(v) + [""]
    return "\n".join(out)


def plot_bars(t: Table, path: Path) -> Path:
    """The paper's rows only (Table II's environment × occlusion + All, or Table I's cameras; All alone when the
    dataset has neither), grouped by method, with ± std error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cols = paper_columns(t) or [("All", "All")]
    idx = {c: i for i, c in enumerate(t.columns)}
    methods = _paper_methods(t) or list(range(len(t.rows)))
    x = np.arange(len(methods))
    width = 0.8 / max(1, len(cols))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(methods) * max(1, len(cols)) / 3), 4.0), dpi=100)
    cmap = plt.get_cmap("tab10")
    for j, (c, label) in enumerate(cols):
        cells = [t.rows[m][1][idx[c]] if c in idx else (None, None, 0) for m in methods]
        means = [np.nan if m is None else 100 * m for m, _, _ in cells]
        errs = [0.0 if s is None else 100 * s for _, s, _ in cells]
        ax.bar(x + (j - (len(cols) - 1) / 2) * width, means, width, yerr=errs, capsize=2, label=label,
               color="0.35" if c == "All" else cmap(j % 10))
    ax.set_xticks(x)
    ax.set_xticklabels([t.rows[m][0] for m in methods], fontsize=9)
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 100)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(f"{t.experiment}: mean ± std over seeds {list(t.seeds)}", fontsize=10)
    ax.legend(fontsize=7, ncol=min(4, len(cols)))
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
