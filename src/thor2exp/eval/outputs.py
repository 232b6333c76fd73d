"""The files of one evaluation run folder: ``predictions.csv``, ``metrics.json``, the figures, the printed table.

Everything is written deterministically (fixed column order, fixed float formatting, sorted keys, PNGs without
time stamps), so the same inputs give byte-identical files.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..runinfo import atomic_write_text, save_png
from .decision import FAMILIES, PATHS, VIEW_SETS
from .evaluate import EXTERNAL_METHODS, EvalResult

__all__ = ["CONDITION_COLUMNS", "prediction_rows", "write_predictions", "write_metrics", "format_table",
           "format_fusion", "plot_confusion", "plot_reliability", "plot_fusion", "plot_scenes", "write_outputs"]

CONDITION_COLUMNS = ("environment", "light", "occlusion", "category", "camera")


def _f(x: float) -> str:
    return "" if x is None or not math.isfinite(float(x)) else f"{float(x):.6f}"


def prediction_rows(res: EvalResult) -> tuple[list[str], list[list[str]]]:
    """Header and rows of predictions.csv: one row per evaluated object, then one per object excluded at this
    stage (status = the reason)."""
    fams = [f for f in FAMILIES if f in res.families]
    meths = list(res.methods)
    head = ["frame_id", "video", "instance_id", "true_class", "status", *CONDITION_COLUMNS]
    for f in fams:
        head += [f"{f}_sets", f"{f}_layers", f"{f}_a_label", f"{f}_a_prob", f"{f}_b_label", f"{f}_b_prob",
                 f"{f}_path", f"{f}_label", f"{f}_prob"]
    for m in meths:
        head += [f"{m}_label", f"{m}_prob", f"{m}_decided_by"]
    cn = res.class_names
    lab = lambda i: "" if int(i) < 0 else cn[int(i)]
    by = {0: "m1", 1: "m2", -1: "m1+m2"}  # anything else: an external method (the ViT) decided by itself
    out: list[list[str]] = []
    sets_str = ["+".join(VIEW_SETS[int(s)] for s in row if s >= 0) for row in res.plan.sets]
    fam_cols = {f: (res.families[f].set_label, res.families[f].set_prob, res.families[f].path,
                    res.families[f].label, res.families[f].prob) for f in fams}
    for j, r in enumerate(res.rows):
        o = res.objects[int(r)]
        t = o.tags
        row = [o.frame_id, str(t.get("video", "")), str(o.instance_id), o.class_name, "evaluated",
               *(str(t.get(k, "")) for k in CONDITION_COLUMNS)]
        for f in fams:
            sl, sp, path, fl, fp = fam_cols[f]
            row += [sets_str[j], str(int(res.plan.layers[j])), lab(sl[j, 0]), _f(sp[j, 0]), lab(sl[j, 1]),
                    _f(sp[j, 1]), PATHS[int(path[j])], lab(fl[j]), _f(fp[j])]
        for m in meths:
            md = res.methods[m]
            row += [lab(md.label[j]), _f(md.prob[j]), by.get(int(md.decided_by[j]), m)]
        out.append(row)
    for reason, i, cname in sorted(res.excluded, key=lambda e: e[1]):
        o = res.objects[i]
        t = o.tags
        out.append([o.frame_id, str(t.get("video", "")), str(o.instance_id), o.class_name, reason,
                    *(str(t.get(k, "")) for k in CONDITION_COLUMNS)] + [""] * (len(head) - 5 - len(CONDITION_COLUMNS)))
    return head, out


def write_predictions(res: EvalResult, path: Path) -> Path:
    head, rows = prediction_rows(res)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    w.writerows(rows)
    atomic_write_text(Path(path), buf.getvalue())
    return Path(path)


def _clean(obj: Any) -> Any:
    if isinstance(obj, float):
        return None if not math.isfinite(obj) else obj
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        return _clean(obj.item())
    return obj


def write_metrics(doc: Mapping[str, Any], path: Path) -> Path:
    atomic_write_text(Path(path), json.dumps(_clean(dict(doc)), indent=2, sort_keys=True, allow_nan=False) + "\n")
    return Path(path)


def format_table(doc: Mapping[str, Any]) -> str:
    """The per-condition accuracy table (rows = methods; columns = All and each condition value), in %."""
    meths = list(doc["methods"])
    if not meths:
        return "(no methods)"
    acc0 = doc["methods"][meths[0]]["accuracy"]
    cols = [("All", "All")]
    for g in acc0:
        if g != "All" and g in ("environment,occlusion", "camera"):
            cols += [(g, v) for v in acc0[g]]
    for g in ("occlusion", "environment"):
        if g in acc0 and not any(c[0] == "environment,occlusion" for c in cols):
            cols += [(g, v) for v in acc0[g]]
    names = [v if g == "All" else v.replace(",", "/") for g, v in cols]
    w = max(10, *(len(n) for n in names))
    lines = ["accuracy (%), micro-average over objects; [95 % bootstrap interval]",
             f"{'method':<10} " + " ".join(f"{n:>{w}}" for n in names)]
    for m in meths:
        cells = []
        for g, v in cols:
            e = doc["methods"][m]["accuracy"][g][v]
            a = e["accuracy"]
            txt = "n/a" if a is None or (isinstance(a, float) and math.isnan(a)) else f"{100 * a:.2f}"
            cells.append(f"{txt:>{w}}")
        lines.append(f"{m:<10} " + " ".join(cells))
        ci = []
        for g, v in cols:
            e = doc["methods"][m]["accuracy"][g][v]
            iv = "" if e["ci95"] is None else f"[{100 * e['ci95'][0]:.1f},{100 * e['ci95'][1]:.1f}]"
            ci.append(f"{iv:>{w}}")
        lines.append(f"{'':<10} " + " ".join(ci))
    n = doc["methods"][meths[0]]["accuracy"]["All"]["All"]["n"]
    lines.append(f"evaluated {n} objects; excluded {doc['counts']['excluded']} "
                 f"{doc['counts']['excluded_by_reason'] or ''}")
    for k, v in doc.get("mcnemar", {}).items():
        lines.append(f"McNemar {k}: p = {v['p_value']:.4g} ({v['a_only_correct']} vs {v['b_only_correct']} discordant)")
    for f, c in doc.get("calibration", {}).items():
        if c["ece"] is not None:
            lines.append(f"ECE {f}: {c['ece']:.4f}")
    lines += format_fusion(doc)
    for m, info in doc.get("external", {}).items():
        if info.get("note"):
            lines.append(f"note {m}: {info['note']}")
    return "\n".join(lines)


def format_fusion(doc: Mapping[str, Any]) -> list[str]:
    """The fusion diagnostics of metrics.json as printed lines (none for a document without them)."""
    fu = doc.get("fusion")
    if not fu:
        return []
    out = []
    for m, d in fu.get("decided_by", {}).items():
        if m == "thor2":
            n = sum(d.values())
            out.append(f"fusion {fu.get('rule')}: thor2 decided by M1 {d['m1']}, M2 {d['m2']}"
                       + (f", both together {d['m1+m2']}" if d["m1+m2"] else "") + f" (of {n})")
    ag = (fu.get("agreement") or {}).get("All", {}).get("All")
    if ag:
        acc = "n/a" if ag["oracle_accuracy"] is None else f"{100 * ag['oracle_accuracy']:.2f} %"
        out.append(f"oracle (M1 or M2 right, the ceiling of any fusion): {acc}; both right {ag['both_right']}, "
                   f"only M1 {ag['only_m1']}, only M2 {ag['only_m2']}, neither {ag['neither']}")
    med = []
    for f, h in fu.get("confidence", {}).items():
        r, w = h["median_right"], h["median_wrong"]
        fmt = lambda x: "n/a" if x is None else f"{x:.4f}"
        sat = "" if h["share_ge_0999"] is None else f", >= 0.999: {100 * h['share_ge_0999']:.0f} %"
        med.append(f"{f} {fmt(r)} / {fmt(w)}{sat}")
    if med:
        out.append("confidence median right / wrong: " + "; ".join(med))
    fit = fu.get("fit")
    if fit:
        ts = []
        for f, t in fit["temperature"].items():
            fam = (fit.get("families") or {}).get(f, {})
            ts.append(f"{f} T = {t:.4g}" + (" (at the search bound)" if fam.get("at_bound") else ""))
        out.append("validation fit (library's synthetic validation rows): " + ", ".join(ts))
    return out


# ------------------------------------------------------------------------------------------------------------
# figures (matplotlib Agg; PNG metadata without version / time, so same inputs -> same bytes)

def _save(fig, path: Path) -> Path:
    return save_png(fig, path)


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_confusion(cm: Sequence[Sequence[int]], class_names: Sequence[str], title: str, path: Path) -> Path:
    plt = _plt()
    m = np.asarray(cm, dtype=np.float64)
    c = len(class_names)
    rows = m.sum(axis=1, keepdims=True)
    norm = np.divide(m, rows, out=np.zeros_like(m), where=rows > 0)
    size = max(4.0, 0.45 * c + 2)
    fig, ax = plt.subplots(figsize=(size, size))
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(c), class_names, rotation=90, fontsize=7)
    ax.set_yticks(range(c), class_names, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=9)
    for i in range(c):
        for j in range(c):
            if m[i, j]:
                ax.text(j, i, str(int(m[i, j])), ha="center", va="center", fontsize=6,
                        color="white" if norm[i, j] > 0.5 else "black")
    fig.tight_layout()
    return _save(fig, path)


def plot_reliability(calib: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--")
    for f, c in calib.items():
        b = [x for x in c["bins"] if x["count"]]
        if b:
            ax.plot([x["confidence"] for x in b], [x["accuracy"] for x in b], marker="o",
                    label=f"{f} (ECE {c['ece']:.3f})")
    ax.set_xlabel("confidence of the decision")
    ax.set_ylabel("accuracy")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("reliability of M1 / M2 decisions", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_fusion(fusion: Mapping[str, Any], path: Path) -> Path:
    """The fusion diagnostics: per family the confidence histogram of right and wrong decisions, and the
    agreement of the two families (both right / only M1 / only M2 / neither) per occlusion level and All, with the
    oracle accuracy (the ceiling of any fusion of the two)."""
    plt = _plt()
    fams = list(fusion.get("confidence", {}))
    ag = fusion.get("agreement")
    n_pan = len(fams) + (1 if ag else 0)
    fig, axes = plt.subplots(1, max(n_pan, 1), figsize=(4.2 * max(n_pan, 1), 3.9), squeeze=False)
    for ax, f in zip(axes[0], fams):
        h = fusion["confidence"][f]
        e = np.asarray(h["edges"])
        mid, w = (e[:-1] + e[1:]) / 2, np.diff(e)
        ax.bar(mid, h["right"], width=w, color="tab:green", alpha=0.8, label="right")
        ax.bar(mid, h["wrong"], width=w, bottom=h["right"], color="tab:red", alpha=0.8, label="wrong")
        ax.set_xlim(0, 1)
        ax.set_xlabel(f"{f} decision confidence")
        ax.set_ylabel("objects")
        ax.set_title(f"{f}: right / wrong by confidence (n = {h['n']})", fontsize=9)
        ax.legend(fontsize=8, loc="upper left")
    if ag:
        ax = axes[0][n_pan - 1]
        cells = [("All", ag["All"]["All"])]
        for g in ("occlusion", "environment,occlusion", "camera"):
            if g in ag:
                cells += [(v.replace(",", "/"), c) for v, c in ag[g].items()]
                break
        names = [c[0] for c in cells]
        bottom = np.zeros(len(cells))
        for key, col, lab in (("both_right", "tab:green", "both right"), ("only_m1", "tab:blue", "only M1"),
                              ("only_m2", "tab:orange", "only M2"), ("neither", "tab:red", "neither")):
            v = np.array([c[1][key] / max(c[1]["n"], 1) for c in cells])
            ax.bar(range(len(cells)), v, bottom=bottom, color=col, label=lab)
            bottom += v
        ax.set_xticks(range(len(cells)), names, rotation=30, fontsize=8)
        ax.set_ylim(0, 1)
        ax.set_ylabel("share of objects")
        orc = ag["All"]["All"]["oracle_accuracy"]
        ax.set_title("M1 / M2 agreement" + ("" if orc is None else f" (oracle {100 * orc:.1f} %)"), fontsize=9)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=4, frameon=False)
    fig.tight_layout()
    return _save(fig, path)


def default_scene_method(methods: Sequence[str]) -> str:
    """The method the Fig. 4 scenes show when ``scene_method`` is null: THOR2 when it was evaluated (the paper's
    figure), else the last of the project's own methods (an external one such as the ViT only when alone)."""
    methods = list(methods)
    if "thor2" in methods:
        return "thor2"
    own = [m for m in methods if m not in EXTERNAL_METHODS]
    return (own or methods)[-1]


