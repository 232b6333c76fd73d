"""``thor2-fusion-study SWEEP_DIR``: every fusion rule on the same trained libraries -> one table (docs/experiments.md,
"The fusion study").

Input: any folder holding evaluation folders (``predictions.csv`` + ``metrics.json``): a ``thor2-run`` sweep over
``ablation=thor2,fusion_product,...`` (each job's ``06_eval/``; ``run_summary.json`` beside it names the seed and the
reused stages) or ``thor2-eval`` run folders (the library path then identifies the replicate). A rule is read from
metrics.json (``settings.fusion`` of a run that evaluated ``thor2``), never from a folder name.

Rows: THOR2 under each rule (the paper's ``final`` first), then THOR (M1 only), M2 only and the **oracle** (an object
counts right when either family's decision is: the ceiling of any rule that picks one of the two), all from the
paper-rule run of each replicate. Columns: All, the same-shape groups (pooled, then each) of the procedural objects
(``run_summary.json``), then every condition value of predictions.csv. A cell is the mean ± sample std over the
replicates (seeds) of the accuracy in %. McNemar (the exact test of :func:`thor2exp.eval.metrics.mcnemar_exact`)
compares each row with the paper's rule on the same objects, per column, pooled over the replicates (the
(seed, object) pairs concatenated) and per replicate on All. Written: ``fusion_study.md`` (printed),
``fusion_study.csv`` (long form: row, column, replicate, accuracy, n, McNemar counts and p) and ``fusion_study.png``.

Refusals (exit 2, naming both folders): runs of different experiments or class lists; two runs of one rule and
replicate; rule runs of a replicate evaluated with different libraries or on different objects; a replicate without
the paper's rule. ``--require-reused`` also refuses when a ``thor2-run`` job trained its library (``05_train`` not in
its ``stages_reused``): the study must only re-decide.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import Thor2Error
from ..runinfo import atomic_write_text, save_png
from ..eval.metrics import mcnemar_exact

__all__ = ["RULE_ORDER", "RULE_NAMES", "StudyError", "EvalRun", "Study", "collect_runs", "build_study", "to_markdown",
           "to_csv", "write_study", "main"]

#: fusion rules in table order (the paper's first)
RULE_ORDER = ("final", "product", "calibrated", "percentile", "mean", "per_set")
RULE_NAMES = {"final": "THOR2 max (paper)", "product": "THOR2 product", "calibrated": "THOR2 calibrated",
              "percentile": "THOR2 percentile", "mean": "THOR2 mean", "per_set": "THOR2 per set"}
EXTRA_ROWS = (("thor", "THOR (M1 only)"), ("m2_only", "M2 only"), ("oracle", "oracle (either right)"))
CONDITION_COLUMNS = ("environment", "light", "occlusion", "category", "camera")


class StudyError(Thor2Error):
    """The folders do not make one study (different experiments, duplicated rules, other libraries, ...)."""


@dataclass(frozen=True)
class EvalRun:
    """One evaluation folder: its rule (None when it did not evaluate thor2), replicate id, predictions."""

    folder: Path
    rule: str | None
    replicate: str
    experiment: str | None
    class_names: tuple[str, ...]
    library: str | None
    stages_reused: tuple[str, ...] | None
    shape_classes: Mapping[str, tuple[str, ...]]
    header: tuple[str, ...]
    rows: tuple[Mapping[str, str], ...]  # evaluated objects only, sorted by (frame, instance)
    fusion: Mapping[str, Any]


def _read_run(eval_dir: Path) -> EvalRun:
    try:
        metrics = json.loads((eval_dir / "metrics.json").read_text())
        summ_p = eval_dir.parent / "run_summary.json"
        summary = json.loads(summ_p.read_text()) if eval_dir.name == "06_eval" and summ_p.is_file() else None
        with open(eval_dir / "predictions.csv", newline="") as f:
            reader = csv.DictReader(f)
            header = tuple(reader.fieldnames or ())
            rows = [r for r in reader if r.get("status") == "evaluated"]
        rows.sort(key=lambda r: (r["frame_id"], int(r["instance_id"])))
    except (OSError, ValueError, KeyError) as e:
        raise StudyError(f"{eval_dir}: not a readable evaluation folder ({type(e).__name__}: {e})") from None
    settings = metrics.get("settings") or {}
    rule = str(settings.get("fusion", "final")) if "thor2" in metrics.get("methods", {}) else None
    need = {"frame_id", "instance_id", "true_class"} | ({"thor2_label"} if rule is not None else set())
    if not need <= set(header):
        raise StudyError(f"{eval_dir / 'predictions.csv'}: no column(s) {sorted(need - set(header))}")
    if summary is not None:
        replicate = f"seed {summary.get('seed')}"
        shape = {g: tuple(cell.get("classes") or ())
                 for g, cell in (((summary.get("shape_groups") or {}).get("thor2")
                                  or next(iter((summary.get("shape_groups") or {}).values()), {})) or {}).items()
                 if cell.get("classes")}
        experiment, reused = summary.get("experiment"), tuple(summary.get("stages_reused") or ())
    else:
        replicate, shape, experiment, reused = f"library {metrics.get('library')}", {}, None, None
    return EvalRun(eval_dir, rule, replicate, experiment, tuple(metrics.get("class_names") or ()),
                   metrics.get("library"), reused, shape, header, tuple(rows), metrics.get("fusion") or {})


def collect_runs(root: str | Path) -> list[EvalRun]:
    """Every evaluation folder under ``root`` (``predictions.csv`` beside ``metrics.json``), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise StudyError(f"{root}: not a folder; pass the thor2-run sweep folder of the fusion rules "
                         f"(e.g. outputs/fusion_study/<stamp>)")
    folders = sorted({p.parent for p in root.rglob("predictions.csv") if (p.parent / "metrics.json").is_file()},
                     key=str)
    if not folders:
        raise StudyError(f"{root}: no evaluation folders (predictions.csv + metrics.json) below it")
    return [_read_run(f) for f in folders]


