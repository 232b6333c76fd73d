"""Recognition for a robot: one call from an RGB-D frame and its instance masks to labels (docs/recognize.md).

::

    from thor2exp.robot.recognize import Recognizer

    with Recognizer.load("outputs/train_app/<run>", method="thor2", workers=2) as rec:
        for r in rec(rgb, depth_m, instance_mask, intrinsics):
            r.instance_id, r.label, r.probability, r.decided_by, r.view_sets, r.layers, r.path, r.reason

No Hydra at inference. The pieces are the project's own, one implementation each:

* the descriptors: :class:`~thor2exp.describer.FrameDescriber` (``workers=1``: :func:`~thor2exp.describe.describe_frame`
  in the calling process), with the descriptor parameters and colour network the library was trained with;
* the X_L rows: the cached descriptors' float32 (``DESCRIPTOR_DTYPE``) and
  :func:`~thor2exp.descriptors.features.layer_features`, as the evaluation's DataModule builds them;
* the plan, the models and the decision: :func:`thor2exp.eval.evaluate.plan_views`,
  :func:`thor2exp.eval.decision.predict_families` and :func:`~thor2exp.eval.decision.decide_methods` on the frame's
  objects (the functions ``thor2-eval`` calls on a whole dataset), through
  :class:`~thor2exp.eval.library.LibraryPredictor`.

Where the parameters come from: the library's models record (model.json) ``cache_path``, the training cache entry
whose ``meta.json`` holds the full descriptor parameters, and ``colornet_key``, the colour network stored at
``<cache root>/colornet/<key>``. A library folder may also carry them itself (``describe.json`` and
``colornet/<key>/``, written by :func:`bundle_library`), which is what a robot without the training cache needs.

A frame never raises for bad content: every instance gets a :class:`Recognition`, recognised or with the typed
``reason`` (an ``ObjectSkip`` reason such as ``empty_mask`` / ``no_valid_depth``, ``bad_frame`` for arrays that do
not fit together, ``no_model``, ``worker_died``). A dead describer worker is replaced and the frame retried once.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from ..camera import Intrinsics
from ..errors import ConfigError, Thor2Error, disk_full_as_error
from ..runinfo import atomic_write_text

__all__ = ["Recognition", "Recognizer", "bundle_library", "DESCRIBE_JSON", "STAGES"]

#: the descriptor parameters a bundled library carries (``bundle_library``)
DESCRIBE_JSON = "describe.json"
#: the stages of :attr:`Recognizer.last_timing` (seconds)
STAGES = ("describe", "features", "models", "decision", "total")
_BY = {0: "m1", 1: "m2", -1: "m1+m2"}


@dataclass(frozen=True)
class Recognition:
    """One instance of a frame.

    Recognised (``reason`` None): ``label`` (a class of the library), ``probability`` (its softmax value),
    ``decided_by`` (``m1`` | ``m2`` | ``m1+m2`` for mean fusion), ``view_sets`` (the one or two view sets THOR
    chose), ``layers`` (L, the layer count of the models used), ``path`` (the rule path of the deciding family:
    single | agree | only_a_possible | only_b_possible | both_possible | neither_possible | confidence) and
    ``families`` ((family, label, probability, path) of M1 / M2 as decided before fusion).
    Not recognised: ``label`` / ``probability`` / ``decided_by`` None and ``reason`` a stable snake_case code,
    ``message`` the human explanation.
    """

    instance_id: int
    label: str | None
    probability: float | None
    decided_by: str | None
    view_sets: tuple[str, ...] = ()
    layers: int | None = None
    path: str | None = None
    families: tuple[tuple[str, str, float, str], ...] = ()
    reason: str | None = None
    message: str = ""

    @property
    def recognised(self) -> bool:
        return self.reason is None

    def to_dict(self) -> dict[str, Any]:
        return {"instance_id": self.instance_id, "label": self.label, "probability": self.probability,
                "decided_by": self.decided_by, "view_sets": list(self.view_sets), "layers": self.layers,
                "path": self.path, "families": {f: {"label": lab, "probability": p, "path": path}
                                                for f, lab, p, path in self.families},
                "reason": self.reason, "message": self.message}


def _fail(k: int, reason: str, message: str) -> Recognition:
    return Recognition(int(k), None, None, None, reason=reason, message=message)


def _frame_ids(instance_mask: Any, instance_ids: Iterable[int] | None) -> list[int]:
    """The instance ids a bad frame reports on: the requested ids, else those of a usable mask, else [0]."""
    if instance_ids is not None:
        return [int(k) for k in instance_ids]
    try:
        m = np.asarray(instance_mask)
        if m.ndim == 2 and np.issubdtype(m.dtype, np.integer):
            ids = [int(k) for k in np.unique(m) if k > 0]
            return ids or [0]
    except Exception:  # noqa: BLE001 - an unusable mask: report on the frame as a whole
        pass
    return [0]


# -- where the library's descriptor parameters and colour network live --------------------------------------------
def _family_models(library: Any, families: Iterable[str]) -> list[Any]:
    fams = set(families)
    return [library[k] for k in library if k[0] in fams]


def _describe_json(library: Any, families: Iterable[str]) -> tuple[Mapping[str, Any], str]:
    own = Path(library.root) / DESCRIBE_JSON
    if own.is_file():
        try:
            return json.loads(own.read_text()), str(own)
        except ValueError as e:
            raise ConfigError(f"{own}: unreadable JSON ({e}); rebundle the library (bundle_library)") from e
    tried = []
    for lm in _family_models(library, families):
        meta = Path(str(lm.info.get("cache_path", ""))) / "meta.json"
        tried.append(str(meta))
        try:
            return json.loads(meta.read_text())["config"]["describe"], str(meta)
        except (OSError, ValueError, KeyError, TypeError):
            continue
    raise ConfigError(f"model library {library.root}: no {DESCRIBE_JSON} and no readable training cache entry "
                      f"(tried {tried[:2]}); the recogniser needs the descriptor parameters the library was trained "
                      f"with: run thor2exp.robot.recognize.bundle_library on a machine that has the training cache, or "
                      f"pass describe=")


def _colornet_path(library: Any, key: str, colornet_dir: str | Path | None) -> Path:
    cands = []
    if colornet_dir is not None:
        cands.append(Path(colornet_dir) / key)
    cands.append(Path(library.root) / "colornet" / key)
    for lm in _family_models(library, ("m2",)):
        cp = str(lm.info.get("cache_path", ""))
        if cp:
            cands.append(Path(cp).parent.parent / "colornet" / key)
    for c in cands:
        if (c / "meta.json").is_file():
            return c
    raise ConfigError(f"model library {library.root}: its m2 models need the colour network {key}, found in none "
                      f"of {[str(c) for c in cands[:3]]}; pass colornet_dir= (a folder holding <key>/) or bundle "
                      f"the library (bundle_library)")


def bundle_library(library_dir: str | Path) -> Path:
    """Copy what inference needs into the library folder itself: ``describe.json`` (the descriptor parameters of
    the training cache entry) and ``colornet/<key>/`` (the colour network of the m2 models). Returns the folder."""
    from ..eval.library import library_keys, resolve_library_dir
    from ..models.library import ModelLibrary

    lib = ModelLibrary.load(resolve_library_dir(library_dir))
    fams = tuple(sorted({k[0] for k in lib}))
    desc, _ = _describe_json(lib, fams)
    root = Path(lib.root)
    atomic_write_text(root / DESCRIBE_JSON, json.dumps(desc, indent=2, sort_keys=True) + "\n")
    if "m2" in fams:
        _, ck, _ = library_keys(lib, "m2")
        if ck:
            src = _colornet_path(lib, ck, None)
            dst = root / "colornet" / ck
            if src.resolve() != dst.resolve():
                with disk_full_as_error(dst):
                    shutil.copytree(src, dst, dirs_exist_ok=True)
    return root


# -- the recogniser ------------------------------------------------------------------------------------------------
class Recognizer:
    """Frame -> ``list[Recognition]`` with a trained model library (build it with :meth:`load`).

    ``describer``: a :class:`~thor2exp.describer.FrameDescriber`; ``predictor``: a
    :class:`~thor2exp.eval.library.LibraryPredictor`; ``params``: :class:`~thor2exp.eval.evaluate.EvalParams`
    (one method); ``possible``: the rule matrix (None: confidence only).
    """

    def __init__(self, describer: Any, predictor: Any, params: Any, possible: np.ndarray | None):
        if len(params.methods) != 1:
            raise ConfigError(f"a Recognizer decides one method, got {list(params.methods)}")
        self.describer, self.predictor, self.params, self.possible = describer, predictor, params, possible
        self.method = params.methods[0]
        self.families = params.families
        self.max_layers = int(predictor.max_layers)
        self.with_embeddings = "m2" in self.families
        self.last_timing: dict[str, float] = {}
        self.retries = 0  # frames retried after a dead worker

    @classmethod
    def load(cls, path: str | Path, method: str = "thor2", *, workers: int = 1, fusion: str = "final",
             layer_source: str = "view", rules: Mapping[str, Any] | None = None,
             describe: Mapping[str, Any] | None = None, colornet_dir: str | Path | None = None,
             start_method: str = "spawn", backend: str = "torch", model_threads: int = 2,
             torch_threads: int | None = 1) -> "Recognizer":
        """A recogniser over ``path`` (a thor2-train run folder or its library folder).

        ``method``: thor | m2_only | thor2; ``fusion`` / ``layer_source``: as ``eval.*`` of thor2-eval;
        ``rules``: the ``rules`` config of thor2-eval (default: mode auto); ``describe``: descriptor parameters
        overriding the library's (their ``descriptors`` / ``view`` blocks must give the library's descriptor key);
        ``colornet_dir``: a folder holding the colour network ``<key>/``; ``workers``: describer processes;
        ``backend``: ``torch`` (the safetensors weights) or ``onnx`` (the ``model.onnx`` files written by
        :func:`thor2exp.robot.onnx_export.export_onnx`, run by onnxruntime); ``model_threads``: forward passes of
        different models run concurrently on that many threads (default 2: on a quiet 2-core machine the model
        stage takes 17-21 ms on 2 threads vs 29-33 ms on 1; on a machine loaded by other jobs 1 can be faster,
        docs/recognize.md); ``torch_threads``: ``torch.set_num_threads`` for this process (default
        1: a frame's passes have a few rows each, where torch's own threads only add synchronisation; measured in
        docs/recognize.md), None leaves torch's setting alone.
        """
        from ..data.preparing import describe_params
        from ..describer import FrameDescriber
        from ..eval.evaluate import EvalParams
        from ..eval.library import (LibraryPredictor, descriptor_key_of, library_dimensions, library_keys,
                                    resolve_library_dir)
        from ..eval.rules import resolve_rules
        from ..models.library import ModelLibrary

        params = EvalParams(methods=(method,), fusion=fusion, layer_source=layer_source)
        from ..eval.decision import FITTED_FUSIONS

        if method == "thor2" and fusion in FITTED_FUSIONS:
            raise ConfigError(f"fusion={fusion!r} needs the library's validation fit, which thor2-eval computes "
                              f"(docs/eval.md); the recogniser supports fusion final, per_set, mean, product")
        if backend not in ("torch", "onnx"):
            raise ConfigError(f"backend={backend!r}: torch or onnx")
        if torch_threads is not None:
            if isinstance(torch_threads, bool) or not isinstance(torch_threads, int) or torch_threads < 1:
                raise ConfigError(f"torch_threads={torch_threads!r}: a positive integer, or None to leave torch alone")
            import torch

            torch.set_num_threads(torch_threads)
        lib = ModelLibrary.load(resolve_library_dir(path))
        if backend == "torch":
            predictor = LibraryPredictor(lib, threads=model_threads)
        else:
            from .onnx_export import OnnxPredictor

            predictor = OnnxPredictor(lib, threads=model_threads)
        for f in params.families:
            predictor.per_layer_dim(f)  # the library holds the family (the error names it)
        desc, where = (dict(describe), "describe=") if describe is not None else _describe_json(lib, params.families)
        dkey = descriptor_key_of(desc)
        palette = None
        for f in params.families:
            lk, ck, lwhere = library_keys(lib, f)
            if lk is not None and lk != dkey:
                raise ConfigError(f"descriptor key mismatch: the {f} models ({lwhere}) were trained on descriptor "
                                  f"key {lk} but the descriptor parameters from {where} give {dkey}")
            if f == "m2":
                if not ck:
                    raise ConfigError(f"{lwhere}: an m2 model without a colornet_key; retrain it")
                from ..color import ColorNetwork

                palette = ColorNetwork.load(_colornet_path(lib, ck, colornet_dir))
                if palette.key != ck:
                    raise ConfigError(f"the colour network at {palette.key} is not the library's {ck}")
        dparams = describe_params(desc)
        possible, _ = resolve_rules(rules, predictor.class_names,
                                    **library_dimensions(lib.root, tuple(predictor.class_names)))
        describer = FrameDescriber(dparams, palette, workers=workers, start_method=start_method)
        return cls(describer, predictor, params, possible)

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.predictor.class_names

    def close(self) -> None:
        self.describer.close()
        close = getattr(self.predictor, "close", None)
        if close is not None:
            close()

    def __enter__(self) -> "Recognizer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- one frame ------------------------------------------------------------------------------------------------
    def _describe(self, rgb, depth_m, instance_mask, intrinsics, instance_ids):
        from ..describer import DescriberError

        try:
            return self.describer(rgb, depth_m, instance_mask, intrinsics, instance_ids), None
        except DescriberError as first:
            self.retries += 1
            try:  # the describer starts a fresh pool on the next call: retry the frame once
                return self.describer(rgb, depth_m, instance_mask, intrinsics, instance_ids), None
            except DescriberError as e:
                return None, ("worker_died", f"{first}; the retry failed too: {e}")

    def __call__(self, rgb: np.ndarray, depth_m: np.ndarray, instance_mask: np.ndarray, intrinsics: Intrinsics,
                 instance_ids: Iterable[int] | None = None) -> list[Recognition]:
        """Recognise every instance (id > 0, ascending; or ``instance_ids``) of one frame.

        ``rgb`` (H, W, 3) uint8, ``depth_m`` (H, W) metres (NaN / 0 invalid), ``instance_mask`` (H, W) integer
        ids (0 = background), ``intrinsics`` of the image. Never raises for bad frame content (see
        :class:`Recognition`); :attr:`last_timing` holds the stage times of this call (seconds)."""
        from ..data.stages import DESCRIPTOR_DTYPE
        from ..descriptors.features import layer_features
        from ..eval.decision import PATHS, VIEW_SETS, decide_methods, predict_families
        from ..eval.evaluate import plan_views

        t0 = time.perf_counter()
        ids_req = None if instance_ids is None else [int(k) for k in instance_ids]
        try:
            res, failed = self._describe(rgb, depth_m, instance_mask, intrinsics, ids_req)
        except Thor2Error as e:  # the frame's arrays do not fit together (FrameInputError) or bad ids
            res, failed = None, ("bad_frame", str(e))
        t1 = time.perf_counter()
        if res is None:
            assert failed is not None
            self.last_timing = {"describe": t1 - t0, "features": 0.0, "models": 0.0, "decision": 0.0,
                                "total": t1 - t0}
            return [_fail(k, failed[0], failed[1]) for k in _frame_ids(instance_mask, ids_req)]
        out: dict[int, Recognition] = {int(k): _fail(k, s.reason, str(s)) for k, s in res.skipped}
        objs = [d for d in res.objects if d.view is not None]
        for d in res.objects:
            if d.view is None:
                out[int(d.instance_id)] = _fail(d.instance_id, "no_view_facts",
                                                "the descriptor parameters have compute_facts=false")
        t2 = t3 = t4 = t1
        if objs:
            imgs = np.stack([d.images for d in objs]).astype(DESCRIPTOR_DTYPE)
            x = {"m1": layer_features(imgs, self.max_layers, None, "tops")} if "m1" in self.families else {}
            if self.with_embeddings:
                emb = np.stack([d.embeddings for d in objs]).astype(DESCRIPTOR_DTYPE)
                x["m2"] = layer_features(imgs, self.max_layers, emb, "tops2")
            plan = plan_views([d.view for d in objs], self.params, self.max_layers)
            t2 = time.perf_counter()
            probs, ok = {}, np.ones(len(objs), dtype=bool)
            for f, sp in predict_families(self.predictor, x, plan, self.families).items():
                probs[f], ok = sp.probs, ok & sp.available
            t3 = time.perf_counter()
            keep = np.flatnonzero(ok)
            sub = plan.take(keep)
            fams, meths = decide_methods({f: p[keep] for f, p in probs.items()}, sub, self.possible,
                                         (self.method,), self.params.fusion)
            md = meths[self.method]
            t4 = time.perf_counter()
            cn = self.class_names
            for i in np.flatnonzero(~ok):
                d = objs[int(i)]
                sets = [VIEW_SETS[int(s)] for s in plan.sets[i] if s >= 0]
                out[int(d.instance_id)] = _fail(d.instance_id, "no_model",
                                                f"the library has no model for view set(s) {sets} with "
                                                f"L={int(plan.layers[i])}")
            for j, i in enumerate(keep):
                d = objs[int(i)]
                by = int(md.decided_by[j])
                fam_rows = tuple((f, cn[int(fams[f].label[j])], float(fams[f].prob[j]), PATHS[int(fams[f].path[j])])
                                 for f in ("m1", "m2") if f in fams)
                deciding = fams["fused"] if "fused" in fams else fams[_BY[by]] if by >= 0 else None
                out[int(d.instance_id)] = Recognition(
                    instance_id=int(d.instance_id), label=cn[int(md.label[j])], probability=float(md.prob[j]),
                    decided_by=_BY[by], view_sets=tuple(VIEW_SETS[int(s)] for s in sub.sets[j] if s >= 0),
                    layers=int(sub.layers[j]), path=None if deciding is None else PATHS[int(deciding.path[j])],
                    families=fam_rows)
        t5 = time.perf_counter()
        self.last_timing = {"describe": t1 - t0, "features": t2 - t1, "models": t3 - t2, "decision": t4 - t3,
                            "total": t5 - t0}
        order = ids_req if ids_req is not None else sorted(out)
        return [out[k] for k in order if k in out]
