"""THOR's two-set rule and the THOR2 fusion as batched arrays (spec §6.4-6.6, A17): truth tables."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from thor2exp.errors import ConfigError
from thor2exp.eval.decision import (PATHS, RETURN_CODES, DecisionPlan, code_index, decide_methods,
                                    family_decision, fuse_final, plan_from_views, predict_sets, two_set_rule,
                                    view_layers)
from thor2exp.eval.rules import RuleCodes, rule_matrix

CLASSES = ("a_cls", "b_cls", "c_cls")
# class 0 possible for code 4 only, class 1 for 11/21/31, class 2 never (like THOR's scissors [14])
RULES = rule_matrix(CLASSES, RuleCodes({"a_cls": (4,), "b_cls": (11, 21, 31), "c_cls": (14,)}, "test"))


def rule(pa, ca, pb, cb, code, has_b=True, possible=RULES):
    lab, prob, chosen, path = two_set_rule(np.array([pa]), np.array([ca]), np.array([pb]), np.array([cb]),
                                           np.array([has_b]), np.array([code]), possible)
    return int(lab[0]), float(prob[0]), int(chosen[0]), PATHS[int(path[0])]


@pytest.mark.parametrize("pa,ca,pb,cb,code,want", [
    # same label -> it (probability of the more confident set, tie to b)
    (0, 0.6, 0, 0.9, 4, (0, 0.9, 1, "agree")),
    (1, 0.7, 1, 0.7, 4, (1, 0.7, 1, "agree")),
    # exactly one possible -> that one, whatever the confidence
    (0, 0.3, 1, 0.9, 4, (0, 0.3, 0, "only_a_possible")),
    (1, 0.9, 0, 0.3, 4, (0, 0.3, 1, "only_b_possible")),
    (1, 0.2, 0, 0.8, 21, (1, 0.2, 0, "only_a_possible")),
    # both possible -> more confident; strict >, a tie goes to b
    # (class 0 possible for 4, class 1 for 11: no code makes both possible in RULES; use rules below)
    # neither possible -> more confident, tie to b
    (0, 0.8, 1, 0.4, 0, (0, 0.8, 0, "neither_possible")),
    (0, 0.4, 1, 0.8, 0, (1, 0.8, 1, "neither_possible")),
    (0, 0.5, 1, 0.5, 0, (1, 0.5, 1, "neither_possible")),
    # class 2 (code 14 in the table) is never possible; code 4 makes class 0 possible
    (2, 0.99, 0, 0.1, 4, (0, 0.1, 1, "only_b_possible")),
    # a code outside THOR's codes never makes anything possible
    (0, 0.5, 1, 0.6, 14, (1, 0.6, 1, "neither_possible")),
])
def test_two_set_rule_truth_table(pa, ca, pb, cb, code, want):
    assert rule(pa, ca, pb, cb, code) == want


def test_both_possible_confidence_and_tie():
    both = rule_matrix(CLASSES, RuleCodes({"a_cls": (4, 0), "b_cls": (4,), "c_cls": ()}, "t"))
    assert rule(0, 0.7, 1, 0.6, 4, possible=both) == (0, 0.7, 0, "both_possible")
    assert rule(0, 0.6, 1, 0.7, 4, possible=both) == (1, 0.7, 1, "both_possible")
    assert rule(0, 0.6, 1, 0.6, 4, possible=both) == (1, 0.6, 1, "both_possible")  # tie -> b


def test_one_set_and_confidence_only():
    assert rule(2, 0.3, -1, np.nan, 4, has_b=False) == (2, 0.3, 0, "single")
    assert rule(0, 0.3, 1, 0.9, 4, possible=None) == (1, 0.9, 1, "confidence")
    assert rule(0, 0.5, 1, 0.5, 4, possible=None) == (1, 0.5, 1, "confidence")  # tie -> b
    assert rule(0, 0.6, 1, 0.5, 4, possible=None) == (0, 0.6, 0, "confidence")


def test_code_index():
    assert code_index(np.array(RETURN_CODES)).tolist() == list(range(8))
    assert code_index(np.array([14, -3, 99, 1])).tolist() == [-1, -1, -1, -1]


def _probs(*rows):
    return np.array(rows, dtype=np.float32)


def test_fusion_final_tie_goes_to_m1():
    plan = DecisionPlan.from_arrays([[0, -1]] * 3, [7, 7, 7], [0, 0, 0])
    nan = [np.nan] * 3
    p1 = _probs([[0.6, 0.3, 0.1], nan], [[0.5, 0.5, 0.0], nan], [[0.2, 0.1, 0.7], nan])
    p2 = _probs([[0.1, 0.6, 0.3], nan], [[0.1, 0.9, 0.0], nan], [[0.3, 0.6, 0.1], nan])
    m1, m2 = family_decision(p1, plan, None), family_decision(p2, plan, None)
    md = fuse_final(m1, m2)
    assert md.label.tolist() == [0, 1, 2]      # tie 0.6 = 0.6 -> M1; 0.9 > 0.5 -> M2; 0.7 > 0.6 -> M1
    assert md.decided_by.tolist() == [0, 1, 0]
    assert m1.label[1] == 0                     # argmax tie -> the lower class index (Keras / numpy)


def test_fusion_per_set_and_mean():
    plan = DecisionPlan.from_arrays([[0, 1]], [7], [4])
    p1 = _probs([[0.7, 0.2, 0.1], [0.1, 0.5, 0.4]])
    p2 = _probs([[0.1, 0.7, 0.2], [0.0, 0.2, 0.8]])
    fams, meths = decide_methods({"m1": p1, "m2": p2}, plan, None, ["thor", "m2_only", "thor2"], "per_set")
    # per set: set a tie 0.7 / 0.7 -> M1 (label 0, 0.7); set b M2 0.8 > 0.5 -> label 2; rule: 0.8 > 0.7 -> b
    assert meths["thor2"].label.tolist() == [2] and meths["thor2"].decided_by.tolist() == [1]
    assert fams["fused"].source.tolist() == [[0, 1]]
    _, mm = decide_methods({"m1": p1, "m2": p2}, plan, None, ["thor2"], "mean")
    # mean: a = (0.4, 0.45, 0.15) -> 1 @ 0.45; b = (0.05, 0.35, 0.6) -> 2 @ 0.6 -> b
    assert mm["thor2"].label.tolist() == [2] and mm["thor2"].decided_by.tolist() == [-1]
    assert mm["thor2"].prob[0] == pytest.approx(0.6)
    with pytest.raises(ConfigError, match="need the families"):
        decide_methods({"m1": p1}, plan, None, ["thor2"])


class FakePredictor:
    """Probabilities fabricated from the descriptor rows: class = x[:, 0] (an int), probability = x[:, 1]."""

    class_names = CLASSES

    def __init__(self, missing=()):
        self.calls, self.missing = [], set(missing)

    def per_layer_dim(self, family):
        return 2

    def has(self, family, view_set, layers):
        return (family, view_set, layers) not in self.missing

    def predict(self, family, view_set, layers, x):
        self.calls.append((family, view_set, layers, len(x)))
        assert x.shape[1] == 2 * layers
        p = np.full((len(x), 3), 0.0, np.float32)
        cls = x[:, 0].astype(int)
        p[np.arange(len(x)), cls] = x[:, 1]
        rest = (1 - x[:, 1]) / 2
        for k in range(3):
            p[:, k] = np.where(cls == k, p[:, k], rest)
        return p


def test_predict_sets_groups_by_set_and_layer():
    plan = DecisionPlan.from_arrays([[0, 1], [0, -1], [2, -1], [0, 1]], [7, 3, 7, 7], [11, 0, 21, 11])
    x = np.tile(np.array([[1, 0.8]], np.float32), (4, 7))
    pr = FakePredictor(missing={("m1", "top", 7)})
    sp = predict_sets(pr, "m1", x, plan)
    assert sorted(pr.calls) == [("m1", "front", 3, 1), ("m1", "front", 7, 2), ("m1", "side", 7, 2)]
    assert sp.available.tolist() == [True, True, False, True]
    assert np.isnan(sp.probs[1, 1]).all() and np.isfinite(sp.probs[0]).all()


def test_one_forward_pass_per_family_set_and_layer_across_slots():
    """A (set, L) chosen as set a by some objects and as set b by others is one forward pass, and every result
    lands in its object's slot; the passes of both families go to predict_many together when it exists."""
    from thor2exp.eval.decision import predict_families

    # side/7 is slot 1 of rows 0, 3 and slot 0 of row 2; front/7 slot 0 of rows 0, 3, slot 1 of row 4
    plan = DecisionPlan.from_arrays([[0, 1], [2, -1], [1, 2], [0, 1], [2, 0]], [7, 7, 7, 7, 7],
                                    [11, 21, 12, 11, 4])
    rng = np.random.default_rng(0)
    x = np.zeros((5, 14), np.float32)
    x[:, 0] = rng.integers(0, 3, 5)
    x[:, 1] = rng.random(5) * 0.5 + 0.4
    pr = FakePredictor()
    sp = predict_sets(pr, "m1", x, plan)
    assert sorted(pr.calls) == [("m1", "front", 7, 3), ("m1", "side", 7, 3), ("m1", "top", 7, 3)]
    ref = FakePredictor().predict("m1", "front", 7, x)  # the fake's output depends only on the row
    for r in range(5):
        for slot in (0, 1):
            if plan.sets[r, slot] >= 0:
                np.testing.assert_array_equal(sp.probs[r, slot], ref[r])
            else:
                assert np.isnan(sp.probs[r, slot]).all()

    class Many(FakePredictor):
        def predict_many(self, requests):
            self.batches = [(f, vs, lay, len(xx)) for f, vs, lay, xx in requests]
            return [self.predict(*r) for r in requests]

    pm = Many()
    out = predict_families(pm, {"m1": x, "m2": x}, plan, ("m1", "m2"))
    assert len(pm.batches) == 6 and {b[0] for b in pm.batches} == {"m1", "m2"}
    np.testing.assert_array_equal(out["m1"].probs, sp.probs)
    np.testing.assert_array_equal(out["m2"].probs, sp.probs)
    # bounded groups of inputs (the evaluation's large batches): the same results
    import thor2exp.eval.decision as dec

    old, dec._MAX_REQUEST_BYTES = dec._MAX_REQUEST_BYTES, 1
    try:
        groups = []
        pm.predict_many = lambda reqs: groups.append(len(reqs)) or [pm.predict(*r) for r in reqs]
        small = predict_families(pm, {"m1": x, "m2": x}, plan, ("m1", "m2"))
    finally:
        dec._MAX_REQUEST_BYTES = old
    assert groups == [1] * 6
    np.testing.assert_array_equal(small["m1"].probs, sp.probs)


def test_view_layers_accessor_and_plan():
    old = SimpleNamespace(layers=7, model_sets=("front", "side"), return_code=11)
    new = SimpleNamespace(layers=3, model_sets=("top",), return_code=21)
    assert view_layers(old) == 7 and view_layers(new) == 3
    plan = plan_from_views([old, new], max_layers=5)
    assert plan.sets.tolist() == [[0, 1], [2, -1]] and plan.layers.tolist() == [5, 3]
    assert plan.return_code.tolist() == [11, 21]