@dataclass(frozen=True)
class Study:
    columns: tuple[str, ...]
    #: label -> column -> replicate -> (correct (n,) bool)
    correct: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]]
    baseline: str
    replicates: tuple[str, ...]
    experiment: str | None
    footer: tuple[str, ...]
    #: label -> replicate -> share of objects M2 decided (NaN: both families decided every object together)
    decided_m2: Mapping[str, Mapping[str, float]]


def _key(r: Mapping[str, str]) -> tuple[str, str, str]:
    return (r["frame_id"], r["instance_id"], r["true_class"])


def _column_masks(run: EvalRun) -> dict[str, np.ndarray]:
    rows = run.rows
    truth = np.array([r["true_class"] for r in rows], dtype=object)
    out = {"All": np.ones(len(rows), bool)}
    if run.shape_classes:
        pooled = run.shape_classes.get("same_shape_groups") or tuple(
            c for g, cs in run.shape_classes.items() if g != "same_shape_groups" for c in cs)
        out["same-shape groups"] = np.isin(truth, list(pooled))
        for g, cs in sorted(run.shape_classes.items()):
            if g != "same_shape_groups":
                out[g] = np.isin(truth, list(cs))
    for k in CONDITION_COLUMNS:
        if k not in run.header:
            continue
        vals = np.array([r.get(k, "") for r in rows], dtype=object)
        for v in sorted({str(x) for x in vals if str(x) != ""}):
            out[f"{k}={v}"] = vals == v
    return out


