"""How often the point order changes THOR's model-set choice (docs/DEVIATIONS.md, "Point order and the flow rule").

The flow rule (spec §6.4 step 21) walks each line of a face in array order. The project sorts the rows
(``facts.point_order=canonical``, the default); THOR keeps Open3D's voxel output order followed by the boundary
points in pixel order (``cloud.voxel_order=open3d`` + ``facts.point_order=cloud``). This script describes every
frame of a UW-IS-layout dataset (e.g. the scenes of ``thor2-render job=scenes``) both ways, on top of a descriptor
preset, and counts the objects whose model sets differ::

    PYTHONPATH=src python scripts/flow_order.py /path/to/scenes [--base default|reference] [--json out.json]
    PYTHONPATH=src python scripts/flow_order.py /path/to/scenes --presets   # default vs reference preset

``--presets`` instead compares the default descriptor preset with ``descriptor=reference`` object by object: how
many TOPS differ (max |difference| > 1e-9), with ``view.obb`` alone switched and with every switch.

Only objects that take the flow rule (return code 4, camera face neither the largest nor the smallest) can differ;
TOPS, return codes and layers never depend on the order.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _params(base: str, thor_order: bool):
    from hydra import compose, initialize_config_dir

    from thor2exp.config import build_params
    from thor2exp.describe import DescribeParams

    over = [f"descriptor={base}"]
    if thor_order:
        over += ["descriptor.cloud.voxel_order=open3d", "descriptor.facts.point_order=cloud"]
    else:
        over += ["descriptor.cloud.voxel_order=index", "descriptor.facts.point_order=canonical"]
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("prepare_app", overrides=over)
    return build_params(DescribeParams, cfg.descriptor, "descriptor")


def measure(root: Path, base: str = "default") -> dict:
    import numpy as np

    from thor2exp.data.uwis import UWISReader
    from thor2exp.describe import describe_frame
    from thor2exp.geometry.facts import needs_flow

    modes = {"project": _params(base, False), "thor": _params(base, True)}
    reader = UWISReader(root)
    n_obj = n_flow = n_diff = 0
    skips = {m: Counter() for m in modes}
    diffs = []
    for fid in reader.frame_ids():
        frame = reader.load_or_skip(fid)  # a corrupt frame is counted in reader.skips
        if frame is None or not frame.instances:
            continue
        ids = sorted(frame.instances)
        res = {m: describe_frame(frame.rgb, frame.depth_m, frame.labels, frame.intrinsics, p, instance_ids=ids)
               for m, p in modes.items()}
        for m, r in res.items():
            skips[m].update(s.reason for _, s in r.skipped)
        got = {m: {d.instance_id: d for d in r.objects} for m, r in res.items()}
        for k in sorted(set(got["project"]) & set(got["thor"])):
            a, b = got["project"][k].view, got["thor"][k].view
            assert np.array_equal(got["project"][k].images, got["thor"][k].images)  # TOPS never depend on it
            assert (a.return_code, a.layers) == (b.return_code, b.layers)
            n_obj += 1
            if needs_flow(a.return_code, a.face_areas):
                n_flow += 1
                if a.model_sets != b.model_sets:
                    n_diff += 1
                    diffs.append({"frame": fid, "instance": k, "project": list(a.model_sets),
                                  "thor": list(b.model_sets), "flows_project": list(a.flows),
                                  "flows_thor": list(b.flows)})
    return {"root": str(root), "base": base, "frames": len(reader.frame_ids()), "objects_in_both": n_obj,
            "flow_rule_objects": n_flow, "model_sets_differ": n_diff,
            "differ_of_flow_objects": (n_diff / n_flow) if n_flow else None,
            "differ_of_all_objects": (n_diff / n_obj) if n_obj else None,
            "skips": {m: dict(c) for m, c in skips.items()}, "reader_skips": dict(reader.skips.by_reason),
            "differences": diffs}


def compare_presets(root: Path) -> dict:
    """Objects whose TOPS / model sets differ between the default preset and the reference preset (all switches),
    and between the reference preset and the reference preset with the default ``view.obb=fixed``."""
    import numpy as np

    from thor2exp.data.uwis import UWISReader
    from thor2exp.describe import describe_frame

    ref = _params("reference", True)
    import dataclasses

    modes = {"default": _params("default", False), "reference_obb_fixed":
             dataclasses.replace(ref, view=dataclasses.replace(ref.view, obb="fixed")), "reference": ref}
    reader = UWISReader(root)
    n = Counter()
    for fid in reader.frame_ids():
        frame = reader.load_or_skip(fid)
        if frame is None or not frame.instances:
            continue
        ids = sorted(frame.instances)
        got = {m: {d.instance_id: d for d in describe_frame(frame.rgb, frame.depth_m, frame.labels,
                                                             frame.intrinsics, p, instance_ids=ids).objects}
               for m, p in modes.items()}
        for m in ("default", "reference_obb_fixed"):
            for k in sorted(set(got[m]) & set(got["reference"])):
                a, b = got[m][k], got["reference"][k]
                n[f"{m}_objects"] += 1
                n[f"{m}_tops_differ"] += bool(np.abs(a.tops() - b.tops()).max() > 1e-9)
                n[f"{m}_model_sets_differ"] += a.view.model_sets != b.view.model_sets
            n[f"{m}_only_one_described"] += len(set(got[m]) ^ set(got["reference"]))
    return {"root": str(root), "frames": len(reader.frame_ids()), **dict(sorted(n.items()))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="UW-IS-layout dataset root (<video>/images/...)")
    ap.add_argument("--base", default="default", choices=("default", "reference"), help="descriptor preset")
    ap.add_argument("--json", type=Path, default=None, help="write the full result here")
    ap.add_argument("--presets", action="store_true", help="compare the default preset with descriptor=reference")
    a = ap.parse_args(argv)
    out = compare_presets(a.root) if a.presets else measure(a.root, a.base)
    if a.json:
        a.json.write_text(json.dumps(out, indent=2))
    summary = {k: v for k, v in out.items() if k != "differences"}
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
