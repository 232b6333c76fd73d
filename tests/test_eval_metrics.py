"""Fabricated objects with known model outputs -> known accuracies, intervals, McNemar p-values, ECE; outputs."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import binomtest

from thor2exp.errors import ConfigError
from thor2exp.eval import metrics as M
from thor2exp.eval.evaluate import EvalParams, ObjectInfo, evaluate_arrays
from thor2exp.eval.outputs import format_table, write_outputs

CLASSES = ("can", "box", "ball")


class TablePredictor:
    """Per-object outputs fixed by the descriptor rows: x[:, 0] = the class M predicts, x[:, 1] = its probability
    (the rest spread evenly). M2 rows are separate arrays, so M1 and M2 can disagree."""

    class_names = CLASSES

    def __init__(self, missing=()):
        self.missing = set(missing)

    def per_layer_dim(self, family):
        return 2

    def has(self, family, view_set, layers):
        return (family, view_set, layers) not in self.missing

    def predict(self, family, view_set, layers, x):
        c = len(CLASSES)
        cls = x[:, 0].astype(int)
        p = np.repeat(((1 - x[:, 1]) / (c - 1))[:, None], c, axis=1).astype(np.float32)
        p[np.arange(len(x)), cls] = x[:, 1]
        return p


def view(sets=("front",), layers=7, code=0):
    return SimpleNamespace(model_sets=sets, layers=layers, return_code=code)


def fabricate(n_per_cell=10, seed=0):
    """Objects in 2 environments x 2 occlusions; M1 right on the first k of each cell, M2 on others."""
    rng = np.random.default_rng(seed)
    objs, x1, x2 = [], [], []
    for env in ("warehouse", "lounge"):
        for occ in ("none", "high"):
            for i in range(n_per_cell):
                y = int(rng.integers(0, 3))
                objs.append(ObjectInfo(f"{env}{occ}/{i:04d}", 1 + i % 3, CLASSES[y],
                                       {"environment": env, "occlusion": occ, "video": 1}, view()))
                m1_right = i < (8 if occ == "none" else 4)
                m2_right = i >= 2
                p1 = 0.9 if m1_right else 0.6
                p2 = 0.7
                x1.append([y if m1_right else (y + 1) % 3, p1] * 7)
                x2.append([y if m2_right else (y + 2) % 3, p2] * 7)
    return objs, {"m1": np.array(x1, np.float32), "m2": np.array(x2, np.float32)}


def test_known_metrics_intervals_and_mcnemar():
    objs, x = fabricate()
    res = evaluate_arrays(objs, TablePredictor(), x, EvalParams(seed=3), None, 7)
    doc = res.metrics
    thor = doc["methods"]["thor"]["accuracy"]
    assert thor["All"]["All"]["n"] == 40 and thor["All"]["All"]["correct"] == 24
    assert thor["All"]["All"]["accuracy"] == pytest.approx(0.6)
    assert thor["environment,occlusion"]["lounge,none"]["accuracy"] == pytest.approx(0.8)
    assert thor["environment,occlusion"]["warehouse,high"]["accuracy"] == pytest.approx(0.4)
    assert thor["occlusion"]["high"]["n"] == 20
    # M2: right on i >= 2 -> 8 / 10 per cell
    assert doc["methods"]["m2_only"]["accuracy"]["All"]["All"]["accuracy"] == pytest.approx(0.8)
    # THOR2 (final): M1 0.9 beats M2 0.7 where M1 is right; else M2 (0.7 > 0.6)
    # -> right unless (M1 wrong and M2 wrong): M1 wrong for i >= 8 / i >= 4, M2 wrong for i < 2: never both
    assert doc["methods"]["thor2"]["accuracy"]["All"]["All"]["accuracy"] == pytest.approx(1.0)
    # McNemar thor vs thor2: thor2 right wherever thor is, and on 16 more objects
    mc = doc["mcnemar"]["thor_vs_thor2"]
    assert (mc["a_only_correct"], mc["b_only_correct"]) == (0, 16)
    assert mc["p_value"] == pytest.approx(2 * 0.5 ** 16)
    # intervals: inside [0, 1], contain the estimate, seeded (same seed same interval), degenerate at 100 %
    lo, hi = thor["All"]["All"]["ci95"]
    assert 0.4 < lo < 0.6 < hi < 0.8
    assert doc["methods"]["thor2"]["accuracy"]["All"]["All"]["ci95"] == [1.0, 1.0]
    again = evaluate_arrays(objs, TablePredictor(), x, EvalParams(seed=3), None, 7).metrics
    assert again["methods"]["thor"]["accuracy"] == thor
    assert M.bootstrap_interval(517, 1001, [4, 0]) != M.bootstrap_interval(517, 1001, [5, 0])  # the seed acts
    assert M.bootstrap_interval(517, 1001, [4, 0]) == M.bootstrap_interval(517, 1001, [4, 0])
    # the confusion matrix sums to the evaluated count, its diagonal to the correct count
    for m in ("thor", "m2_only", "thor2"):
        cm = np.array(doc["methods"][m]["confusion"])
        assert cm.sum() == doc["counts"]["evaluated"] == 40
        assert np.trace(cm) == doc["methods"][m]["accuracy"]["All"]["All"]["correct"]
    # per class adds up
    assert sum(v["n"] for v in doc["methods"]["thor"]["per_class"].values()) == 40
    # ECE of M1: conf 0.9 on 24 right objects, 0.6 on 16 wrong ones -> (24·0.1 + 16·0.6) / 40
    assert doc["calibration"]["m1"]["ece"] == pytest.approx((24 * 0.1 + 16 * 0.6) / 40, abs=1e-6)
    assert doc["paths"]["m1"]["single"] == 40
    assert "thor " in format_table(doc) and "McNemar" in format_table(doc)


def test_bootstrap_matches_index_resampling():
    rng = np.random.default_rng(0)
    correct = rng.random(300) < 0.62
    k, n = int(correct.sum()), len(correct)
    ours = M.bootstrap_interval(k, n, [1], resamples=4000)
    idx = rng.integers(0, n, size=(4000, n))
    ref = np.quantile(correct[idx].mean(axis=1), [0.025, 0.975])
    assert ours[0] == pytest.approx(ref[0], abs=0.015) and ours[1] == pytest.approx(ref[1], abs=0.015)
    assert M.bootstrap_interval(0, 0, [1]) is None


@pytest.mark.parametrize("b,c", [(0, 5), (1, 9), (2, 2), (7, 3), (0, 0), (12, 30)])
def test_mcnemar_exact_p_values(b, c):
    a_ok = np.array([True] * b + [False] * c + [True] * 4 + [False] * 3)
    b_ok = np.array([False] * b + [True] * c + [True] * 4 + [False] * 3)
    r = M.mcnemar_exact(a_ok, b_ok)
    assert (r["a_only_correct"], r["b_only_correct"]) == (b, c)
    want = 1.0 if b + c == 0 else binomtest(b, b + c, 0.5).pvalue
    assert r["p_value"] == pytest.approx(want, rel=1e-12)
    if (b, c) == (1, 9):
        assert r["p_value"] == pytest.approx(22 / 1024)


def test_ece_agrees_with_torchmetrics():
    import torch
    from torchmetrics.functional.classification import binary_calibration_error

    rng = np.random.default_rng(1)
    p = rng.uniform(0.3, 1.0, 500)
    ok = rng.random(500) < p * 0.9
    ours = M.calibration(p, ok, 15)["ece"]
    theirs = float(binary_calibration_error(torch.tensor(p), torch.tensor(ok.astype(int)), n_bins=15))
    assert ours == pytest.approx(theirs, abs=1e-6)


def test_exclusions_no_model_unknown_class_and_strict():
    objs, x = fabricate(n_per_cell=3)
    objs[0] = ObjectInfo("x/0", 9, "unicorn", {"environment": "lounge", "occlusion": "none"}, view())
    objs[1] = ObjectInfo("x/1", 9, "can", objs[1].tags, view(("side", "top"), 3, 12))
    objs[2] = ObjectInfo("x/2", 9, "box", objs[2].tags, None)
    pr = TablePredictor(missing={("m2", "top", 3)})
    res = evaluate_arrays(objs, pr, x, EvalParams(), None, 7)
    c = res.metrics["counts"]
    assert c["excluded_by_reason"] == {"no_model": 1, "no_view_facts": 1, "unknown_class": 1}
    assert c["excluded_by_class"]["unknown_class"] == {"unicorn": 1}
    assert c["evaluated"] == len(objs) - 3
    with pytest.raises(ConfigError, match=r"\(m2, top, L3\)"):
        evaluate_arrays(objs, pr, x, EvalParams(strict=True), None, 7)
    # thor alone does not need M2
    res1 = evaluate_arrays(objs, pr, x, EvalParams(methods=("thor",), mcnemar=()), None, 7)
    assert res1.metrics["counts"]["excluded_by_reason"].get("no_model") is None


def test_outputs_byte_identical(tmp_path):
    objs, x = fabricate()
    files = ("predictions.csv", "metrics.json", "figures/confusion_thor2.png", "figures/reliability.png")
    for k in ("a", "b"):
        res = evaluate_arrays(objs, TablePredictor(), x, EvalParams(), None, 7)
        write_outputs(res, tmp_path / k)
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    lines = (tmp_path / "a" / "predictions.csv").read_text().splitlines()
    assert len(lines) == 41
    head = lines[0].split(",")
    for col in ("frame_id", "video", "instance_id", "true_class", "environment", "occlusion", "m1_sets",
                "m1_layers", "m1_a_label", "m1_a_prob", "m1_path", "m1_label", "m2_prob", "thor_label",
                "thor2_label", "thor2_decided_by"):
        assert col in head


def test_external_vit_method_is_scored_on_the_common_objects(tmp_path):
    """A method from outside the descriptor path (the ViT): its column, metrics and McNemar test; an object it
    cannot decide is excluded for every method and counted once by reason."""
    import csv

    from thor2exp.eval.evaluate import ExternalMethod

    objs, x = fabricate()
    n = len(objs)
    y = np.array([CLASSES.index(o.class_name) for o in objs])
    lab = y.copy()
    lab[::4] = (y[::4] + 1) % 3              # the ViT is wrong on every 4th object
    lab[5], lab[6] = -1, -1                  # and has no crop for two objects
    reason = [""] * n
    reason[5], reason[6] = "empty_mask", ""
    ext = ExternalMethod(lab, np.full(n, 0.5), tuple(reason), {"note": "a tiny ViT, not the paper's ViT-B/16"})
    params = EvalParams(seed=3, mcnemar=(("thor", "thor2"), ("vit", "thor2")))
    base = evaluate_arrays(objs, TablePredictor(), x, params, None, 7)
    res = evaluate_arrays(objs, TablePredictor(), x, params, None, 7, external={"vit": ext})
    doc = res.metrics
    assert list(doc["methods"]) == ["thor", "m2_only", "thor2", "vit"]
    assert doc["counts"]["evaluated"] == n - 2
    assert doc["counts"]["excluded_by_reason"] == {"vit:empty_mask": 1, "vit:no_prediction": 1}
    assert doc["counts"]["excluded_by_class"]["vit:empty_mask"] == {objs[5].class_name: 1}
    keep = np.setdiff1d(np.arange(n), [5, 6])
    vit_right = int((lab[keep] == y[keep]).sum())
    for m in doc["methods"]:  # every method on the same 38 objects
        assert doc["methods"][m]["accuracy"]["All"]["All"]["n"] == n - 2
        assert np.array(doc["methods"][m]["confusion"]).sum() == n - 2
    assert doc["methods"]["vit"]["accuracy"]["All"]["All"]["correct"] == vit_right
    assert doc["methods"]["vit"]["accuracy"]["All"]["All"]["ci95"] is not None
    thor_right = int((res.methods["thor"].label == res.y).sum())
    base_thor = base.metrics["methods"]["thor"]["accuracy"]["All"]["All"]
    m1_right_on_dropped = sum(int(base.methods["thor"].label[i] == base.y[i]) for i in (5, 6))
    assert thor_right == base_thor["correct"] - m1_right_on_dropped
    mc = doc["mcnemar"]["vit_vs_thor2"]
    assert mc["n"] == n - 2 and mc["a_only_correct"] == 0  # thor2 is right on every object here
    assert mc["b_only_correct"] == (n - 2) - vit_right
    assert doc["external"]["vit"]["note"].startswith("a tiny ViT")
    assert "vit_vs_thor2" not in base.metrics["mcnemar"]  # a pair with a method not evaluated is left out
    # ... and without the ViT the metrics are those of the default settings, unchanged
    assert base.metrics == evaluate_arrays(objs, TablePredictor(), x, EvalParams(seed=3), None, 7).metrics
    assert "note vit: a tiny ViT" in format_table(doc)
    write_outputs(res, tmp_path, figures=False)
    rows = list(csv.DictReader((tmp_path / "predictions.csv").read_text().splitlines()))
    ev = [r for r in rows if r["status"] == "evaluated"]
    assert len(ev) == n - 2 and {r["vit_decided_by"] for r in ev} == {"vit"}
    assert [r["vit_label"] for r in ev] == [CLASSES[int(v)] for v in lab[keep]]
    assert sorted(r["status"] for r in rows if r["status"] != "evaluated") == ["vit:empty_mask",
                                                                               "vit:no_prediction"]
    with pytest.raises(ConfigError, match="predictions for"):
        evaluate_arrays(objs, TablePredictor(), x, params, None, 7,
                        external={"vit": ExternalMethod(lab[:3], np.ones(3), ("",) * 3)})


def test_scene_figures_show_thor2_not_the_appended_vit():
    from thor2exp.eval.outputs import default_scene_method

    assert default_scene_method(["thor", "m2_only", "thor2", "vit"]) == "thor2"
    assert default_scene_method(["thor", "m2_only", "vit"]) == "m2_only"
    assert default_scene_method(["vit"]) == "vit"