def build_study(runs: Sequence[EvalRun], require_reused: bool = False) -> Study:
    """Group the runs by replicate and rule, check that they compare, and compute every row's correctness."""
    rule_runs = [r for r in runs if r.rule is not None]
    if not rule_runs:
        raise StudyError("no evaluation of thor2 among the folders; run the fusion ablations first "
                         "(thor2-run -m ... ablation=thor2,fusion_product,...)")
    first = rule_runs[0]
    footer: list[str] = []
    for r in rule_runs[1:]:
        for field, a, b in (("experiment", first.experiment, r.experiment), ("class list", first.class_names,
                                                                             r.class_names)):
            if a != b:
                raise StudyError(f"{field} differs: {first.folder} has {a}, {r.folder} has {b}; one study compares "
                                 f"the rules on one experiment")
    by: dict[str, dict[str, EvalRun]] = {}
    for r in rule_runs:
        slot = by.setdefault(r.replicate, {})
        if r.rule in slot:
            raise StudyError(f"{r.replicate}, rule {r.rule}: two evaluations ({slot[r.rule].folder} and {r.folder}); "
                             f"pass a folder holding one sweep")
        slot[r.rule] = r
    trained = [r for r in rule_runs if r.stages_reused is not None and "05_train" not in r.stages_reused]
    reused = [r for r in rule_runs if r.stages_reused is not None and "05_train" in r.stages_reused]
    if require_reused and trained:
        raise StudyError(f"{len(trained)} run(s) trained their library ({', '.join(str(r.folder) for r in trained)}): "
                         f"the study re-decides with existing libraries; run the experiment first (with the same "
                         f"data_root), then the fusion ablations")
    if any(r.stages_reused is not None for r in rule_runs):
        footer.append(f"library reuse: 05_train reused in {len(reused)} of {len(rule_runs)} rule runs"
                      + (f"; trained in {', '.join(str(r.folder) for r in trained)}" if trained else
                         " (no rule run trained anything)"))
    reps = tuple(sorted(by))
    columns: list[str] = []
    correct: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    decided: dict[str, dict[str, float]] = {}
    labels = [RULE_NAMES.get(k, f"THOR2 {k}") for k in RULE_ORDER] + [lab for _, lab in EXTRA_ROWS]
    for rep in reps:
        slot = by[rep]
        if "final" not in slot:
            raise StudyError(f"{rep}: no evaluation with the paper's rule (fusion=final; ablation=thor2) among "
                             f"{[str(r.folder) for r in slot.values()]}; it is the baseline of the McNemar tests")
        base = slot["final"]
        keys = [_key(r) for r in base.rows]
        for rule, r in slot.items():
            if r.library != base.library:
                raise StudyError(f"{rep}: {r.folder} was evaluated with the library {r.library}, {base.folder} with "
                                 f"{base.library}; every rule must re-decide the same library")
            if [_key(x) for x in r.rows] != keys:
                raise StudyError(f"{rep}: {r.folder} evaluated other objects than {base.folder}; compare the rules "
                                 f"on one dataset and descriptor setting")
        masks = _column_masks(base)
        for col in masks:
            if col not in columns:
                columns.append(col)
        y = np.array([r["true_class"] for r in base.rows], dtype=object)
        per_row: dict[str, np.ndarray] = {}
        for rule in RULE_ORDER:
            if rule in slot:
                run = slot[rule]
                lab = RULE_NAMES[rule]
                per_row[lab] = np.array([r["thor2_label"] for r in run.rows], dtype=object) == y
                by_col = np.array([r.get("thor2_decided_by", "") for r in run.rows], dtype=object)
                if len(y) and np.all(by_col == "m1+m2"):  # mean / product: both families decide together
                    decided.setdefault(lab, {})[rep] = float("nan")
                else:
                    decided.setdefault(lab, {})[rep] = float(np.mean(by_col == "m2")) if len(y) else float("nan")
        for method, lab in EXTRA_ROWS:
            col = {"thor": "thor_label", "m2_only": "m2_only_label"}.get(method)
            if col is not None and col in base.header:
                per_row[lab] = np.array([r[col] for r in base.rows], dtype=object) == y
            elif method == "oracle" and {"m1_label", "m2_label"} <= set(base.header):
                m1 = np.array([r["m1_label"] for r in base.rows], dtype=object) == y
                m2 = np.array([r["m2_label"] for r in base.rows], dtype=object) == y
                per_row[lab] = m1 | m2
        for lab, ok in per_row.items():
            for col, m in masks.items():
                correct.setdefault(lab, {}).setdefault(col, {})[rep] = ok[m]
        fit = (slot.get("calibrated") or slot.get("percentile"))
        if fit is not None and fit.fusion.get("fit"):
            t = fit.fusion["fit"]["temperature"]
            fams = fit.fusion["fit"].get("families") or {}
            vc = fit.fusion["fit"].get("validation_confidence") or {}
            parts = []
            for f in sorted(t):
                fam, conf = fams.get(f) or {}, vc.get(f) or {}
                parts.append(f"{f} T = {t[f]:.4g}{' (at the search bound)' if fam.get('at_bound') else ''}, "
                             f"validation accuracy {100 * fam.get('accuracy', float('nan')):.1f} % over "
                             f"{fam.get('n')} predictions, confidence >= 0.999 on "
                             f"{100 * conf.get('share_ge_0999', float('nan')):.0f} %")
            footer.append(f"{rep} validation fit: " + "; ".join(parts))
    ordered = {lab: correct[lab] for lab in labels if lab in correct}
    missing = [RULE_NAMES[k] for k in RULE_ORDER if RULE_NAMES[k] not in ordered]
    if missing:
        footer.append(f"rules not in the sweep: {', '.join(missing)}")
    return Study(tuple(columns), ordered, RULE_NAMES["final"], reps, first.experiment, tuple(footer), decided)