def plot_scenes(res: EvalResult, frames: Mapping[str, Any], method: str, path_dir: Path,
                per_condition: int = 2, condition_key: str = "occlusion") -> list[Path]:
    """The paper's Fig. 4: per condition value the first ``per_condition`` frames (sorted ids), each object with
    a green (correct) or red (wrong) box and its predicted name. ``frames``: frame id -> a loader returning a
    :class:`thor2exp.data.frames.Frame` (only the chosen frames are loaded)."""
    plt = _plt()
    md = res.methods[method]
    per_frame: dict[str, list[int]] = {}
    for j, r in enumerate(res.rows):
        per_frame.setdefault(res.objects[int(r)].frame_id, []).append(j)
    by_cond: dict[str, list[str]] = {}
    for fid in sorted(per_frame):
        t = res.objects[int(res.rows[per_frame[fid][0]])].tags
        by_cond.setdefault(str(t.get(condition_key, "all")), []).append(fid)
    out = []
    for cond in sorted(by_cond):
        for fid in by_cond[cond][:per_condition]:
            if fid not in frames:
                continue
            fr = frames[fid]()
            fig, ax = plt.subplots(figsize=(8, 8 * fr.rgb.shape[0] / fr.rgb.shape[1]))
            ax.imshow(fr.rgb)
            ax.set_axis_off()
            for j in per_frame[fid]:
                o = res.objects[int(res.rows[j])]
                ys, xs = np.nonzero(fr.labels == o.instance_id)
                if not len(xs):
                    continue
                ok = int(md.label[j]) == int(res.y[j])
                col = "lime" if ok else "red"
                x0, y0, x1, y1 = xs.min(), ys.min(), xs.max(), ys.max()
                ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec=col, lw=2))
                ax.text(x0, max(y0 - 4, 0), res.class_names[int(md.label[j])], color=col, fontsize=8,
                        va="bottom", bbox={"facecolor": "black", "alpha": 0.5, "pad": 1, "lw": 0})
            ax.set_title(f"{fid} ({condition_key}={cond}, {method})", fontsize=8)
            fig.tight_layout()
            safe = fid.replace("/", "_")
            out.append(_save(fig, Path(path_dir) / f"scene_{cond}_{safe}.png"))
    return out


