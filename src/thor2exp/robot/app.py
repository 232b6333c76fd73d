"""The ``thor2-recognize`` app: a folder of frames in the UW-IS layout × a trained library -> predictions
(JSON lines, one line per frame) and annotated images (docs/recognize.md).

Per frame every instance of the label image is recognised by :class:`thor2exp.robot.recognize.Recognizer` (no Hydra
below this file). Annotated images: a box per instance, green when the label equals the ground truth, red when
it does not, yellow when the frame names no ground-truth class for it, grey for an instance that was not
recognised (with its reason), as the paper's Fig. 4.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..config import to_plain
from ..errors import ConfigError, DiskFullError, disk_full_as_error, require_keys
from ..interrupt import Interrupted
from ..runinfo import atomic_write_bytes, atomic_write_text, write_run_info

__all__ = ["run_recognize", "annotate"]

_KEYS = ("paths", "input", "library", "method", "fusion", "layer_source", "rules", "workers", "colornet_dir", "dataset",
         "images", "max_frames", "progress", "hydra")

#: RGB colours of the boxes (drawn on the RGB image)
_COLOURS = {"correct": (0, 200, 0), "wrong": (220, 0, 0), "no_truth": (230, 200, 0), "not_recognised": (150, 150, 150)}


def annotate(rgb: np.ndarray, labels: np.ndarray, recs: list[Any], truth: Mapping[int, str]) -> np.ndarray:
    """A copy of ``rgb`` with a box and the predicted name (or the reason) per recognition."""
    import cv2

    img = np.ascontiguousarray(rgb).copy()
    for r in recs:
        ys, xs = np.nonzero(labels == r.instance_id)
        if not len(xs):
            continue
        if not r.recognised:
            kind, text = "not_recognised", str(r.reason)
        elif r.instance_id in truth:
            kind, text = ("correct" if truth[r.instance_id] == r.label else "wrong"), r.label
        else:
            kind, text = "no_truth", r.label
        col = _COLOURS[kind]
        x0, y0, x1, y1 = int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())
        cv2.rectangle(img, (x0, y0), (x1, y1), col, 2)
        if r.recognised:
            text = f"{text} {r.probability:.2f}"
        cv2.putText(img, text, (x0, max(y0 - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA)
    return img


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())  # an interrupted write leaves no half image


def append_line(out: Any, data: bytes, path: Path) -> None:
    """Append one whole line to the unbuffered binary file ``out`` (``path``): on a full disk the file is cut back
    to the lines before it (no torn last line) and :class:`~thor2exp.errors.DiskFullError` names ``path``."""
    end = out.tell()
    try:
        with disk_full_as_error(path):
            view = memoryview(data)
            while view:  # a raw write may be short; the next one then reports why
                view = view[out.write(view):]
    except DiskFullError:
        out.truncate(end)
        raise


def tally_predictions(path: Path) -> tuple[dict[str, int], dict[str, int]]:
    """Frame / object counts and the not-recognised reasons of a ``predictions.jsonl`` (one JSON line per frame)."""
    counts = {"frames": 0, "objects": 0, "recognised": 0, "with_truth": 0, "correct": 0}
    reasons: dict[str, int] = {}
    for line in Path(path).read_text().splitlines():
        counts["frames"] += 1
        for d in json.loads(line)["objects"]:
            counts["objects"] += 1
            if d["reason"] is None:
                counts["recognised"] += 1
                if d["true_class"] is not None:
                    counts["with_truth"] += 1
                    counts["correct"] += int(d["true_class"] == d["label"])
            else:
                reasons[str(d["reason"])] = reasons.get(str(d["reason"]), 0) + 1
    return counts, reasons


def run_recognize(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Recognise every frame of ``input``; write ``predictions.jsonl``, ``images/`` and ``recognize_summary.json``."""
    from tqdm.auto import tqdm

    from ..data.frames import build_reader
    from .recognize import Recognizer

    t0 = time.perf_counter()
    c = dict(to_plain(cfg) or {})
    c.pop("hydra", None)
    c.pop("paths", None)
    require_keys(c, _KEYS, "recognize_app")
    for key in ("input", "library"):
        if c.get(key) in (None, "", "???"):
            raise ConfigError(f"recognize_app.{key}: required (e.g. {key}=...)")
    if not Path(c["input"]).is_dir():
        raise ConfigError(f"input={c['input']}: no such folder (frames in the UW-IS layout, <video>/images/)")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_info(run_dir, c)
    reader = build_reader({"_target_": "uwis", **dict(c.get("dataset") or {}), "root": str(c["input"])})
    fids = list(reader.frame_ids())
    if c.get("max_frames") is not None:
        fids = fids[:int(c["max_frames"])]
    if not fids:
        raise ConfigError(f"input={c['input']}: no frames found (expected <video>/images/<id>_rgb.png ...)")
    img_dir = run_dir / "images"
    pred_path = run_dir / "predictions.jsonl"
    interrupted, stop = False, None
    stage_sum = {}
    with Recognizer.load(c["library"], method=str(c.get("method", "thor2")), workers=int(c.get("workers", 1)),
                         fusion=str(c.get("fusion", "final")), layer_source=str(c.get("layer_source", "view")),
                         rules=c.get("rules"), colornet_dir=c.get("colornet_dir")) as rec, \
            open(pred_path, "wb", buffering=0) as out:
        bar = tqdm(fids, desc="frames", unit="frame", disable=not bool(c.get("progress", True)))
        try:
            for fid in bar:
                frame = reader.load(fid)
                recs = rec(frame.rgb, frame.depth_m, frame.labels, frame.intrinsics)
                for k, v in rec.last_timing.items():
                    stage_sum[k] = stage_sum.get(k, 0.0) + v
                truth = {int(k): str(v) for k, v in frame.instances.items()}
                objs = []
                for r in recs:
                    d = r.to_dict()
                    d["true_class"] = truth.get(r.instance_id)
                    objs.append(d)
                # The image first, the line last: a frame counts once its line is written (the summary is
                # tallied from predictions.jsonl, so an interruption between two steps cannot make them disagree).
                if bool(c.get("images", True)):
                    _write_png(img_dir / (fid.replace("/", "_") + ".png"),
                               annotate(frame.rgb, frame.labels, recs, truth))
                line = json.dumps({"frame_id": fid, "tags": to_plain(dict(frame.tags)), "objects": objs},
                                  sort_keys=True, default=str) + "\n"
                append_line(out, line.encode(), pred_path)
        except (KeyboardInterrupt, Interrupted) as e:
            interrupted, stop = True, e
        finally:
            bar.close()
    counts, reasons = tally_predictions(pred_path)
    n = max(counts["frames"], 1)
    summary = {"input": str(c["input"]), "library": str(c["library"]), "method": c.get("method", "thor2"),
               "counts": counts, "not_recognised": dict(sorted(reasons.items())), "interrupted": interrupted,
               "accuracy": (counts["correct"] / counts["with_truth"]) if counts["with_truth"] else None,
               "mean_ms_per_frame": {k: round(1000 * v / n, 3) for k, v in sorted(stage_sum.items())},
               "files": {"predictions": str(pred_path), "images": str(img_dir) if c.get("images", True) else None},
               "seconds": round(time.perf_counter() - t0, 3)}
    atomic_write_text(run_dir / "recognize_summary.json", json.dumps(summary, indent=2, sort_keys=True))
    acc = "n/a" if summary["accuracy"] is None else f"{100 * summary['accuracy']:.1f} %"
    print(f"thor2-recognize: {counts['frames']} frames, {counts['recognised']}/{counts['objects']} objects "
          f"recognised, accuracy against ground truth {acc}; not recognised: {reasons or 'none'}"
          + (" (interrupted)" if interrupted else ""), flush=True)
    if interrupted:
        raise stop  # type: ignore[misc]
    return summary