def _cell(study: Study, label: str, col: str) -> tuple[float | None, float | None, int]:
    accs = [float(np.mean(v)) for v in study.correct[label].get(col, {}).values() if len(v)]
    n = int(sum(len(v) for v in study.correct[label].get(col, {}).values()))
    if not accs:
        return None, None, n
    mean = float(np.mean(accs))
    std = float(np.std(accs, ddof=1)) if len(accs) > 1 else None
    return mean, std, n


def _mcnemar(study: Study, label: str, col: str, rep: str | None = None) -> dict[str, Any] | None:
    if label == study.baseline:
        return None
    a, b = study.correct[study.baseline].get(col, {}), study.correct[label].get(col, {})
    reps = [r for r in (study.replicates if rep is None else (rep,)) if r in a and r in b]
    if not reps:
        return None
    return mcnemar_exact(np.concatenate([a[r] for r in reps]), np.concatenate([b[r] for r in reps]))


def _pct(mean: float | None, std: float | None) -> str:
    if mean is None:
        return "n/a"
    return f"{100 * mean:.1f}" + ("" if std is None else f" ± {100 * std:.1f}")


def _p(mc: Mapping[str, Any] | None) -> str:
    if mc is None:
        return "—"
    return f"{mc['p_value']:.3g} ({mc['b_only_correct']}/{mc['a_only_correct']})"


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def _short(label: str) -> str:
    return label[len("THOR2 "):] if label.startswith("THOR2 ") else label


def to_markdown(study: Study, per_table: int = 6) -> str:
    """The study as Markdown, in tables of at most ~100 characters a line: (1) All and the same-shape groups with
    the share M2 decided and McNemar against the paper's rule, pooled over the replicates; (2) every other column
    (shape groups, conditions), ``per_table`` at a time; (3) McNemar per replicate on All."""
    reps = ", ".join(study.replicates)
    n_all = _cell(study, study.baseline, "All")[2] // max(len(study.replicates), 1)
    intro = ("Accuracy in % (mean ± std over replicates). The first rows are THOR2 under each fusion rule, each "
             "re-deciding the same trained library; THOR / M2 only / the oracle come from the paper-rule run (oracle: "
             "right when M1's or M2's own decision is, the ceiling of any rule that picks one of the two). McNemar "
             "(exact) against the paper's rule on the same objects, pooled over the replicates: p (objects only this "
             "row got right / only the paper's rule got right).")
    lines = [f"# Fusion study: {study.experiment or 'n/a'}, {len(study.replicates)} replicate(s) ({reps}), "
             f"{n_all} objects each", "", *textwrap.wrap(intro, 100), ""]
    main = [c for c in ("All", "same-shape groups") if c in study.columns]
    head = ["row", *main, "M2 decided", *(f"p, {c}" for c in main)]
    rows = []
    for lab in study.correct:
        dec = study.decided_m2.get(lab)
        d = "" if not dec else "both" if all(math.isnan(v) for v in dec.values()) else \
            f"{100 * float(np.nanmean(list(dec.values()))):.0f} %"
        rows.append([_short(lab), *(_pct(*_cell(study, lab, c)[:2]) for c in main), d,
                     *(_p(_mcnemar(study, lab, c)) for c in main)])
    lines += _table(head, rows)
    rest = [c for c in study.columns if c not in main]
    for i in range(0, len(rest), per_table):
        cols = rest[i:i + per_table]
        lines += [""] + _table(["row", *cols], [[_short(lab), *(_pct(*_cell(study, lab, c)[:2]) for c in cols)]
                                                for lab in study.correct])
    if len(study.replicates) > 1:
        lines += ["", "McNemar per replicate (All):", ""]
        lines += _table(["row", *study.replicates], [[_short(lab), *(_p(_mcnemar(study, lab, "All", r))
                                                                      for r in study.replicates)]
                                                     for lab in study.correct if lab != study.baseline])
    lines += ["", "All columns, per replicate, with McNemar on every column: fusion_study.csv."]
    if study.footer:
        lines += [""] + [ln for f in study.footer for ln in textwrap.wrap(f"* {f}", 100, subsequent_indent="  ")]
    return "\n".join(lines) + "\n"