def write_outputs(res: EvalResult, run_dir: Path, figures: bool = True,
                  frames: Mapping[str, Any] | None = None, scenes_per_condition: int = 2,
                  scene_method: str | None = None) -> dict[str, Any]:
    """Write predictions.csv, metrics.json and (``figures``) the PNGs into ``run_dir``; return their paths."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Any] = {"predictions": str(write_predictions(res, run_dir / "predictions.csv")),
                             "metrics": str(write_metrics(res.metrics, run_dir / "metrics.json"))}
    if figures:
        fig_dir = run_dir / "figures"
        fig_dir.mkdir(exist_ok=True)
        paths["confusion"] = [str(plot_confusion(d["confusion"], res.class_names, f"{m}: confusion (counts)",
                                                 fig_dir / f"confusion_{m}.png"))
                              for m, d in res.metrics["methods"].items()]
        if res.metrics.get("calibration"):
            paths["reliability"] = str(plot_reliability(res.metrics["calibration"], fig_dir / "reliability.png"))
        if res.metrics.get("fusion", {}).get("confidence"):
            paths["fusion"] = str(plot_fusion(res.metrics["fusion"], fig_dir / "fusion.png"))
        if frames and scenes_per_condition > 0:
            method = scene_method or default_scene_method(res.methods)
            paths["scenes"] = [str(p) for p in plot_scenes(res, frames, method, fig_dir, scenes_per_condition)]
    return paths
