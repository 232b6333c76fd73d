"""THOR's decision (spec §6.4-6.6) and the THOR2 fusion of M1 / M2 (A17), as pure batched array functions.

Nothing here knows Lightning, DataModules or files: the evaluation module and the robot recogniser call the same
functions on arrays of all their objects at once.

Per object and family (M1 on TOPS, M2 on TOPS2):

1. a :class:`DecisionPlan` holds the view sets (one or two, in THOR's ``chooseModel`` order, from
   :class:`~thor2exp.geometry.ViewFacts`), the layer count L (1-based: the model with L layers) and the
   return code;
2. :func:`predict_families` asks a :class:`Predictor` for the softmax of each chosen set's L-model, one forward
   pass per distinct (family, view set, L) with every object that needs it;
3. :func:`two_set_rule`: one set -> its prediction; two sets a, b: the same label -> it; otherwise a label is
   "possible" iff the return code is in its class's rule codes; both or neither possible -> the more confident
   (strict ``>``, a tie goes to b); exactly one -> that one.

Methods (:func:`decide_methods`): ``thor`` (M1 only), ``m2_only`` and ``thor2`` with ``fusion`` = ``final``
(A17: the more confident of the M1 and M2 decisions, a tie goes to M1), ``per_set`` (per view set the more
confident of M1 / M2, tie M1, then the rule step), ``mean`` (per view set the mean of the two probability
vectors, then the rule step), ``product`` (per view set the renormalised product p1 · p2, then the rule step),
``calibrated`` (each family's per-set softmax tempered with its validation temperature, each family's rule step,
then the A17 max rule on the calibrated confidences) or ``percentile`` (each family's decision as THOR's, its
confidence replaced by its percentile among the family's validation confidences, then the max rule). The last two
need a :class:`~thor2exp.eval.fusion.FusionFit` (:data:`FITTED_FUSIONS`); no rule sees a label of the evaluated
objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Protocol, Sequence

import numpy as np

from ..errors import ConfigError
from .fusion import FusionFit, percentile_rank, product_probs, temper

__all__ = ["VIEW_SETS", "RETURN_CODES", "PATHS", "FAMILIES", "FUSIONS", "METHODS", "view_layers", "DecisionPlan",
           "plan_from_views", "code_index", "Predictor", "predict_sets", "predict_families", "model_calls",
           "ModelCall", "SetPredictions", "FamilyDecision", "FITTED_FUSIONS", "SET_FUSIONS",
           "two_set_rule", "family_decision", "MethodDecision", "fuse_final", "fuse_sets", "fuse_calibrated",
           "fuse_percentile", "decide_methods"]

VIEW_SETS = ("front", "side", "top")
#: THOR's cmp3 return codes (spec §6.4 step 20), in the column order of a rule matrix.
RETURN_CODES = (0, 11, 12, 21, 22, 31, 32, 4)
_CODE_LUT = np.full(64, -1, dtype=np.int16)
for _i, _c in enumerate(RETURN_CODES):
    _CODE_LUT[_c] = _i
#: the rule path of one family's decision (index = the ``path`` value).
PATHS = ("single", "agree", "only_a_possible", "only_b_possible", "both_possible", "neither_possible",
         "confidence")
FAMILIES = ("m1", "m2")
FUSIONS = ("final", "per_set", "mean", "product", "calibrated", "percentile")
#: fusions that combine the two families per view set, before one rule step
SET_FUSIONS = ("per_set", "mean", "product")
#: fusions that need the library's validation fit (:class:`~thor2exp.eval.fusion.FusionFit`)
FITTED_FUSIONS = ("calibrated", "percentile")
METHODS = ("thor", "m2_only", "thor2")


def view_layers(view: Any) -> int:
    """L (1-based, the model with L layers) of a :class:`~thor2exp.geometry.ViewFacts`: the one place that reads
    the layer count of the view facts (``ViewFacts.layers``)."""
    return int(view.layers)


def code_index(codes: np.ndarray) -> np.ndarray:
    """Column (into :data:`RETURN_CODES`) of each return code; -1 for a code that is not one of them."""
    c = np.asarray(codes, dtype=np.int64)
    ok = (c >= 0) & (c < len(_CODE_LUT))
    return np.where(ok, _CODE_LUT[np.where(ok, c, 0)], -1).astype(np.int16)


@dataclass(frozen=True)
class DecisionPlan:
    """The per-object inputs of the decision, as arrays (n objects).

    sets: (n, 2) int8 indices into :data:`VIEW_SETS`; column 1 is -1 for a one-set object.
    layers: (n,) int16 L, 1-based. return_code: (n,) int16 cmp3 codes.
    """

    sets: np.ndarray
    layers: np.ndarray
    return_code: np.ndarray

    def __len__(self) -> int:
        return int(self.layers.shape[0])

    @property
    def has_b(self) -> np.ndarray:
        return self.sets[:, 1] >= 0

    def take(self, rows: np.ndarray) -> "DecisionPlan":
        return DecisionPlan(self.sets[rows], self.layers[rows], self.return_code[rows])

    @classmethod
    def from_arrays(cls, sets: Any, layers: Any, return_code: Any) -> "DecisionPlan":
        s = np.asarray(sets, dtype=np.int8).reshape(-1, 2)
        lay = np.asarray(layers, dtype=np.int16).reshape(-1)
        rc = np.asarray(return_code, dtype=np.int16).reshape(-1)
        if not (len(s) == len(lay) == len(rc)):
            raise ValueError(f"plan arrays disagree in length: sets {len(s)}, layers {len(lay)}, codes {len(rc)}")
        if len(s) and (s[:, 0].min() < 0 or s.max() >= len(VIEW_SETS) or s.min() < -1):
            raise ValueError("plan.sets: the first set must be 0..2, the second 0..2 or -1")
        if len(lay) and lay.min() < 1:
            raise ValueError("plan.layers: L is 1-based (>= 1)")
        return cls(s, lay, rc)


def plan_from_views(views: Sequence[Any], max_layers: int | None = None) -> DecisionPlan:
    """A :class:`DecisionPlan` from ViewFacts (one per object; each with 1 or 2 model sets).

    ``max_layers``: clamp L to it (the library's largest model), as THOR's l-clamp (spec §6.4 step 22).
    """
    n = len(views)
    sets = np.full((n, 2), -1, dtype=np.int8)
    layers = np.empty(n, dtype=np.int16)
    rc = np.empty(n, dtype=np.int16)
    idx = {s: i for i, s in enumerate(VIEW_SETS)}
    for i, v in enumerate(views):  # building the plan touches each record once (the records are Python objects)
        ms = tuple(v.model_sets)
        if not 1 <= len(ms) <= 2:
            raise ValueError(f"view facts with {len(ms)} model sets {ms}; THOR chooses one or two")
        for j, s in enumerate(ms):
            sets[i, j] = idx[s]
        layers[i] = view_layers(v)
        rc[i] = int(v.return_code)
    if max_layers is not None:
        np.minimum(layers, int(max_layers), out=layers)
    return DecisionPlan.from_arrays(sets, layers, rc)


class Predictor(Protocol):
    """What the decision needs from a model library (:class:`thor2exp.eval.library.LibraryPredictor` adapts
    :class:`thor2exp.models.library.ModelLibrary`; tests fabricate outputs).

    ``class_names``: the library's classes in index order. ``per_layer_dim(family)``: columns per layer of X_L.
    ``has(family, view_set, layers)``: whether that model exists. ``predict(family, view_set, layers, x)``:
    softmax probabilities (n, n_classes) of X_L rows ``x`` (n, layers · per_layer_dim). Optional
    ``predict_many(requests)``: the same for a list of (family, view_set, layers, x), returning a list (e.g. run
    concurrently); :func:`predict_families` uses it when present.
    """

    class_names: tuple[str, ...]

    def per_layer_dim(self, family: str) -> int: ...

    def has(self, family: str, view_set: str, layers: int) -> bool: ...

    def predict(self, family: str, view_set: str, layers: int, x: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class SetPredictions:
    """One family's softmax per chosen set: probs (n, 2, C) float32 (NaN where there is no second set or no
    model) and ``available`` (n,) bool: every chosen (set, L) model existed."""

    probs: np.ndarray
    available: np.ndarray


def predict_sets(predictor: Predictor, family: str, x_full: np.ndarray, plan: DecisionPlan) -> SetPredictions:
    """Softmax of each chosen set's L-model for every object: :func:`predict_families` for one family."""
    return predict_families(predictor, {family: x_full}, plan, (family,))[family]