def to_csv(study: Study) -> str:
    """Long form: one line per row × column × replicate (and ``mean`` over replicates), with McNemar vs the paper's
    rule (pooled on the ``mean`` lines)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["row", "column", "replicate", "accuracy", "std", "n", "correct", "mcnemar_row_only_correct",
                "mcnemar_paper_only_correct", "mcnemar_p"])
    f = lambda x: "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.6f}"
    for lab in study.correct:
        for col in study.columns:
            per = study.correct[lab].get(col, {})
            for rep in study.replicates:
                if rep not in per:
                    continue
                v = per[rep]
                mc = _mcnemar(study, lab, col, rep)
                w.writerow([lab, col, rep, f(float(np.mean(v)) if len(v) else None), "", len(v), int(v.sum()),
                            "" if mc is None else mc["b_only_correct"], "" if mc is None else mc["a_only_correct"],
                            "" if mc is None else f(mc["p_value"])])
            mean, std, n = _cell(study, lab, col)
            mc = _mcnemar(study, lab, col)
            w.writerow([lab, col, "mean", f(mean), f(std), n, int(sum(int(v.sum()) for v in per.values())),
                        "" if mc is None else mc["b_only_correct"], "" if mc is None else mc["a_only_correct"],
                        "" if mc is None else f(mc["p_value"])])
    return buf.getvalue()


def plot_study(study: Study, path: Path) -> Path:
    """Bars: All and same-shape groups per row (mean over replicates, replicate values as dots), the oracle dashed."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    cols = [c for c in ("All", "same-shape groups") if c in study.columns]
    labels = [lab for lab in study.correct if not lab.startswith("oracle")]
    oracle = next((lab for lab in study.correct if lab.startswith("oracle")), None)
    fig, ax = plt.subplots(figsize=(1.1 * len(labels) + 3, 4.2))
    width = 0.8 / max(len(cols), 1)
    colours = ("tab:blue", "tab:orange")
    for j, col in enumerate(cols):
        x = np.arange(len(labels)) + (j - (len(cols) - 1) / 2) * width
        means = [(_cell(study, lab, col)[0] or 0.0) * 100 for lab in labels]
        ax.bar(x, means, width=width, color=colours[j % 2], label=col)
        for xi, lab in zip(x, labels):
            vals = [100 * float(np.mean(v)) for v in study.correct[lab].get(col, {}).values() if len(v)]
            ax.plot([xi] * len(vals), vals, "k.", ms=4)
        if oracle is not None and _cell(study, oracle, col)[0] is not None:
            ax.axhline(100 * _cell(study, oracle, col)[0], color=colours[j % 2], ls="--", lw=1,
                       label=f"oracle, {col}")
    ax.set_xticks(np.arange(len(labels)), [lab.replace("THOR2 ", "THOR2\n") for lab in labels], fontsize=7)
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"fusion rules, {study.experiment or ''} ({len(study.replicates)} replicate(s))", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return save_png(fig, path)


def write_study(study: Study, out_dir: str | Path, plot: bool = True) -> dict[str, str]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out / "fusion_study.md", "csv": out / "fusion_study.csv"}
    atomic_write_text(paths["markdown"], to_markdown(study))
    atomic_write_text(paths["csv"], to_csv(study))
    res = {k: str(v) for k, v in paths.items()}
    if plot:
        res["png"] = str(plot_study(study, out / "fusion_study.png"))
    return res


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="thor2-fusion-study",
                                 description="the fusion rules' evaluations of one sweep -> fusion_study.{md,csv,png}")
    ap.add_argument("sweep_dir", help="a thor2-run sweep over the fusion ablations (or thor2-eval run folders)")
    ap.add_argument("--out", default=None, help="where fusion_study.{md,csv,png} go (default: SWEEP_DIR)")
    ap.add_argument("--no-plot", action="store_true", help="skip the PNG")
    ap.add_argument("--require-reused", action="store_true",
                    help="refuse when a thor2-run job trained its library instead of reusing it")
    a = ap.parse_args(argv)
    try:
        study = build_study(collect_runs(a.sweep_dir), require_reused=a.require_reused)
        paths = write_study(study, a.out or a.sweep_dir, plot=not a.no_plot)
    except Thor2Error as e:
        print(f"thor2-fusion-study: {e}", file=sys.stderr)
        return 2
    print(to_markdown(study), end="")
    print("files: " + ", ".join(paths.values()))
    return 0
