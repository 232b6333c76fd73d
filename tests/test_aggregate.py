"""thor2-aggregate: mean ± std over seeds from a sweep's job folders; refuses incomparable runs; a failed or missing
seed is in the footer. Fabricated job folders (run_summary.json / .hydra/config.yaml, as thor2-run writes them)
and one real 2-seed smoke multirun (slow)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fabricate import markdown_cells
from thor2exp.experiments.aggregate import (IncomparableRuns, build_table, collect, main, paper_view, to_latex,
                                            to_markdown, write_table)

ROOT = Path(__file__).resolve().parents[1]


def _row(md: str, label: str, *cells: str) -> bool:
    """Whether the aligned markdown ``md`` has a row ``label`` whose first cells are ``cells`` (padding ignored)."""
    pat = r"\|\s*" + re.escape(label) + r"\s*\|" + "".join(r"\s*" + re.escape(c) + r"\s*\|" for c in cells)
    return re.search(pat, md) is not None


def _job(sweep: Path, num: int, seed: int, ablation: str = "thor2", acc=None, finished=True, **changes):
    d = sweep / str(num)
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"seed": seed, "ablation": ablation}))
    if not finished:
        return d
    methods = {"thor": ["thor"], "m2_only": ["m2_only"]}.get(ablation, ["thor", "m2_only", "thor2"])
    acc = acc or {}
    summary = {"experiment": "smoke", "seed": seed, "ablation": ablation,
               "dataset": {"target": "thor2exp.data.uwis.UWISReader", "root": "/d/scenes"},
               "class_names": ["can_blue", "can_red"], "keys": {"m1": {"descriptor_key": "k1"}},
               "accuracy": {m: {"All": acc.get(m, 0.5), "occlusion=1": acc.get(m, 0.5) / 2} for m in methods},
               "shape_groups": {m: {"shape:can": {"accuracy": 0.25, "n": 4, "correct": 1},
                                    "same_shape_groups": {"accuracy": 0.25, "n": 4, "correct": 1}} for m in methods}}
    summary.update(changes)
    (d / "run_summary.json").write_text(json.dumps(summary))
    return d


def test_two_seeds_give_mean_and_std(tmp_path, capsys):
    _job(tmp_path, 0, 1, acc={"thor": 0.6, "m2_only": 0.5, "thor2": 0.7})
    _job(tmp_path, 1, 2, acc={"thor": 0.8, "m2_only": 0.5, "thor2": 0.9})
    t = build_table(collect(tmp_path))
    assert t.seeds == (1, 2) and t.columns[:3] == ("All", "same-shape groups", "occlusion=1")
    rows = dict(t.rows)
    mean, std, n = rows["THOR"][0]
    assert n == 2 and mean == pytest.approx(0.7) and std == pytest.approx(0.1414213562, rel=1e-6)
    assert rows["M2 only"][0][1] == pytest.approx(0.0)
    assert [label for label, _ in t.rows] == ["THOR", "M2 only", "THOR2"]
    md = to_markdown(t)
    # no environment x occlusion / camera conditions: no paper layout, the detail table (rows = conditions)
    assert paper_view(t) is None and "no paper layout" in md
    assert _row(md, "All", "70.0 ± 14.1", "50.0 ± 0.0", "80.0 ± 14.1")
    assert r"\toprule" in to_latex(t) and r"70.0 $\pm$ 14.1" in to_latex(t)
    assert main([str(tmp_path)]) == 0
    assert "70.0 ± 14.1" in capsys.readouterr().out
    for f in ("table.md", "table.csv", "table.tex", "table.png"):
        assert (tmp_path / f).stat().st_size > 0
    assert "THOR,All,0.700000,0.141421,2" in (tmp_path / "table.csv").read_text()


def test_ablations_are_rows(tmp_path):
    _job(tmp_path, 0, 1, ablation="thor2")
    _job(tmp_path, 1, 1, ablation="fusion_per_set", acc={"thor2": 0.6})
    _job(tmp_path, 2, 1, ablation="thor")
    _job(tmp_path, 3, 1, ablation="bn_recalibration", acc={"thor": 0.7, "m2_only": 0.7, "thor2": 0.7})
    t = build_table(collect(tmp_path))
    labels = [label for label, _ in t.rows]
    # a fusion ablation changes THOR2 only: its THOR / M2 only rows equal the plain ones and are folded
    assert labels == ["THOR", "THOR", "M2 only", "THOR2", "THOR [bn_recalibration]", "M2 only [bn_recalibration]",
                      "THOR2 [bn_recalibration]", "THOR2 [fusion_per_set]"]
    assert any("not repeated: M2 only [fusion_per_set], THOR [fusion_per_set]" in f for f in t.footer)
    assert len(t.intervals) == len(t.rows)


@pytest.mark.parametrize("field,value,named", [
    ("dataset", {"target": "thor2exp.data.ocid.OCIDReader", "root": "/o"}, "dataset"),
    ("class_names", ["can_blue", "mug_red"], "class list"),
    ("keys", {"m1": {"descriptor_key": "OTHER"}}, "descriptor / colour-network keys"),
    ("experiment", "demo", "experiment"),
])
def test_incomparable_runs_are_refused_naming_the_difference(tmp_path, capsys, field, value, named):
    _job(tmp_path, 0, 1)
    _job(tmp_path, 1, 2, **{field: value})
    with pytest.raises(IncomparableRuns, match=named) as e:
        build_table(collect(tmp_path))
    assert str(value) in str(e.value) or repr(value) in str(e.value)
    assert main([str(tmp_path)]) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "table.md").exists()


def test_a_failed_seed_and_a_missing_seed_are_in_the_footer(tmp_path):
    _job(tmp_path, 0, 1, acc={"thor": 0.6})
    _job(tmp_path, 1, 2, acc={"thor": 0.8})
    _job(tmp_path, 2, 3, finished=False)          # crashed job: Hydra's .hydra/ but no run_summary.json
    _job(tmp_path, 3, 1, ablation="thor")          # the thor ablation ran seed 1 only
    _job(tmp_path, 4, 2, ablation="thor", finished=False)
    t = build_table(collect(tmp_path))
    md = to_markdown(t)
    assert "failed / unfinished: seed 3 ablation thor2" in md
    assert "failed / unfinished: seed 2 ablation thor" in md
    assert "THOR: seed(s) [2] missing (mean over [1] only)" in md
    rows = [r for r in t.rows if r[0] == "THOR"]
    assert rows[0][1][0] == (pytest.approx(0.5), None, 1)  # the thor ablation row: one seed, no std
    assert rows[1][1][0][2] == 2                            # the thor2 ablation's THOR row: seeds 1, 2 (not 3)


def test_an_empty_folder_is_an_error(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    assert "no thor2-run job folders" in capsys.readouterr().err


@pytest.mark.slow
def test_a_real_two_seed_smoke_multirun_aggregates(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"), THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-c", "from thor2exp.cli import run; run()", "-m", "experiment=smoke", "seed=1,2",
           f"data_root={tmp_path / 'data'}", f"cache_dir={tmp_path / 'cache'}", f"hydra.sweep.dir={sweep}"]
    p = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=1500)
    assert p.returncode == 0, p.stderr[-3000:]
    assert sorted(json.loads((sweep / str(i) / "run_summary.json").read_text())["seed"] for i in (0, 1)) == [1, 2]
    agg = subprocess.run([sys.executable, "-c", "from thor2exp.cli import aggregate; aggregate()", str(sweep)],
                         env=env, capture_output=True, text=True, timeout=300)
    assert agg.returncode == 0, agg.stderr
    cells = markdown_cells(agg.stdout)
    assert {"THOR", "THOR2", "All"} <= cells and "±" in agg.stdout and "seeds [1, 2]" in agg.stdout
    # the smoke experiment's minimal ViT stage gives its row and the footer's warning
    assert "ViT" in cells and "not the paper's pretrained ViT-B/16" in agg.stdout
    assert (sweep / "table.png").stat().st_size > 0


def test_vit_rows_sit_beside_the_thor_rows_with_their_note(tmp_path):
    note = "vit: a tiny ViT (random init, 8 epochs) is not the paper's pretrained ViT-B/16"
    for num, seed, (t, v) in ((0, 1, (0.6, 0.3)), (1, 2, (0.8, 0.5))):
        acc = {m: {"All": a, "occlusion=1": a / 2} for m, a in (("thor", t), ("m2_only", 0.5), ("thor2", 0.7),
                                                                 ("vit", v))}
        _job(tmp_path, num, seed, accuracy=acc, shape_groups={}, notes=[note])
    _job(tmp_path, 2, 1, ablation="fusion_per_set", accuracy={"thor2": {"All": 0.7}, "vit": {"All": 0.3}},
         shape_groups={}, notes=[note])
    t = build_table(collect(tmp_path))
    assert [label for label, _ in t.rows] == ["THOR", "M2 only", "THOR2", "ViT", "THOR2 [fusion_per_set]",
                                              "ViT [fusion_per_set]"]
    mean, std, n = dict(t.rows)["ViT"][0]
    assert n == 2 and mean == pytest.approx(0.4) and std == pytest.approx(0.1414213562, rel=1e-6)
    assert f"note {note}" in t.footer and sum(f.startswith("note ") for f in t.footer) == 1
    assert main([str(tmp_path)]) == 0
    md = (tmp_path / "table.md").read_text()
    assert _row(md, "All", "70.0 ± 14.1", "50.0 ± 0.0", "70.0 ± 0.0", "40.0 ± 14.1", "70.0")
    assert _row(md, "All", "30.0") and max(len(line) for line in md.splitlines()) <= 100
    assert _row(md, "occlusion: 1", "35.0 ± 7.1", "25.0 ± 0.0", "35.0 ± 0.0", "20.0 ± 7.1")
    assert "ViT,All,0.400000,0.141421,2" in (tmp_path / "table.csv").read_text()
    assert r"40.0 $\pm$ 14.1" in (tmp_path / "table.tex").read_text()
    assert (tmp_path / "table.png").stat().st_size > 0


def _predictions(job: Path, correct: dict[str, list[bool]], classes=("can_blue", "can_red", "can_blue", "mug")):
    """A 06_eval/predictions.csv with one row per object (occlusion alternating 1 / 2) + one excluded row."""
    head = ["frame_id", "instance_id", "true_class", "status", "occlusion"] + [f"{m}_label" for m in correct]
    lines = [",".join(head)]
    for i, cls in enumerate(classes):
        labels = [cls if correct[m][i] else "wrong" for m in correct]
        lines.append(",".join([f"f{i // 2}", str(i % 2), cls, "evaluated", "1" if i % 2 == 0 else "2", *labels]))
    lines.append(",".join(["f9", "1", "mug", "no_view_facts", "1"] + [""] * len(correct)))
    (job / "06_eval").mkdir(parents=True, exist_ok=True)
    (job / "06_eval" / "predictions.csv").write_text("\n".join(lines) + "\n")


def test_the_bootstrap_interval_is_pooled_over_seeds(tmp_path):
    groups = {"shape:can": {"accuracy": 0.5, "n": 3, "correct": 1, "classes": ["can_blue", "can_red"]},
              "same_shape_groups": {"accuracy": 0.5, "n": 3, "correct": 1, "classes": ["can_blue", "can_red"]}}
    for num, seed, thor in ((0, 1, [True] * 4), (1, 2, [False] * 4)):
        job = _job(tmp_path, num, seed, acc={"thor": float(thor[0]), "m2_only": 0.5, "thor2": 0.75},
                   shape_groups={m: groups for m in ("thor", "m2_only", "thor2")})
        # THOR: all right in seed 1, all wrong in seed 2 -> every object is right in half of the seeds: a pooled
        # resample of objects is always 50 % (a bootstrap over seed x object pairs would not be)
        _predictions(job, {"thor": thor, "m2_only": [True, False, True, False], "thor2": [True, True, True, False]})
    t = build_table(collect(tmp_path))
    cols = list(t.columns)
    iv = dict(zip([label for label, _ in t.rows], t.intervals))
    assert iv["THOR"][cols.index("All")] == (0.5, 0.5)
    assert iv["THOR2"][cols.index("occlusion=1")] == (1.0, 1.0)      # objects 0, 2: right in both seeds
    assert iv["THOR"][cols.index("occlusion=1")] == (0.5, 0.5)
    lo, hi = iv["THOR2"][cols.index("All")]
    assert 0.25 <= lo < 0.75 < hi <= 1.0                              # around the mean 0.75
    lo, hi = iv["M2 only"][cols.index("same-shape groups")]          # objects 0 (right), 1 (wrong), 2 (right)
    assert 0.0 <= lo < 2 / 3 < hi <= 1.0 and iv["M2 only"][cols.index("shape:can")] == (lo, hi)
    assert build_table(collect(tmp_path)).intervals == t.intervals    # seeded: the same table twice
    md = to_markdown(t)
    assert "95 % bootstrap interval (%) pooled over seeds [1, 2]" in md and _row(md, "All", "[50.0, 50.0]")
    assert "[50.0, 50.0]" in to_latex(t)
    write_table(t, tmp_path / "out", plot=False)
    assert "THOR,All,0.500000,0.707107,2,0.500000,0.500000" in (tmp_path / "out" / "table.csv").read_text()


def test_no_pooled_interval_when_seeds_evaluated_other_objects_or_lack_predictions(tmp_path):
    a, b = _job(tmp_path, 0, 1), _job(tmp_path, 1, 2)
    _predictions(a, {"thor": [True] * 4, "m2_only": [True] * 4, "thor2": [True] * 4})
    t = build_table(collect(tmp_path))
    assert all(c is None for row in t.intervals for c in row)
    assert any("THOR: no pooled bootstrap interval (no 06_eval/predictions.csv" in f for f in t.footer)
    _predictions(b, {"thor": [True] * 3, "m2_only": [True] * 3, "thor2": [True] * 3}, classes=("can_blue",) * 3)
    t = build_table(collect(tmp_path))
    assert all(c is None for row in t.intervals for c in row)
    assert "THOR2: no pooled bootstrap interval (the seeds evaluated different objects)" in to_markdown(t)


def _uwis_acc(base: float) -> dict[str, float]:
    """Accuracy columns as thor2-run writes them for UW-IS-style scenes (environment x occlusion, ...)."""
    acc = {"All": base, "environment=lounge": base, "environment=warehouse": base, "occlusion=none": base,
           "category=food": base / 2}
    for i, (e, o) in enumerate((e, o) for e in ("lounge", "warehouse") for o in ("high", "low", "none")):
        acc[f"environment,occlusion={e},{o}"] = base + i / 100
    return acc


def test_table_ii_layout_leads_with_the_papers_rows_and_keeps_the_rest_narrow(tmp_path):
    for num, seed, b in ((0, 1, 0.5), (1, 2, 0.6)):
        acc = {m: _uwis_acc(b + k / 10) for k, m in enumerate(("thor", "m2_only", "thor2", "vit"))}
        _job(tmp_path, num, seed, accuracy=acc, experiment_notes=["demo: reduced data"],
             train={"convergence": {"n_models": 36, "n_not_converged": 1, "n_unknown": 0,
                                    "not_converged": [{"model": "m1/top/L6", "reasons": ["x"]}]}},
             library={"dir": f"/lib/seed{seed}"})
    for num, abl in enumerate(("fusion_mean", "fusion_product", "fusion_calibrated", "fusion_percentile"), 2):
        for k, seed in enumerate((1, 2)):
            acc = {m: _uwis_acc(0.4 + k / 10) for m in ("thor", "m2_only", "thor2", "vit")}
            _job(tmp_path, 10 * num + k, seed, ablation=abl, accuracy=acc)
    t = build_table(collect(tmp_path))
    v = paper_view(t)
    assert v is not None and v.title.startswith("Table II layout")
    # the paper's order: Warehouse before Lounge, none / low / high, then All; M2 only is not a column
    assert [label for label, _ in v.rows] == ["Warehouse None", "Warehouse Low", "Warehouse High", "Lounge None",
                                              "Lounge Low", "Lounge High", "All"]
    assert v.columns[:3] == ("THOR", "THOR2", "ViT") and not any(c.startswith("M2 only") for c in v.columns)
    assert dict(v.rows)["Warehouse None"][:2] == ("60.0 ± 7.1", "80.0 ± 7.1")   # warehouse,none = base + 0.05
    md = to_markdown(t)
    assert max(len(line) for line in md.splitlines()) <= 100       # 13 method columns, split over tables
    assert md.index("Table II layout") < md.index("Every method on every other condition")
    assert _row(md, "category: food", "27.5 ± 3.5", "32.5 ± 3.5")  # M2 only in the detail table
    assert "environment × occlusion" not in md.split("Every method on every other condition")[1].split("**")[1]
    assert "note demo: reduced data" in md
    assert "models of seed 1: 35 of 36 converged, 1 not_converged (m1/top/L6)" in md
    tex = to_latex(t)
    assert r"\multirow{3}{*}{Warehouse} & None & 60.0 $\pm$ 7.1" in tex and r"\multicolumn{2}{c|}{All}" in tex
    csv_text = write_table(t, tmp_path / "out")["csv"]
    long = Path(csv_text).read_text().splitlines()
    assert "M2 only,environment,occlusion=lounge,high" not in long  # csv quoting keeps the condition one field
    assert any(line.startswith('M2 only,"environment,occlusion=lounge,high",') for line in long)


def test_table_i_layout_for_ocid_cameras(tmp_path):
    for num, seed in ((0, 1), (1, 2)):
        acc = {m: {"All": 0.5 + num / 10, "camera=top": 0.4 + num / 10, "camera=bottom": 0.6 + num / 10}
               for m in ("thor", "m2_only", "thor2")}
        _job(tmp_path, num, seed, accuracy=acc, shape_groups={})
    t = build_table(collect(tmp_path))
    v = paper_view(t)
    assert v.title.startswith("Table I layout") and v.columns == ("Lower camera", "Upper camera")
    assert [label for label, _ in v.rows] == ["THOR", "THOR2"]
    assert dict(v.rows)["THOR2"] == ("65.0 ± 7.1", "45.0 ± 7.1")
    md = to_markdown(t)
    assert _row(md, "All", "55.0 ± 7.1", "55.0 ± 7.1", "55.0 ± 7.1")   # All and M2 only: the detail table


def test_mcnemar_per_seed_on_all_objects_and_the_same_shape_groups(tmp_path):
    groups = {"same_shape_groups": {"accuracy": 0.5, "n": 3, "correct": 1, "classes": ["can_blue", "can_red"]}}
    for num, seed in ((0, 1), (1, 2)):
        job = _job(tmp_path, num, seed, shape_groups={m: groups for m in ("thor", "m2_only", "thor2")})
        _predictions(job, {"thor": [False, False, True, False], "m2_only": [True, True, True, False],
                           "thor2": [True, True, True, True]})
    t = build_table(collect(tmp_path))
    tests = {(pair, subset): cells for pair, subset, cells in t.mcnemar}
    assert tests[("THOR vs THOR2", "all objects")][1] == (pytest.approx(0.25), 0, 3)       # 2 * 0.5^3
    assert tests[("THOR vs THOR2", "same-shape groups")][2] == (pytest.approx(0.5), 0, 2)
    assert tests[("M2 only vs THOR2", "all objects")][1] == (pytest.approx(1.0), 0, 1)
    md = to_markdown(t)
    assert _row(md, "THOR vs THOR2, all objects", "p=0.25 (0/3)", "p=0.25 (0/3)")
