"""One evaluation over many objects: exclusions, the plan, the per-set predictions, the decisions and the metrics.

Three steps, so that the descriptors can stream in batches (a DataModule, a LightningModule) while the decision
runs once over every object:

1. :func:`plan_evaluation` (records -> which objects are evaluated, their :class:`DecisionPlan`, true labels);
2. :func:`predict_batch` per batch of X_Lmax rows (any order; rows are positions in the plan);
3. :func:`finish_evaluation` (the decisions of every method, exclusions ``no_model``, the metrics).

Methods decided outside the descriptor path (the RGB-D ViT baseline, ``vit``) join at step 3 as
:class:`ExternalMethod`: a label / probability per input object, or no prediction with a reason. Every method is
then scored on the **common evaluated set**: an object that one method cannot decide (no descriptor model, no ViT
crop) is excluded for all of them and counted once, under the first reason (descriptor reasons first, then
``<method>:<reason>``, e.g. ``vit:empty_mask``), so that the accuracies, intervals and McNemar tests of all methods
are over the same objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import ConfigError
from . import metrics as M
from .decision import (FAMILIES, FUSIONS, METHODS, DecisionPlan, FamilyDecision, MethodDecision, Predictor,
                       decide_methods, plan_from_views, predict_families)
from .fusion import FusionFit

__all__ = ["EvalParams", "ObjectInfo", "EvalPlan", "EvalResult", "ExternalMethod", "EXTERNAL_METHODS", "plan_views",
           "plan_evaluation", "predict_batch",
           "finish_evaluation", "evaluate_arrays", "LAYER_SOURCES", "fit_record", "CLASS_POLICIES"]

LAYER_SOURCES = ("view", "max")
#: ``eval.classes``: how a dataset object of a class the library lacks is treated (:class:`EvalParams`)
CLASS_POLICIES = ("library", "subset")
#: methods that come from outside the descriptor path (:class:`ExternalMethod`); they may appear in ``eval.mcnemar``
#: (a pair with a method that is not evaluated is left out).
EXTERNAL_METHODS = ("vit",)
#: ``MethodDecision.decided_by`` of an external method (predictions.csv writes the method's name)
EXTERNAL_DECIDED_BY = 2


@dataclass(frozen=True)
class EvalParams:
    """Settings of the decision and the metrics (config group ``eval``; keys = these fields).

    methods: which of thor | m2_only | thor2 to decide (``thor`` needs M1 only, ``m2_only`` M2 only).
    fusion: how ``thor2`` combines M1 / M2: final (A17) | per_set | mean | product | calibrated | percentile
        (docs/eval.md; calibrated / percentile need the library's validation fit).
    layer_source: ``view`` (L from the view facts, THOR) | ``max`` (always the library's largest L: the layer
        half of the ``no_object_unity`` ablation).
    strict: a missing (family, view set, L) model raises instead of being counted as ``no_model``.
    seed, bootstrap_resamples: the bootstrap intervals. conditions: the condition groups (tag keys).
    mcnemar: method pairs to test. ece_bins: bins of the calibration error.
    classes: ``library`` (a dataset object whose class the library lacks is an error naming the difference; the
        thor2-eval app checks it) | ``subset`` (such objects are excluded as ``unknown_class``, and the metrics
        say which classes were scored).
    """

    methods: tuple[str, ...] = METHODS
    fusion: str = "final"
    layer_source: str = "view"
    strict: bool = False
    seed: int = 0
    bootstrap_resamples: int = 1000
    conditions: tuple[tuple[str, ...], ...] = M.DEFAULT_CONDITIONS
    mcnemar: tuple[tuple[str, str], ...] = (("thor", "thor2"),)
    ece_bins: int = 15
    classes: str = "library"

    def __post_init__(self) -> None:
        if self.classes not in CLASS_POLICIES:
            raise ConfigError(f"eval.classes={self.classes!r}: choose one of {list(CLASS_POLICIES)} (library: every "
                              f"dataset object's class must be a library class; subset: score only those that are)")
        object.__setattr__(self, "methods", tuple(self.methods))
        object.__setattr__(self, "conditions", tuple(tuple(c) for c in self.conditions))
        object.__setattr__(self, "mcnemar", tuple(tuple(p) for p in self.mcnemar))
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ConfigError(f"eval.methods={list(self.methods)}: choose one or more of {list(METHODS)}")
        if self.fusion not in FUSIONS:
            raise ConfigError(f"eval.fusion={self.fusion!r}: choose one of {list(FUSIONS)}")
        if self.layer_source not in LAYER_SOURCES:
            raise ConfigError(f"eval.layer_source={self.layer_source!r}: choose one of {list(LAYER_SOURCES)}")
        for p in self.mcnemar:
            if len(p) != 2 or any(m not in METHODS + EXTERNAL_METHODS for m in p):
                raise ConfigError(f"eval.mcnemar={[list(q) for q in self.mcnemar]}: pairs of methods "
                                  f"{list(METHODS + EXTERNAL_METHODS)}")
        for name in ("bootstrap_resamples", "ece_bins"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"eval.{name}={v!r}: a positive integer")

    @property
    def families(self) -> tuple[str, ...]:
        need = set()
        for m in self.methods:
            need |= {"thor": {"m1"}, "m2_only": {"m2"}, "thor2": {"m1", "m2"}}[m]
        return tuple(f for f in FAMILIES if f in need)


@dataclass(frozen=True)
class ObjectInfo:
    """What the outputs need of one object (an EvalRecord, or a recogniser's instance)."""

    frame_id: str
    instance_id: int
    class_name: str
    tags: Mapping[str, Any]
    view: Any


@dataclass(frozen=True)
class ExternalMethod:
    """A method decided outside the descriptor path (module docstring), per input object (the positions of
    ``objects`` given to :func:`plan_evaluation`): ``label`` (n,) int64 class index in the evaluation's
    ``class_names`` order, -1 = no prediction; ``prob`` (n,) float64; ``reason`` (n,) the exclusion reason where
    ``label`` is -1 (written as ``<name>:<reason>``); ``info``: what metrics.json records about the method (its
    model folder, a note)."""

    label: np.ndarray
    prob: np.ndarray
    reason: tuple[str, ...]
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        lab = np.asarray(self.label, dtype=np.int64).reshape(-1)
        prob = np.asarray(self.prob, dtype=np.float64).reshape(-1)
        if not (len(lab) == len(prob) == len(self.reason)):
            raise ConfigError(f"external method: {len(lab)} labels, {len(prob)} probabilities, "
                              f"{len(self.reason)} reasons")
        object.__setattr__(self, "label", lab)
        object.__setattr__(self, "prob", prob)
        object.__setattr__(self, "reason", tuple(str(r) for r in self.reason))


@dataclass
class EvalPlan:
    """Which objects are evaluated and with what: ``rows`` (m,) positions of the evaluated objects among the
    input objects, ``plan`` their :class:`DecisionPlan`, ``y`` their true class index (library order),
    ``excluded`` (reason, object position, class name) of the others; ``probs`` / ``available`` are filled by
    :func:`predict_batch`."""

    objects: Sequence[ObjectInfo]
    class_names: tuple[str, ...]
    rows: np.ndarray
    plan: DecisionPlan
    y: np.ndarray
    excluded: list[tuple[str, int, str]]
    families: tuple[str, ...]
    probs: dict[str, np.ndarray] = field(default_factory=dict)
    available: dict[str, np.ndarray] = field(default_factory=dict)
    filled: np.ndarray | None = None


def plan_views(views: Sequence[Any], params: EvalParams, max_layers: int) -> DecisionPlan:
    """The :class:`DecisionPlan` of objects' view facts under ``params.layer_source`` (L clamped to the library's
    ``max_layers``; ``max``: always ``max_layers``). Shared by :func:`plan_evaluation` and the robot recogniser
    (:mod:`thor2exp.robot.recognize`), so both plan one way."""
    plan = plan_from_views(views, max_layers=max_layers)
    if params.layer_source == "max":
        plan = DecisionPlan(plan.sets, np.full_like(plan.layers, int(max_layers)), plan.return_code)
    return plan


def plan_evaluation(objects: Sequence[ObjectInfo], class_names: Sequence[str], params: EvalParams,
                    max_layers: int) -> EvalPlan:
    """Exclude objects whose class the library does not know (``unknown_class``) or that have no view facts
    (``no_view_facts``); plan the rest."""
    index = {c: i for i, c in enumerate(class_names)}
    keep, excluded = [], []
    for i, o in enumerate(objects):
        if o.class_name not in index:
            excluded.append(("unknown_class", i, o.class_name))
        elif o.view is None:
            excluded.append(("no_view_facts", i, o.class_name))
        else:
            keep.append(i)
    rows = np.asarray(keep, dtype=np.int64)
    plan = plan_views([objects[i].view for i in keep], params, max_layers)
    y = np.fromiter((index[objects[i].class_name] for i in keep), dtype=np.int64, count=len(keep))
    m, c = len(rows), len(class_names)
    ep = EvalPlan(objects, tuple(class_names), rows, plan, y, excluded, params.families)
    for f in ep.families:
        ep.probs[f] = np.full((m, 2, c), np.nan, dtype=np.float32)
        ep.available[f] = np.ones(m, dtype=bool)
    ep.filled = np.zeros(m, dtype=bool)
    return ep


def predict_batch(ep: EvalPlan, predictor: Predictor, positions: np.ndarray, x_full: Mapping[str, np.ndarray]
                  ) -> None:
    """Fill the per-set softmax of plan positions ``positions`` from their X_Lmax rows (family -> array)."""
    pos = np.asarray(positions, dtype=np.int64)
    sub = ep.plan.take(pos)
    for f in ep.families:
        if f not in x_full:
            raise ConfigError(f"family {f}: no descriptors in the batch (M2 needs TOPS2: a colour network)")
    for f, sp in predict_families(predictor, x_full, sub, ep.families).items():
        ep.probs[f][pos] = sp.probs
        ep.available[f][pos] = sp.available
    ep.filled[pos] = True


@dataclass(frozen=True)
class EvalResult:
    """Everything an evaluation run writes: per evaluated object (positions ``rows`` into ``objects``) the
    family decisions and method decisions, the exclusions, and the metrics document."""

    objects: Sequence[ObjectInfo]
    class_names: tuple[str, ...]
    rows: np.ndarray
    plan: DecisionPlan
    y: np.ndarray
    families: dict[str, FamilyDecision]
    methods: dict[str, MethodDecision]
    excluded: list[tuple[str, int, str]]
    metrics: dict[str, Any]


def _missing_models(ep: EvalPlan, f: str, bad: np.ndarray) -> list[str]:
    from .decision import VIEW_SETS

    out = set()
    for r in np.flatnonzero(bad)[:1000]:
        for slot in (0, 1):
            s = int(ep.plan.sets[r, slot])
            if s >= 0:
                out.add(f"({f}, {VIEW_SETS[s]}, L{int(ep.plan.layers[r])})")
    return sorted(out)


def finish_evaluation(ep: EvalPlan, params: EvalParams, possible: np.ndarray | None,
                      extra_excluded: Mapping[str, int] | None = None, rule_info: Mapping[str, Any] | None = None,
                      external: Mapping[str, ExternalMethod] | None = None, fit: FusionFit | None = None
                      ) -> EvalResult:
    """Decide every method over all predicted objects, exclude ``no_model`` objects, compute the metrics.

    ``extra_excluded``: reason -> count of objects excluded before this stage (the descriptor cache's skips).
    ``external``: name (:data:`EXTERNAL_METHODS`) -> :class:`ExternalMethod`, decided after the descriptor
    methods, on the common evaluated set (module docstring). ``fit``: the library's validation fit
    (:mod:`thor2exp.eval.validation`) for the fitted fusion rules; recorded in metrics.json."""
    if ep.filled is not None and not ep.filled.all():
        raise ConfigError(f"{int((~ep.filled).sum())} planned objects got no predictions (the batches did not "
                          f"cover the dataset)")
    ok = np.ones(len(ep.rows), dtype=bool)
    for f in ep.families:
        bad = ~ep.available[f]
        if bad.any() and params.strict:
            raise ConfigError(f"strict=true: the library has no model {', '.join(_missing_models(ep, f, bad))} "
                              f"needed by {int(bad.sum())} object(s); train it or set strict=false to count them "
                              f"as excluded (no_model)")
        ok &= ~bad
    excluded = list(ep.excluded) + [("no_model", int(ep.rows[i]), ep.objects[int(ep.rows[i])].class_name)
                                    for i in np.flatnonzero(~ok)]
    external = dict(external or {})
    for name, ext in external.items():
        if name not in EXTERNAL_METHODS:
            raise ConfigError(f"external method {name!r}: choose one of {list(EXTERNAL_METHODS)}")
        if len(ext.label) != len(ep.objects):
            raise ConfigError(f"external method {name}: {len(ext.label)} predictions for {len(ep.objects)} objects")
        if len(ext.label) and int(ext.label.max()) >= len(ep.class_names):
            raise ConfigError(f"external method {name}: a label index >= {len(ep.class_names)} classes")
        miss = ok & (ext.label[ep.rows] < 0)
        excluded += [(f"{name}:{ext.reason[int(ep.rows[i])] or 'no_prediction'}", int(ep.rows[i]),
                      ep.objects[int(ep.rows[i])].class_name) for i in np.flatnonzero(miss)]
        ok &= ~miss
    keep = np.flatnonzero(ok)
    rows, plan, y = ep.rows[keep], ep.plan.take(keep), ep.y[keep]
    probs = {f: ep.probs[f][keep] for f in ep.families}
    fams, meths = decide_methods(probs, plan, possible, params.methods, params.fusion, fit)
    for name, ext in external.items():
        meths[name] = MethodDecision(ext.label[rows], ext.prob[rows],
                                     np.full(len(rows), EXTERNAL_DECIDED_BY, np.int8))
    tags = [ep.objects[int(r)].tags for r in rows]
    doc = compute_metrics(ep.class_names, y, fams, meths, tags, params, excluded, extra_excluded, rule_info, fit)
    if external:
        doc["external"] = {name: dict(ext.info) for name, ext in external.items()}
    return EvalResult(ep.objects, ep.class_names, rows, plan, y, fams, meths, excluded, doc)


def compute_metrics(class_names: Sequence[str], y: np.ndarray, fams: Mapping[str, FamilyDecision],
                    meths: Mapping[str, MethodDecision], tags: Sequence[Mapping[str, Any]], params: EvalParams,
                    excluded: Sequence[tuple[str, int, str]], extra_excluded: Mapping[str, int] | None = None,
                    rule_info: Mapping[str, Any] | None = None, fit: FusionFit | None = None) -> dict[str, Any]:
    """The metrics document (metrics.json) of decided objects (``fusion``: the fusion diagnostics,
    :func:`thor2exp.eval.metrics.fusion_diagnostics`, and the validation fit when one was used)."""
    c = len(class_names)
    groups = M.condition_groups(tags, params.conditions)
    by_reason: dict[str, int] = dict(extra_excluded or {})
    by_class: dict[str, dict[str, int]] = {}
    for reason, _, cname in excluded:
        by_reason[reason] = by_reason.get(reason, 0) + 1
        d = by_class.setdefault(reason, {})
        d[str(cname)] = d.get(str(cname), 0) + 1
    doc: dict[str, Any] = {
        "class_names": list(class_names),
        "counts": {"evaluated": int(len(y)), "excluded": int(sum(by_reason.values())),
                   "excluded_by_reason": dict(sorted(by_reason.items())),
                   "excluded_by_class": {k: dict(sorted(v.items())) for k, v in sorted(by_class.items())}},
        "settings": {"methods": list(params.methods), "fusion": params.fusion, "layer_source": params.layer_source,
                     "bootstrap": {"resamples": params.bootstrap_resamples, "seed": params.seed, "level": 0.95,
                                   "over": "objects"},
                     "rules": dict(rule_info) if rule_info else {"mode": "none"}},
        "methods": {},
    }
    for mi, (name, md) in enumerate(meths.items()):
        doc["methods"][name] = {
            "accuracy": M.accuracy_table(md.label, y, c, groups, params.seed, mi, params.bootstrap_resamples),
            "per_class": M.per_class(md.label, y, class_names),
            "confusion": M.confusion(md.label, y, c).tolist(),
            "decided_by_m2": int(np.count_nonzero(md.decided_by == 1)),
        }
    doc["mcnemar"] = {}
    for a, b in params.mcnemar:
        if a in meths and b in meths:
            doc["mcnemar"][f"{a}_vs_{b}"] = M.mcnemar_exact(meths[a].label == y, meths[b].label == y)
    doc["calibration"] = {f: M.calibration(fams[f].prob, fams[f].label == y, params.ece_bins)
                          for f in FAMILIES if f in fams}
    doc["paths"] = {f: {p: int(np.count_nonzero(fams[f].path == i)) for i, p in enumerate(_paths())}
                    for f in fams}
    own = [f for f in FAMILIES if f in fams]
    fusion = M.fusion_diagnostics(y, {f: fams[f].label for f in own}, {f: fams[f].prob for f in own},
                                  {m: md.decided_by for m, md in meths.items() if m not in EXTERNAL_METHODS},
                                  groups)
    fusion["rule"] = params.fusion
    if fit is not None:
        fusion["fit"] = fit_record(fit)
    doc["fusion"] = fusion
    return doc


def fit_record(fit: FusionFit) -> dict[str, Any]:
    """What metrics.json records of a validation fit: per family the temperature and a percentile table of its
    validation confidences (n, quantiles, the share at >= 0.999), and the fit's own ``info``."""
    qs = (0.0, 0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 0.99, 1.0)
    conf = {f: {"n": int(len(c)), "quantiles": {f"{q:g}": float(np.quantile(c, q)) for q in qs},
                "share_ge_0999": float(np.mean(c >= 0.999))} for f, c in fit.confidences.items()}
    return {"temperature": dict(fit.temperature), "validation_confidence": conf, **dict(fit.info)}


def _paths():
    from .decision import PATHS

    return PATHS


def evaluate_arrays(objects: Sequence[ObjectInfo], predictor: Predictor, x_full: Mapping[str, np.ndarray],
                    params: EvalParams, possible: np.ndarray | None, max_layers: int,
                    external: Mapping[str, ExternalMethod] | None = None, fit: FusionFit | None = None
                    ) -> EvalResult:
    """All three steps on in-memory arrays (x_full: family -> (n_objects, L_max · d) rows of ``objects``)."""
    ep = plan_evaluation(objects, predictor.class_names, params, max_layers)
    if len(ep.rows):
        predict_batch(ep, predictor, np.arange(len(ep.rows)), {f: np.asarray(x)[ep.rows] for f, x in x_full.items()})
    return finish_evaluation(ep, params, possible, external=external, fit=fit)
