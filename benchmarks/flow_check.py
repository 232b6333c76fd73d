"""The flow rule's view facts and describe times, this tree vs a baseline revision, on the realistic frame sets.

    PYTHONPATH=src python benchmarks/flow_check.py [--baseline main] [--frames DIR] [--passes 2] [--no-time]

The baseline's ``src/thor2exp/geometry/facts.py`` (``git show REV:...``) is imported beside this tree's as
``thor2exp.geometry._facts_baseline``, and ``describe_frame`` runs once with each ``view_facts`` (everything else is
this tree's code), on every frame of the cached sets ``DIR/procedural`` and ``DIR/meshes`` (``benchmarks/frames.py``,
default ``$THOR2EXP_OUTPUTS/bench_frames``; read only, nothing is rendered). Checked per object: the instance ids and
skips, every view fact but the flows equal (return code, model sets, kept faces, face counts, layer, ...), the flows
equal to rounding: the largest relative flow difference is printed, and the check fails where two flows differ by
more than ``--flow-rtol`` (relative) and ``--flow-atol`` (absolute: flows of planar faces are rounding noise,
~1e-13, in every implementation).

Timing, as ``bench_descriptors.realistic_frame_rows`` (one process, one thread; each frame the fastest of
``--passes`` passes), with the baseline and this tree alternating frame by frame: median and 95th percentile per set.
Exit status 1 if a view fact differs.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse
import importlib.util
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FACTS = "src/thor2exp/geometry/facts.py"


def load_baseline(rev: str, tmp: Path):
    """``thor2exp.geometry.facts`` as of git revision ``rev``, imported as ``thor2exp.geometry._facts_baseline``."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{FACTS}"], check=True, capture_output=True,
                         text=True).stdout
    path = tmp / "_facts_baseline.py"
    path.write_text(src)
    name = "thor2exp.geometry._facts_baseline"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _rel(a: float, b: float) -> float:
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    return abs(a - b) / max(abs(a), abs(b))


def _off(a: float, b: float, rtol: float, atol: float) -> bool:
    return _rel(a, b) > rtol and abs(a - b) > atol


def compare(new, old, flow_rtol: float = 1e-9, flow_atol: float = 1e-9) -> tuple[list[str], list[float]]:
    """(differences, relative flow differences) of two ``describe_frame`` results; a flow off by more than
    ``flow_rtol`` (relative) and ``flow_atol`` (absolute) is a difference."""
    diffs: list[str] = []
    rels: list[float] = []
    if [o.instance_id for o in new.objects] != [o.instance_id for o in old.objects]:
        diffs.append("objects differ")
    if [(k, type(e).__name__) for k, e in new.skipped] != [(k, type(e).__name__) for k, e in old.skipped]:
        diffs.append(f"skips differ: {new.skipped} vs {old.skipped}")
    for a, b in zip(new.objects, old.objects):
        da, db = a.view.to_dict(), b.view.to_dict()
        fa, fb = da.pop("flows"), db.pop("flows")
        if da != db:
            diffs.append(f"instance {a.instance_id}: {da} vs {db}")
        if (fa is None) != (fb is None) or (fa is not None and len(fa) != len(fb)):
            diffs.append(f"instance {a.instance_id}: flows {fa} vs {fb}")
        elif fa is not None:
            rels.extend(_rel(x, y) for x, y in zip(fa, fb))
            if any(_off(x, y, flow_rtol, flow_atol) for x, y in zip(fa, fb)):
                diffs.append(f"instance {a.instance_id}: flows {fa} vs {fb} (baseline)")
    return diffs, rels


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default="main", help="git revision of the baseline facts.py (default main)")
    ap.add_argument("--frames", type=Path, default=None, help="the frame sets' folder (default: benchmarks/frames)")
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--no-time", action="store_true", help="only compare the view facts")
    ap.add_argument("--flow-rtol", type=float, default=1e-9)
    ap.add_argument("--flow-atol", type=float, default=1e-9)
    args = ap.parse_args(argv)

    import cv2
    import open3d as o3d
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)
    o3d.utility.set_max_threads(1)

    sys.path.insert(0, str(ROOT))
    import thor2exp.describe as describe
    from benchmarks.bench_descriptors import _palette
    from benchmarks.frames import cache_dir
    from thor2exp.data import UWISReader
    from thor2exp.describe import DescribeParams, describe_frame

    frames_dir = args.frames or cache_dir()
    params = DescribeParams()
    palette = _palette()
    new_vf = describe.view_facts
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        old_vf = load_baseline(args.baseline, Path(tmp)).view_facts

        def run(f, vf):
            describe.view_facts = vf
            try:
                return describe_frame(f.rgb, f.depth_m, f.labels, f.intrinsics, params, palette, sorted(f.instances))
            finally:
                describe.view_facts = new_vf

        for kind in ("procedural", "meshes"):
            root = frames_dir / kind
            if not root.is_dir():
                print(f"{kind}: {root} absent, skipped")
                continue
            reader = UWISReader(root)
            frames = [reader.load(fid) for fid in reader.frame_ids()]
            rels: list[float] = []
            n_flow = n_bad = 0
            for f in frames:
                new, old = run(f, new_vf), run(f, old_vf)
                diffs, r = compare(new, old, args.flow_rtol, args.flow_atol)
                n_flow += sum(o.view.flows is not None for o in new.objects)
                rels.extend(r)
                for d in diffs:
                    print(f"  {kind} {f.frame_id}: {d}")
                n_bad += len(diffs)
            worst = max(rels, default=0.0)
            over = sum(x > args.flow_rtol for x in rels)
            bad += n_bad
            print(f"{kind}: {len(frames)} frames, {n_flow} flow-rule objects ({len(rels)} flows): view facts "
                  f"{'equal' if not n_bad else 'DIFFER'}, max relative flow difference {worst:.3g}"
                  f"{f' ({over} above {args.flow_rtol:g})' if over else ''}")
            if args.no_time:
                continue
            best = {"baseline": [math.inf] * len(frames), "this tree": [math.inf] * len(frames)}
            for _ in range(args.passes):
                for i, f in enumerate(frames):
                    for name, vf in (("baseline", old_vf), ("this tree", new_vf)) if i % 2 else (
                            ("this tree", new_vf), ("baseline", old_vf)):
                        t0 = time.perf_counter()
                        run(f, vf)
                        best[name][i] = min(best[name][i], (time.perf_counter() - t0) * 1e3)
            for name, ms in best.items():
                a = np.asarray(ms)
                print(f"  describe_frame, {name:9s}: median {np.median(a):6.1f} ms, p95 {np.percentile(a, 95):6.1f} ms,"
                      f" max {a.max():6.1f} ms (load {os.getloadavg()[0]:.2f})")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
