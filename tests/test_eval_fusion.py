"""The fusion rules (issue 22) on hand-made probability arrays with known answers, the temperature fit, the
percentile rank, the fusion diagnostics of metrics.json, and the rule that no fusion looks at the test labels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from thor2exp.errors import ConfigError
from thor2exp.eval.decision import FUSIONS, DecisionPlan, decide_methods, family_decision, fuse_percentile
from thor2exp.eval.evaluate import EvalParams, ObjectInfo, evaluate_arrays
from thor2exp.eval.fusion import (LOG_P_FLOOR, FusionFit, fit_temperature, nll, percentile_rank, product_probs,
                                  temper)
from thor2exp.eval.outputs import format_table, prediction_rows, write_outputs

from test_eval_metrics import CLASSES, TablePredictor, fabricate, view

NAN3 = [np.nan] * 3


def _p(*rows):
    return np.array(rows, dtype=np.float32)


def _one_set(n):
    return DecisionPlan.from_arrays([[0, -1]] * n, [7] * n, [0] * n)


def test_product_is_the_renormalised_product_then_the_rule_step():
    assert product_probs(_p([0.6, 0.3, 0.1]), _p([0.2, 0.5, 0.3]))[0] == pytest.approx([0.4, 0.5, 0.1], abs=1e-6)
    # an underflowed 0 is clipped at the smallest float32, so two confident, opposite models tie (-> lower index)
    p = product_probs(_p([1.0, 0.0, 0.0]), _p([0.0, 1.0, 0.0]))[0]
    assert p == pytest.approx([0.5, 0.5, 0.0], abs=1e-6) and math.log(LOG_P_FLOOR) == pytest.approx(-87.336, abs=1e-3)
    assert np.isnan(product_probs(_p(NAN3), _p([0.2, 0.5, 0.3]))).all()  # no second set stays no second set
    # two sets: a = (0.6, 0.3, 0.1) x (0.2, 0.5, 0.3) -> class 1 @ 0.5; b = (0.1, 0.1, 0.8) x (0.5, 0.3, 0.2)
    # -> (0.05, 0.03, 0.16) / 0.24 -> class 2 @ 0.667; neither rule-possible (no rules) -> the more confident: b
    plan = DecisionPlan.from_arrays([[0, 1]], [7], [4])
    p1 = _p([[0.6, 0.3, 0.1], [0.1, 0.1, 0.8]])
    p2 = _p([[0.2, 0.5, 0.3], [0.5, 0.3, 0.2]])
    fams, meths = decide_methods({"m1": p1, "m2": p2}, plan, None, ["thor", "m2_only", "thor2"], "product")
    assert meths["thor2"].label.tolist() == [2] and meths["thor2"].prob[0] == pytest.approx(2 / 3, abs=1e-6)
    assert meths["thor2"].decided_by.tolist() == [-1]
    assert fams["fused"].set_label.tolist() == [[1, 2]]
    # the paper's rule on the same arrays: M1 b 0.8 vs M2 a 0.5 -> M1, class 2 as well, but by M1 alone
    _, paper = decide_methods({"m1": p1, "m2": p2}, plan, None, ["thor2"], "final")
    assert paper["thor2"].label.tolist() == [2] and paper["thor2"].decided_by.tolist() == [0]


def test_product_differs_from_max_where_two_moderate_votes_beat_one_confident():
    plan = _one_set(1)
    p1 = _p([[0.50, 0.45, 0.05], NAN3])
    p2 = _p([[0.40, 0.05, 0.55], NAN3])
    _, final = decide_methods({"m1": p1, "m2": p2}, plan, None, ["thor2"], "final")
    _, prod = decide_methods({"m1": p1, "m2": p2}, plan, None, ["thor2"], "product")
    # max: M2 0.55 -> class 2; product: (0.20, 0.0225, 0.0275) -> class 0, which both models rank high
    assert final["thor2"].label.tolist() == [2] and prod["thor2"].label.tolist() == [0]


def test_temper_is_temperature_scaling_of_the_logits():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(50, 6)) * 3
    p = np.exp(z - z.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    for t in (0.5, 1.0, 2.0, 7.0):
        want = np.exp(z / t - (z / t).max(1, keepdims=True))
        want /= want.sum(1, keepdims=True)
        np.testing.assert_allclose(temper(p, t), want, rtol=1e-5, atol=1e-7)
    assert temper(_p([0.7, 0.2, 0.1]), 2.0)[0] == pytest.approx(
        np.sqrt([0.7, 0.2, 0.1]) / np.sqrt([0.7, 0.2, 0.1]).sum(), abs=1e-6)
    with pytest.raises(ConfigError, match="temperature"):
        temper(p, 0.0)


def test_fit_temperature_recovers_a_known_temperature_and_is_deterministic():
    rng = np.random.default_rng(1)
    z = rng.normal(size=(20000, 5)) * 2.5
    true_t = 2.0  # labels drawn from softmax(z / 2): a model reporting softmax(z) is over-confident by T = 2
    q = np.exp(z / true_t)
    q /= q.sum(1, keepdims=True)
    y = (rng.random((len(z), 1)) > np.cumsum(q, axis=1)).sum(1)
    logp = z - np.log(np.exp(z).sum(1, keepdims=True))
    fit = fit_temperature(logp, y)
    assert fit["temperature"] == pytest.approx(true_t, rel=0.05)
    assert fit["nll_after"] < fit["nll_before"] and not fit["at_bound"] and fit["n"] == 20000
    assert fit_temperature(logp, y) == fit
    assert nll(logp, y, fit["temperature"]) == pytest.approx(fit["nll_after"])
    # a perfect, saturated validation set: sharpening never hurts, the optimum is the lower bound
    perfect = fit_temperature(np.log(np.array([[0.9, 0.05, 0.05]] * 10)), np.zeros(10, int))
    assert perfect["at_bound"] and perfect["temperature"] == pytest.approx(0.01, rel=1e-3)
    with pytest.raises(ConfigError, match="validation row"):
        fit_temperature(np.zeros((0, 3)), np.zeros(0, int))


def test_percentile_rank_counts_ties_half():
    ref = np.array([0.3, 0.4, 0.5, 0.6], np.float32)
    got = percentile_rank(ref, np.array([0.2, 0.3, 0.55, 0.6, 0.9, np.nan], np.float32))
    assert got[:5].tolist() == pytest.approx([0.0, 0.125, 0.75, 0.875, 1.0])
    assert np.isnan(got[5])
    assert percentile_rank(np.ones(8, np.float32), np.array([1.0], np.float32)).tolist() == [0.5]
    with pytest.raises(ConfigError, match="empty"):
        percentile_rank(np.zeros(0), np.array([0.5]))


def _fit(t1=1.0, t2=1.0, c1=(0.3, 0.4, 0.5, 0.6), c2=(0.99, 0.999, 1.0, 1.0)):
    return FusionFit({"m1": t1, "m2": t2}, {"m1": np.array(c1), "m2": np.array(c2)}, {"source": "test"})


def test_calibrated_flips_an_overconfident_family():
    plan = _one_set(2)
    p1 = _p([[0.8, 0.1, 0.1], NAN3], [[0.1, 0.8, 0.1], NAN3])
    p2 = _p([[0.05, 0.9, 0.05], NAN3], [[0.05, 0.05, 0.9], NAN3])
    _, paper = decide_methods({"m1": p1, "m2": p2}, plan, None, ["thor2"], "final")
    assert paper["thor2"].label.tolist() == [1, 2] and paper["thor2"].decided_by.tolist() == [1, 1]  # 0.9 > 0.8
    # M2 tempered with T = 3: 0.9 -> 0.9^(1/3) / (0.9^(1/3) + 2 * 0.05^(1/3)) = 0.567 < 0.8: M1 decides
    fams, cal = decide_methods({"m1": p1, "m2": p2}, plan, None, ["thor", "m2_only", "thor2"], "calibrated",
                               _fit(t2=3.0))
    want = 0.9 ** (1 / 3) / (0.9 ** (1 / 3) + 2 * 0.05 ** (1 / 3))
    assert fams["m2_calibrated"].prob == pytest.approx([want, want], abs=1e-6)
    assert cal["thor2"].label.tolist() == [0, 1] and cal["thor2"].decided_by.tolist() == [0, 0]
    assert cal["thor2"].prob == pytest.approx([0.8, 0.8], abs=1e-6)
    # the uncalibrated family decisions (THOR, M2 only) are the paper's
    assert fams["m2"].prob == pytest.approx([0.9, 0.9], abs=1e-6)
    # T = 1 for both: exactly the paper's rule
    _, same = decide_methods({"m1": p1, "m2": p2}, plan, None, ["thor2"], "calibrated", _fit())
    assert same["thor2"].label.tolist() == paper["thor2"].label.tolist()


def test_percentile_uses_each_familys_validation_confidences():
    plan = _one_set(3)
    p1 = _p([[0.55, 0.4, 0.05], NAN3], [[0.35, 0.6, 0.05], NAN3], [[0.2, 0.2, 0.6], NAN3])
    p2 = _p([[0.0005, 0.999, 0.0005], NAN3], [[0.0, 0.0, 1.0], NAN3], [[0.0, 1.0, 0.0], NAN3])
    m1, m2 = family_decision(p1, plan, None), family_decision(p2, plan, None)
    md = fuse_percentile(m1, m2, _fit())
    # M1 0.55 -> 3/4 = 0.75 beats M2 0.999 -> (1 + 0.5) / 4 = 0.375; M1 0.6 -> 0.875 beats M2 1.0 -> 0.75;
    # M1 0.6 again (object 3) beats M2 1.0
    assert md.label.tolist() == [0, 1, 2] and md.decided_by.tolist() == [0, 0, 0]
    assert md.prob == pytest.approx([0.55, 0.6, 0.6], abs=1e-6)  # the chosen family's own probability
    # a tie of percentiles goes to M1; a higher M2 percentile to M2
    tie = fuse_percentile(m1, m2, _fit(c1=(0.55, 0.6, 0.6, 0.6), c2=(0.999, 1.0, 1.0, 1.0)))
    # M1 0.55 -> 0.125, M2 0.999 -> 0.125 (tie, M1); M1 0.6 -> 0.625, M2 1.0 -> 0.625 (tie, M1)
    assert tie.decided_by.tolist() == [0, 0, 0]
    high = fuse_percentile(m1, m2, _fit(c2=(0.5, 0.6, 0.7, 0.8)))
    assert high.decided_by.tolist() == [1, 1, 1] and high.label.tolist() == [1, 2, 1]


def test_fitted_rules_need_a_fit_and_every_fusion_is_a_config_choice():
    plan = _one_set(1)
    p = _p([[0.5, 0.3, 0.2], NAN3])
    for fusion in ("calibrated", "percentile"):
        with pytest.raises(ConfigError, match="validation fit"):
            decide_methods({"m1": p, "m2": p}, plan, None, ["thor2"], fusion)
        decide_methods({"m1": p}, plan, None, ["thor"], fusion)  # THOR alone needs no fit
    for fusion in FUSIONS:
        EvalParams(fusion=fusion)
    with pytest.raises(ConfigError, match="eval.fusion"):
        EvalParams(fusion="products")


def test_fusion_diagnostics_known_values(tmp_path):
    objs, x = fabricate()  # M1 right on i < 8 (occlusion none) / i < 4 (high); M2 right on i >= 2
    res = evaluate_arrays(objs, TablePredictor(), x, EvalParams(), None, 7)
    fu = res.metrics["fusion"]
    ag = fu["agreement"]["All"]["All"]
    # per environment: none -> both 6, only M1 2, only M2 2; high -> both 2, only M1 2, only M2 6
    assert (ag["both_right"], ag["only_m1"], ag["only_m2"], ag["neither"], ag["n"]) == (16, 8, 16, 0, 40)
    assert fu["oracle"]["All"]["All"] == {"accuracy": 1.0, "n": 40, "correct": 40}
    assert fu["agreement"]["occlusion"]["high"]["only_m2"] == 12
    assert fu["oracle"]["environment,occlusion"]["lounge,high"]["correct"] == 10
    # THOR2 (final): M1 (0.9 when right) beats M2 (0.7) on its 24 right objects, M2 (0.7 > 0.6) decides the rest
    assert fu["decided_by"]["thor2"] == {"m1": 24, "m2": 16, "m1+m2": 0}
    assert fu["decided_by"]["thor"] == {"m1": 40, "m2": 0, "m1+m2": 0}
    h1 = fu["confidence"]["m1"]
    assert sum(h1["right"]) == 24 and sum(h1["wrong"]) == 16 and len(h1["edges"]) == len(h1["right"]) + 1
    assert h1["median_right"] == pytest.approx(0.9) and h1["median_wrong"] == pytest.approx(0.6)
    assert fu["confidence"]["m2"]["median"] == pytest.approx(0.7) and fu["rule"] == "final"
    # the existing metrics fields are unchanged next to the new block
    assert res.metrics["methods"]["thor2"]["decided_by_m2"] == 16
    text = format_table(res.metrics)
    assert "thor2 decided by M1 24, M2 16 (of 40)" in text and "oracle (M1 or M2 right" in text
    assert "100.00 %" in text and "only M2 16" in text
    paths = write_outputs(res, tmp_path)
    assert (tmp_path / "figures" / "fusion.png").is_file() and paths["fusion"].endswith("fusion.png")
    # M1 alone: histograms and decided_by, no oracle (it needs both families)
    only = evaluate_arrays(objs, TablePredictor(), x, EvalParams(methods=("thor",), mcnemar=()), None, 7).metrics
    assert set(only["fusion"]["confidence"]) == {"m1"} and "oracle" not in only["fusion"]


def _shuffled(objs, seed):
    """The same objects with their ground-truth classes permuted among them (a shuffled test set)."""
    rng = np.random.default_rng(seed)
    names = [o.class_name for o in objs]
    perm = rng.permutation(len(objs))
    return [ObjectInfo(o.frame_id, o.instance_id, names[int(j)], o.tags, o.view) for o, j in zip(objs, perm)]


@pytest.mark.parametrize("fusion", FUSIONS)
def test_no_fusion_rule_looks_at_the_test_labels(fusion):
    """Every rule's decisions (labels, probabilities, who decided) are unchanged when the ground truth of the
    evaluated objects is shuffled; only the scores change (and the oracle, which by definition looks at them)."""
    objs, x = fabricate(n_per_cell=12, seed=5)
    rng = np.random.default_rng(7)
    x["m1"][:, 1::2] = rng.uniform(0.34, 0.99, size=(len(objs), 1))  # varied confidences, the same in every layer
    x["m2"][:, 1::2] = rng.uniform(0.34, 0.99, size=(len(objs), 1))
    fit = _fit(t1=0.7, t2=2.5, c1=rng.uniform(0.3, 0.9, 50), c2=rng.uniform(0.8, 1.0, 50))
    params = EvalParams(fusion=fusion, bootstrap_resamples=50)
    a = evaluate_arrays(objs, TablePredictor(), x, params, None, 7, fit=fit)
    shuffled = _shuffled(objs, 11)
    assert [o.class_name for o in shuffled] != [o.class_name for o in objs]
    b = evaluate_arrays(shuffled, TablePredictor(), x, params, None, 7, fit=fit)
    for m in ("thor", "m2_only", "thor2"):
        np.testing.assert_array_equal(a.methods[m].label, b.methods[m].label)
        np.testing.assert_array_equal(a.methods[m].prob, b.methods[m].prob)
        np.testing.assert_array_equal(a.methods[m].decided_by, b.methods[m].decided_by)
    col = lambda res: [r[prediction_rows(res)[0].index("thor2_label")] for r in prediction_rows(res)[1]]
    assert col(a) == col(b)
    # the test can fail: the scores and the oracle do see the labels
    acc = lambda res: res.metrics["methods"]["thor2"]["accuracy"]["All"]["All"]["correct"]
    assert acc(a) != acc(b)
    assert a.metrics["fusion"]["oracle"] != b.metrics["fusion"]["oracle"]
    if fusion in ("calibrated", "percentile"):
        assert a.metrics["fusion"]["fit"]["temperature"] == {"m1": 0.7, "m2": 2.5}