@dataclass(frozen=True)
class ModelCall:
    """One forward pass of the plan: the ``family``'s (``view_set``, ``layers``) model on the plan positions
    ``rows`` (ascending), every object that chose that set in either slot; ``slots`` (same length) says in which
    slot (0 = set a, 1 = set b) each row's result goes."""

    family: str
    view_set: str
    layers: int
    rows: np.ndarray
    slots: np.ndarray


def model_calls(predictor: Predictor, family: str, n_cols: int, plan: DecisionPlan
                ) -> tuple[list[ModelCall], np.ndarray]:
    """The forward passes one family needs: one per distinct (view set, L) over both set slots, and ``available``
    (n,) bool, False for objects whose model is missing (or wider than the ``n_cols`` descriptor columns)."""
    d = int(predictor.per_layer_dim(family))
    available = np.ones(len(plan), dtype=bool)
    keys = np.where(plan.sets >= 0, plan.sets.astype(np.int64) * 1024 + plan.layers[:, None], -1)  # (n, 2)
    calls = []
    for k in np.unique(keys[keys >= 0]).tolist():
        hit = keys == k  # a row chooses two different sets, so at most one slot per row matches
        rows = np.flatnonzero(hit.any(axis=1))
        vs, lay = VIEW_SETS[k // 1024], k % 1024
        if lay * d > n_cols or not predictor.has(family, vs, lay):
            available[rows] = False
            continue
        calls.append(ModelCall(family, vs, lay, rows, hit[rows, 1].astype(np.int64)))
    return calls, available


#: the most input bytes handed to the predictor at once (the evaluation's large batches go in several groups)
_MAX_REQUEST_BYTES = 1 << 26


def predict_families(predictor: Predictor, x_full: Mapping[str, np.ndarray], plan: DecisionPlan,
                     families: Sequence[str]) -> dict[str, SetPredictions]:
    """Softmax of each chosen set's L-model for every object and family: one forward pass per distinct
    (family, view set, L) with every object that needs it (:func:`model_calls`).

    ``x_full``: family -> (n, L_max · per_layer_dim) X_Lmax rows of the objects (X_L is its first
    L · per_layer_dim columns: the TOPS / TOPS2 layout is layer-major, spec §4.5, §8.3 step 4). The passes of all
    families go to the predictor together: ``predictor.predict_many(requests)`` (a list of
    (family, view_set, layers, x) -> a list of softmax arrays; :class:`~thor2exp.eval.library.LibraryPredictor`
    may run them concurrently) when it has one, else one ``predict`` call each.
    """
    c = len(predictor.class_names)
    n = len(plan)
    out: dict[str, SetPredictions] = {}
    calls: list[ModelCall] = []
    for f in families:
        x = np.asarray(x_full[f])
        if x.shape[0] != n:
            raise ValueError(f"{f}: {x.shape[0]} descriptor rows for {n} planned objects")
        fc, available = model_calls(predictor, f, x.shape[1], plan)
        calls += fc
        out[f] = SetPredictions(np.full((n, 2, c), np.nan, dtype=np.float32), available)
    many = getattr(predictor, "predict_many", None)
    pending: list[ModelCall] = []
    requests: list[tuple[str, str, int, np.ndarray]] = []
    size = 0

    def flush() -> None:
        results = many(requests) if many is not None else [predictor.predict(*r) for r in requests]
        for m, p in zip(pending, results):
            out[m.family].probs[m.rows, m.slots] = np.asarray(p, dtype=np.float32)
        pending.clear()
        requests.clear()

    for m in calls:  # the inputs are row copies: hand them over in groups of bounded size (a robot frame: one)
        d = int(predictor.per_layer_dim(m.family))
        x = np.asarray(x_full[m.family])[m.rows, :m.layers * d]
        if requests and size + x.nbytes > _MAX_REQUEST_BYTES:
            flush()
            size = 0
        pending.append(m)
        requests.append((m.family, m.view_set, m.layers, x))
        size += x.nbytes
    if requests:
        flush()
    return out


@dataclass(frozen=True)
class FamilyDecision:
    """One family's (or one fused) decision per object.

    set_label / set_prob: (n, 2) the per-set argmax and its probability (-1 / NaN for no second set).
    label, prob: (n,) the decision. chosen: (n,) 0 = set a, 1 = set b. path: (n,) index into :data:`PATHS`.
    source: (n,) int8 which family each per-set prediction came from when fused per set (0 = M1, 1 = M2), else
    None.
    """

    set_label: np.ndarray
    set_prob: np.ndarray
    label: np.ndarray
    prob: np.ndarray
    chosen: np.ndarray
    path: np.ndarray
    source: np.ndarray | None = None


def two_set_rule(pred_a: np.ndarray, conf_a: np.ndarray, pred_b: np.ndarray, conf_b: np.ndarray,
                 has_b: np.ndarray, codes: np.ndarray, possible: np.ndarray | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """THOR's Step 3 on arrays (spec §6.6). Returns (label, prob, chosen 0/1, path).

    ``possible``: (n_classes, len(RETURN_CODES)) bool rule matrix (:mod:`thor2exp.eval.rules`), or None for
    confidence only (the ``no_rule_codes`` ablation). ``codes``: (n,) return codes.
    The same label in both sets: that label, with the probability of the more confident set (tie: b), which is
    also the set reported as chosen (the reference keeps only the label here).
    """
    pa, pb = np.asarray(pred_a), np.asarray(pred_b)
    ca, cb = np.asarray(conf_a), np.asarray(conf_b)
    has_b = np.asarray(has_b, dtype=bool)
    b_conf = cb >= ca  # a wins only when strictly more confident (THOR: `if prob_a > prob_b`)
    agree = has_b & (pa == pb)
    path = np.zeros(len(pa), dtype=np.int8)
    path[agree] = 1
    differ = has_b & ~agree
    if possible is None:
        choose_b = has_b & b_conf
        path[differ] = 6
    else:
        ci = code_index(codes).astype(np.int64)
        valid = ci >= 0
        cj = np.where(valid, ci, 0)
        poss_a = valid & possible[np.where(pa >= 0, pa, 0), cj]
        poss_b = valid & possible[np.where(pb >= 0, pb, 0), cj]
        only_a, only_b = poss_a & ~poss_b, poss_b & ~poss_a
        both, neither = poss_a & poss_b, ~poss_a & ~poss_b
        choose_b = has_b & (only_b | ((both | neither) & b_conf))
        path[differ & only_a] = 2
        path[differ & only_b] = 3
        path[differ & both] = 4
        path[differ & neither] = 5
    label = np.where(choose_b, pb, pa)
    prob = np.where(choose_b, cb, ca)
    return label, prob, choose_b.astype(np.int8), path


def _argmax_conf(probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """argmax (ties to the lower class index, as Keras / numpy) and its probability of (n, 2, C) probs;
    -1 / NaN where a slot is all NaN."""
    finite = np.isfinite(probs).all(axis=2)
    lab = np.argmax(np.where(np.isfinite(probs), probs, -np.inf), axis=2)
    conf = np.take_along_axis(probs, lab[..., None], axis=2)[..., 0]
    return np.where(finite, lab, -1), np.where(finite, conf, np.nan)


def family_decision(probs: np.ndarray, plan: DecisionPlan, possible: np.ndarray | None,
                    source: np.ndarray | None = None) -> FamilyDecision:
    """THOR's decision for one family (or for per-set fused probabilities) over all objects."""
    lab, conf = _argmax_conf(probs)
    label, prob, chosen, path = two_set_rule(lab[:, 0], conf[:, 0], lab[:, 1], conf[:, 1], plan.has_b,
                                             plan.return_code, possible)
    return FamilyDecision(lab, conf, label, prob, chosen, path, source)


@dataclass(frozen=True)
class MethodDecision:
    """A method's final label / probability per object; ``decided_by`` (n,) int8 0 = M1, 1 = M2, -1 = both
    (mean fusion)."""

    label: np.ndarray
    prob: np.ndarray
    decided_by: np.ndarray


def fuse_final(m1: FamilyDecision, m2: FamilyDecision) -> MethodDecision:
    """A17: the more confident of the M1 and M2 decisions; a tie goes to M1."""
    take2 = m2.prob > m1.prob
    return MethodDecision(np.where(take2, m2.label, m1.label), np.where(take2, m2.prob, m1.prob),
                          take2.astype(np.int8))


def fuse_sets(p1: np.ndarray, p2: np.ndarray, plan: DecisionPlan, possible: np.ndarray | None,
              mode: str) -> FamilyDecision:
    """Fuse M1 and M2 per view set before the rule step: ``per_set`` = the more confident model's softmax
    (tie: M1), ``mean`` = the mean of the two probability vectors, ``product`` = their renormalised product
    (p ∝ p1 · p2, :func:`~thor2exp.eval.fusion.product_probs`)."""
    if mode == "mean":
        return family_decision((p1 + p2) * np.float32(0.5), plan, possible)
    if mode == "product":
        return family_decision(product_probs(p1, p2), plan, possible)
    if mode != "per_set":
        raise ConfigError(f"fusion={mode!r}: per-set fusion is one of {list(SET_FUSIONS)}")
    c1 = np.nanmax(np.where(np.isfinite(p1), p1, -np.inf), axis=2)
    c2 = np.nanmax(np.where(np.isfinite(p2), p2, -np.inf), axis=2)
    take2 = c2 > c1
    fused = np.where(take2[..., None], p2, p1)
    return family_decision(fused, plan, possible, source=take2.astype(np.int8))


def fuse_calibrated(p1: np.ndarray, p2: np.ndarray, plan: DecisionPlan, possible: np.ndarray | None,
                    fit: FusionFit) -> tuple[MethodDecision, FamilyDecision, FamilyDecision]:
    """``calibrated``: each family's per-set softmax tempered with its validation temperature
    (p_T ∝ exp(log p / T)), each family's THOR rule step on the tempered probabilities, then :func:`fuse_final`
    (the more confident calibrated decision, tie M1). Returns (decision, tempered M1 decision, tempered M2 one)."""
    fit.require(("m1", "m2"), "temperature")
    c1 = family_decision(temper(p1, fit.temperature["m1"]), plan, possible)
    c2 = family_decision(temper(p2, fit.temperature["m2"]), plan, possible)
    return fuse_final(c1, c2), c1, c2


def fuse_percentile(m1: FamilyDecision, m2: FamilyDecision, fit: FusionFit) -> MethodDecision:
    """``percentile``: each family's decision (THOR's rule, unchanged) with its confidence replaced by its mid-rank
    percentile among that family's validation confidences; M2 when its percentile is strictly higher (tie M1).
    The reported probability is the chosen family's own (a percentile is not a probability)."""
    fit.require(("m1", "m2"), "confidences")
    r1 = percentile_rank(fit.confidences["m1"], m1.prob)
    r2 = percentile_rank(fit.confidences["m2"], m2.prob)
    take2 = r2 > r1
    return MethodDecision(np.where(take2, m2.label, m1.label), np.where(take2, m2.prob, m1.prob),
                          take2.astype(np.int8))


def decide_methods(probs: Mapping[str, np.ndarray], plan: DecisionPlan, possible: np.ndarray | None,
                   methods: Iterable[str] = METHODS, fusion: str = "final", fit: FusionFit | None = None
                   ) -> tuple[dict[str, FamilyDecision], dict[str, MethodDecision]]:
    """Every family's decision and every method's final decision.

    ``probs``: family -> (n, 2, C) per-set softmax (:attr:`SetPredictions.probs`). Returns
    (family decisions, method decisions); ``thor2`` needs both families, ``thor`` M1, ``m2_only`` M2.
    ``fit``: the library's validation fit, required by ``thor2`` with a fusion in :data:`FITTED_FUSIONS`
    (``calibrated`` also returns the tempered family decisions as ``m1_calibrated`` / ``m2_calibrated``).
    """
    methods = list(methods)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ConfigError(f"methods={bad}: choose from {list(METHODS)}")
    if fusion not in FUSIONS:
        raise ConfigError(f"fusion={fusion!r}: choose one of {list(FUSIONS)}")
    need = set()
    for m in methods:
        need |= {"thor": {"m1"}, "m2_only": {"m2"}, "thor2": {"m1", "m2"}}[m]
    missing = sorted(need - set(probs))
    if missing:
        raise ConfigError(f"methods {methods} need the families {sorted(need)}; no predictions for {missing}")
    if "thor2" in methods and fusion in FITTED_FUSIONS and fit is None:
        raise ConfigError(f"fusion={fusion!r} needs the library's validation fit (temperatures / validation "
                          f"confidences, thor2exp.eval.validation.library_fit; thor2-eval computes it from the "
                          f"library's validation rows: give it views_root=<the synthetic view library>)")
    fam = {f: family_decision(probs[f], plan, possible) for f in FAMILIES if f in probs}
    out: dict[str, MethodDecision] = {}
    n = len(plan)
    for m in methods:
        if m == "thor":
            out[m] = MethodDecision(fam["m1"].label, fam["m1"].prob, np.zeros(n, np.int8))
        elif m == "m2_only":
            out[m] = MethodDecision(fam["m2"].label, fam["m2"].prob, np.ones(n, np.int8))
        elif fusion == "final":
            out[m] = fuse_final(fam["m1"], fam["m2"])
        elif fusion == "calibrated":
            out[m], fam["m1_calibrated"], fam["m2_calibrated"] = fuse_calibrated(probs["m1"], probs["m2"], plan,
                                                                                 possible, fit)
        elif fusion == "percentile":
            out[m] = fuse_percentile(fam["m1"], fam["m2"], fit)
        else:
            fd = fuse_sets(probs["m1"], probs["m2"], plan, possible, fusion)
            fam["fused"] = fd
            if fd.source is None:  # mean / product: both families decided together
                src = np.full(n, -1, np.int8)
            else:
                src = np.take_along_axis(fd.source, fd.chosen[:, None].astype(np.int64), axis=1)[:, 0]
            out[m] = MethodDecision(fd.label, fd.prob, src.astype(np.int8))
    return fam, out
