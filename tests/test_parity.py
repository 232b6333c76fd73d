"""Parity with the authors' THOR test code: ../shared/parity (8 primitive UW-IS frames, 35 objects) through the
``descriptor=reference`` preset must give THOR's TOPS (1e-9) and exactly THOR's view facts.

The set is read with the project's own UW-IS reader, as its README describes the reference's reading: frames in
``sorted(glob('*.yaml'))`` order, labels as 8-bit grey, depth in millimetres (/1000), every label value > 0 of the
label image described (``np.unique(labels)``). The set's videos are 1 and 2, which are not UW-IS video ids; the
reader only reads the ids of the UW-IS table (spec §7), so the two folders are linked in as videos 32 and 33.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from thor2exp.config import build_params
from thor2exp.describe import DescribeParams, describe_frame
from thor2exp.geometry import CloudParams, FactsParams
from thor2exp.geometry.facts import needs_flow

REPO = Path(__file__).resolve().parents[1]
LINKED = {"1": "32", "2": "33"}  # parity video -> the UW-IS table id it is read as

#: Every switch of conf/descriptor/reference.yaml (the diff over the default).
PRESET = {
    "cloud": {"boundary_compat": True, "min_interior_points": 0, "voxel_order": "open3d"},
    "view": {"obb": "open3d", "order": "code"},
    "facts": {"flow_compat": True, "layer_rule": "code", "point_order": "cloud"},
}


def _compose(descriptor: str) -> DescribeParams:
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("prepare_app", overrides=[f"descriptor={descriptor}"])
    return build_params(DescribeParams, cfg.descriptor, "descriptor")


def test_reference_preset_is_a_diff_over_the_default():
    ref = _compose("reference")
    assert _compose("default") == DescribeParams()
    assert ref == build_params(DescribeParams, PRESET, "descriptor")
    assert ref != DescribeParams()
    # nothing but the listed switches differs from the default
    assert ref.descriptors == DescribeParams().descriptors and ref.synthetic == DescribeParams().synthetic
    assert ref.cloud.voxel_size_m == CloudParams().voxel_size_m and ref.facts.knn == FactsParams().knn


def _describe_parity(root: Path, params: DescribeParams) -> dict:
    """{'<video>/<fid>_idx<k>': ObjectDescriptor} of every object of the parity set."""
    from thor2exp.data.uwis import UWISReader

    reader = UWISReader(root, strict=True)
    back = {v: k for k, v in LINKED.items()}
    out = {}
    for fid in reader.frame_ids():
        frame = reader.load(fid)
        ids = [int(k) for k in np.unique(frame.labels) if k > 0]  # the reference's np.unique(labels) above 0
        assert ids == sorted(frame.instances)  # every parity object is of an evaluated class
        res = describe_frame(frame.rgb, frame.depth_m, frame.labels, frame.intrinsics, params, instance_ids=ids)
        assert not res.skipped, res.skipped  # the reference logged no error on this set
        video, name = fid.split("/")
        for d in res.objects:
            out[f"{back[video]}/{name}_idx{d.instance_id}"] = d
    return out


@pytest.fixture
def parity_root(parity_dir: Path, tmp_path: Path) -> Path:
    root = tmp_path / "uwis_prim"
    root.mkdir()
    for video, table_id in LINKED.items():
        os.symlink((parity_dir / "uwis_prim" / video).resolve(), root / table_id)
    return root


def test_reference_preset_reproduces_thor_on_the_parity_set(parity_dir, parity_root):
    expected_facts = json.loads((parity_dir / "expected_facts.json").read_text())
    with np.load(parity_dir / "expected_tops.npz", allow_pickle=False) as z:
        expected_tops = {k: z[k] for k in z.files}
    got = _describe_parity(parity_root, _compose("reference"))
    assert sorted(got) == sorted(expected_facts) and len(got) == 35
    assert sorted(k.replace("/", "__") for k in got) == sorted(expected_tops)
    worst = 0.0
    flow_objects = []
    for key, d in got.items():
        exp_tops = expected_tops[key.replace("/", "__")]
        assert exp_tops.shape == (7, 1024)
        diff = float(np.abs(d.tops() - exp_tops.reshape(-1)).max())
        worst = max(worst, diff)
        assert diff <= 1e-9, (key, diff)
        e, v = expected_facts[key], d.view
        assert v.layers == e["l"] + 1, key  # THOR's 0-based l -> the 1-based layer count
        assert list(v.model_sets) == e["modeltypes"], (key, v.model_sets, v.flows)
        assert v.return_code == e["returncode"], key
        np.testing.assert_allclose(v.face_areas, e["selectedareas"], rtol=1e-9, atol=0, err_msg=key)
        if needs_flow(v.return_code, v.face_areas):
            assert v.flows is not None and all(np.isfinite(f) for f in v.flows), key
            flow_objects.append(key)
    # the flow rule decides three of the objects; 2/0000 label 1 is the one a NaN flow used to get wrong
    assert sorted(flow_objects) == ["1/0002_idx5", "2/0000_idx1", "2/0002_idx1"]
    assert got["2/0000_idx1"].view.model_sets == ("side", "top")
    print(f"parity: {len(got)} objects, max |TOPS - THOR| = {worst:.2e}; flows "
          f"{ {k: got[k].view.flows for k in flow_objects} }")


def test_reference_preset_walks_the_flow_in_thors_point_order(parity_root):
    """describe_cloud with facts.point_order=cloud feeds the flow rule the cloud's own row order (with
    cloud.voxel_order=open3d: THOR's), not the sorted rows: equal to the facts of the aligned rows put back in
    input order, and different from the sorted-order flows on this object."""
    from thor2exp.data.uwis import UWISReader
    from thor2exp.describe import _apply_order, canonical_permutation, describe_cloud
    from thor2exp.geometry import align_object, object_cloud, view_facts

    params = _compose("reference")
    frame = UWISReader(parity_root).load("33/0000")
    cloud = object_cloud(frame.rgb, frame.depth_m, frame.labels, 1, frame.intrinsics, params.cloud)
    d = describe_cloud(cloud, params)
    order = canonical_permutation(cloud)
    aligned = align_object(_apply_order(cloud, order), params.view)
    back = np.argsort(order)  # sorted row of each input row
    flat_in = np.vstack([aligned.flat[:-2][back], aligned.flat[-2:]])
    direct = view_facts(flat_in, d.n_layers, aligned.need_to_flip, FactsParams(), aligned.flip_counts)
    assert d.view.flows == direct.flows and d.view.model_sets == ("side", "top")
    sorted_flows = describe_cloud(cloud, build_params(DescribeParams, {**PRESET, "facts": {
        **PRESET["facts"], "point_order": "canonical"}})).view.flows
    assert sorted_flows != d.view.flows


def test_flow_order_script_on_the_parity_set(parity_root, tmp_path):
    """scripts/flow_order.py (the point-order figure of docs/DEVIATIONS.md) as a user runs it: on the parity set
    the 3 flow-rule objects get THOR's sets in both orders, so no choice differs."""
    import subprocess
    import sys

    out = tmp_path / "order.json"
    env = {**os.environ, "PYTHONPATH": str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "flow_order.py"), str(parity_root), "--base",
                           "reference", "--json", str(out)], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    assert (res["frames"], res["objects_in_both"], res["flow_rule_objects"], res["model_sets_differ"]) == (8, 35, 3, 0)
    assert res["skips"] == {"project": {}, "thor": {}} and res["differences"] == []
