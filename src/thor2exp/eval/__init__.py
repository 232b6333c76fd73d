"""The ensemble evaluation module (docs/eval.md): THOR's decision and the THOR2 fusion as batched array functions
(:mod:`.decision`), rule codes as data (:mod:`.rules`), metrics (:mod:`.metrics`), one evaluation over many
objects (:mod:`.evaluate`), the run folder's files (:mod:`.outputs`), the ModelLibrary adapter (:mod:`.library`),
the LightningModule (:mod:`.module`) and the ``thor2-eval`` app (:mod:`.app`)."""

from .decision import (FAMILIES, FUSIONS, METHODS, PATHS, RETURN_CODES, VIEW_SETS, DecisionPlan, FamilyDecision,
                       MethodDecision, Predictor, decide_methods, family_decision, fuse_final, fuse_sets,
                       plan_from_views, predict_families, predict_sets, two_set_rule, view_layers)
from .evaluate import EvalParams, EvalResult, ObjectInfo, evaluate_arrays, finish_evaluation, plan_evaluation, predict_batch
from .rules import RuleCodes, derive_codes, load_table, resolve_rules, rule_matrix

__all__ = ["FAMILIES", "FUSIONS", "METHODS", "PATHS", "RETURN_CODES", "VIEW_SETS", "DecisionPlan", "FamilyDecision",
           "MethodDecision", "Predictor", "decide_methods", "family_decision", "fuse_final", "fuse_sets",
           "plan_from_views", "predict_families", "predict_sets", "two_set_rule", "view_layers", "EvalParams",
           "EvalResult", "ObjectInfo",
           "evaluate_arrays", "finish_evaluation", "plan_evaluation", "predict_batch", "RuleCodes", "derive_codes",
           "load_table", "resolve_rules", "rule_matrix"]
