"""thor2-aggregate: mean ± std over seeds from a sweep's job folders; refuses incomparable runs; a failed or missing
seed is in the footer. Fabricated job folders (run_summary.json / .hydra/config.yaml, as thor2-run writes them)
and one real 2-seed smoke multirun (slow)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from thor2exp.aggregate import IncomparableRuns, build_table, collect, main, to_latex, to_markdown, write_table

ROOT = Path(__file__).resolve().parents[1]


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
    assert "| THOR | 70.0 ± 14.1 |" in md and "| THOR2 | 80.0 ± 14.1 |" in md
    assert r"\toprule" in to_latex(t) and r"70.0 $\pm$ 14.1" in to_latex(t)
    assert main([str(tmp_path)]) == 0
    assert "70.0 ± 14.1" in capsys.readouterr().out
    for f in ("table.md", "table.csv", "table.tex", "table.png"):
        assert (tmp_path / f).stat().st_size > 0
    assert "THOR,All,0.700000,0.141421,2" in (tmp_path / "table.csv").read_text()


def test_ablations_are_rows(tmp_path):
    _job(tmp_path, 0, 1, ablation="thor2")
    _job(tmp_path, 1, 1, ablation="fusion_per_set")
    _job(tmp_path, 2, 1, ablation="thor")
    labels = [label for label, _ in build_table(collect(tmp_path)).rows]
    assert labels == ["THOR", "THOR", "M2 only", "THOR2", "THOR [fusion_per_set]", "M2 only [fusion_per_set]",
                      "THOR2 [fusion_per_set]"]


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
    assert "| THOR2 |" in agg.stdout and "±" in agg.stdout and "seeds [1, 2]" in agg.stdout
    # the smoke experiment's minimal ViT stage gives its row and the footer's warning
    assert "| ViT |" in agg.stdout and "not the paper's pretrained ViT-B/16" in agg.stdout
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
    assert "| ViT | 40.0 ± 14.1 | 20.0 ± 7.1 |" in (tmp_path / "table.md").read_text()
    assert "ViT,All,0.400000,0.141421,2" in (tmp_path / "table.csv").read_text()
    assert r"ViT & 40.0 $\pm$ 14.1" in (tmp_path / "table.tex").read_text()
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
    assert "95 % bootstrap interval (%) pooled over seeds [1, 2]" in md and "| THOR | [50.0, 50.0] |" in md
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
