"""thor2-fusion-study: fabricated evaluation folders with known correctness -> known accuracies, McNemar p-values,
oracle and refusals; and, end to end as subprocesses (slow), the smoke experiment's library re-decided by every
fusion rule with no retraining. The default suite's subprocess test of the study (a thor2-eval sweep of rules on
one trained library) is in tests/test_eval_app.py, which holds that library's fixture."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from thor2exp.experiments.fusion_study import (RULE_NAMES, StudyError, build_study, collect_runs, main, to_csv,
                                              write_study)

ROOT = Path(__file__).resolve().parents[1]
TRUTH = ["a", "a", "b", "b", "c", "c", "a", "b", "c", "a"]
HEAD = ["frame_id", "video", "instance_id", "true_class", "status", "environment", "light", "occlusion", "category",
        "camera", "m1_label", "m2_label", "thor_label", "m2_only_label", "thor2_label", "thor2_decided_by"]


def _lab(i, right):
    return TRUTH[i] if right else ("c" if TRUTH[i] != "c" else "a")


def write_run(root: Path, job: str, seed: int, rule: str, thor2_right, m1_right, m2_right, *, library="lib",
              reused=("05_train",), experiment="smoke"):
    ev = root / job / "06_eval"
    ev.mkdir(parents=True)
    rows = []
    for i in range(len(TRUTH)):
        rows.append({"frame_id": f"f{i // 2}", "video": "1", "instance_id": str(1 + i % 2), "true_class": TRUTH[i],
                     "status": "evaluated", "environment": "lounge", "light": "1",
                     "occlusion": "1" if i < 5 else "2", "category": "kitchen", "camera": "",
                     "m1_label": _lab(i, i in m1_right), "m2_label": _lab(i, i in m2_right),
                     "thor_label": _lab(i, i in m1_right), "m2_only_label": _lab(i, i in m2_right),
                     "thor2_label": _lab(i, i in thor2_right), "thor2_decided_by": "m2" if i % 2 else "m1"})
    rows.append(dict({k: "" for k in HEAD}, frame_id="f9", instance_id="5", true_class="a", status="too_few_points"))
    with open(ev / "predictions.csv", "w", newline="") as f:
        w = csv.DictWriter(f, HEAD, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    (ev / "metrics.json").write_text(json.dumps({"class_names": ["a", "b", "c"], "library": f"{library}/seed{seed}",
                                                 "settings": {"fusion": rule},
                                                 "methods": {"thor": {}, "m2_only": {}, "thor2": {}}}))
    shape = {"shape:ab": {"classes": ["a", "b"]}, "same_shape_groups": {"classes": ["a", "b"]}}
    (root / job / "run_summary.json").write_text(json.dumps({
        "seed": seed, "experiment": experiment, "ablation": rule, "stages_reused": list(reused),
        "shape_groups": {"thor2": shape}}))


M1, M2 = set(range(3)), set(range(3, 9))  # oracle: objects 0..8 (9 of 10)


def fabricate(root: Path):
    write_run(root, "0", 1, "final", set(range(6)), M1, M2)
    write_run(root, "1", 1, "product", set(range(9)), M1, M2)
    write_run(root, "2", 2, "final", set(range(5)), M1, M2)
    write_run(root, "3", 2, "product", set(range(7)), M1, M2)
    return root


def test_known_accuracies_mcnemar_and_oracle(tmp_path):
    study = build_study(collect_runs(fabricate(tmp_path / "sweep")))
    paper, prod = RULE_NAMES["final"], RULE_NAMES["product"]
    assert study.replicates == ("seed 1", "seed 2") and study.baseline == paper
    assert list(study.correct) == [paper, prod, "THOR (M1 only)", "M2 only", "oracle (either right)"]
    acc = lambda lab, col: [float(np.mean(study.correct[lab][col][r])) for r in study.replicates]
    assert acc(paper, "All") == [0.6, 0.5] and acc(prod, "All") == [0.9, 0.7]
    assert acc("oracle (either right)", "All") == [0.9, 0.9]
    assert acc("M2 only", "occlusion=1") == [0.4, 0.4] and acc("THOR (M1 only)", "occlusion=2") == [0.0, 0.0]
    # same-shape groups {a, b}: objects 0, 1, 2, 3, 6, 7, 9; the paper's rule is right on 0-3 (seed 1: + none)
    assert acc(paper, "same-shape groups") == [4 / 7, 4 / 7] and "shape:ab" in study.columns
    assert study.decided_m2[paper] == {"seed 1": 0.5, "seed 2": 0.5}
    text = (lambda p: p.read_text())(Path(write_study(study, tmp_path / "out")["markdown"]))
    assert "| max (paper) | 55.0 ± 7.1 | 57.1 ± 0.0 | 50 % | — | — |" in text
    # McNemar vs the paper's rule, pooled over the seeds: 5 objects only product got right, none the other way
    assert f"| product | 80.0 ± 14.1 | 78.6 ± 10.1 | 50 % | {2 * 0.5 ** 5:.3g} (5/0) | 0.25 (3/0) |" in text
    assert "| oracle (either right) | 90.0 ± 0.0 |" in text
    assert "| product | 0.25 (3/0) | 0.5 (2/0) |" in text  # per seed on All
    assert "| occlusion=1 | occlusion=2 |" in text and max(len(ln) for ln in text.splitlines()) <= 110
    rows = list(csv.DictReader(to_csv(study).splitlines()))
    mean = [r for r in rows if r["row"] == prod and r["column"] == "All" and r["replicate"] == "mean"][0]
    assert float(mean["accuracy"]) == pytest.approx(0.8) and float(mean["mcnemar_p"]) == pytest.approx(0.0625)
    assert mean["mcnemar_row_only_correct"] == "5" and mean["n"] == "20"
    assert (tmp_path / "out" / "fusion_study.png").is_file()
    assert "05_train reused in 4 of 4 rule runs" in text


def test_refusals(tmp_path, capsys):
    sweep = fabricate(tmp_path / "dup")
    write_run(sweep, "4", 1, "product", set(range(9)), M1, M2)
    with pytest.raises(StudyError, match="seed 1, rule product: two evaluations"):
        build_study(collect_runs(sweep))
    sweep = fabricate(tmp_path / "lib")
    write_run(sweep, "4", 3, "final", set(), M1, M2)
    write_run(sweep, "5", 3, "product", set(), M1, M2, library="other")
    with pytest.raises(StudyError, match="every rule must re-decide the same library"):
        build_study(collect_runs(sweep))
    sweep = fabricate(tmp_path / "nofinal")
    write_run(sweep, "4", 3, "product", set(), M1, M2)
    with pytest.raises(StudyError, match="seed 3: no evaluation with the paper's rule"):
        build_study(collect_runs(sweep))
    sweep = fabricate(tmp_path / "trained")
    write_run(sweep, "4", 3, "final", set(), M1, M2, reused=())
    assert "trained in" in " ".join(build_study(collect_runs(sweep)).footer)
    with pytest.raises(StudyError, match="1 run\\(s\\) trained their library"):
        build_study(collect_runs(sweep), require_reused=True)
    sweep = fabricate(tmp_path / "exp")
    write_run(sweep, "4", 3, "final", set(), M1, M2, experiment="demo")
    with pytest.raises(StudyError, match="experiment differs"):
        build_study(collect_runs(sweep))
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty")]) == 2
    assert "no evaluation folders" in capsys.readouterr().err


ALL_RULES = "thor2,fusion_product,fusion_calibrated,fusion_percentile,fusion_mean,fusion_per_set"


@pytest.mark.slow
@pytest.mark.parametrize("rules", [
    "thor2,fusion_calibrated",  # ~80 s on a loaded 2-core machine
    ALL_RULES,  # ~130 s
])
def test_smoke_library_redecided_by_every_rule_without_retraining(tmp_path, rules):
    """The study as a user runs it (docs/experiments.md): the experiment once, then one thor2-run sweep over the
    fusion ablations (every job reuses the library; only the evaluation runs), then thor2-fusion-study
    --require-reused; all as subprocesses."""
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               THOR2EXP_OUTPUTS=str(tmp_path / "out"), OMP_NUM_THREADS="1")
    base = ["experiment=smoke", "vit.enabled=false", f"data_root={tmp_path / 'data'}",
            f"cache_dir={tmp_path / 'cache'}", "progress=false"]
    run = [sys.executable, "-c", "from thor2exp.cli import run; run()"]
    study = [sys.executable, "-c", "from thor2exp.cli import fusion_study; fusion_study()"]
    from hydra import compose, initialize_config_dir

    from thor2exp.experiments.pipeline import run_pipeline

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        first = run_pipeline(compose("run", overrides=base), tmp_path / "first")  # trains the library
    assert first["stages_reused"] == []
    sweep = tmp_path / "sweep"
    p = subprocess.run([*run, "-m", *base, f"ablation={rules}", f"hydra.sweep.dir={sweep}"], env=env, cwd=tmp_path,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    summaries = [json.loads(f.read_text()) for f in sorted(sweep.glob("*/run_summary.json"))]
    n = len(rules.split(","))
    assert len(summaries) == n and all("05_train" in s["stages_reused"] for s in summaries)
    assert [s["stages_reused"] for s in summaries if s["ablation"] == "thor2"] == [["05_train", "06_eval"]]
    assert sorted(s["ablation"] for s in summaries) == sorted(rules.split(","))
    assert len({s["library"]["dir"] for s in summaries}) == 1
    q = subprocess.run([*study, str(sweep), "--require-reused"], env=env, cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert q.returncode == 0, q.stderr[-3000:]
    assert f"05_train reused in {n} of {n} rule runs (no rule run trained anything)" in q.stdout
    for rule, lab in RULE_NAMES.items():
        assert (f"| {lab.replace('THOR2 ', '')} |" in q.stdout) == (rule == "final" or f"fusion_{rule}" in rules)
    assert "oracle (either right)" in q.stdout and "validation fit: m1 T = " in q.stdout
    assert {p.name for p in sweep.iterdir()} >= {"fusion_study.md", "fusion_study.csv", "fusion_study.png"}
    cal = [s for s in summaries if s["ablation"] == "fusion_calibrated"][0]
    doc = json.loads((Path(cal["eval"]["dir"]) / "metrics.json").read_text())
    assert doc["fusion"]["fit"]["views_root"] == str(tmp_path / "data" / "views")
    # the first run trained the library: the study of its folder alone refuses with --require-reused
    shutil.copytree(tmp_path / "first", tmp_path / "only_first" / "0")
    q = subprocess.run([*study, str(tmp_path / "only_first"), "--require-reused"], env=env, cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert q.returncode == 2 and "trained their library" in q.stderr
