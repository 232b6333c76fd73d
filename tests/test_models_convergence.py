"""Convergence figures of a trained model (models.convergence), the training plan of jobs > 1 (models.schedule),
and what thor2-train records of them: model.json's convergence / history, the recalibrated BN statistics, the
summary's not_converged list and the learning-curve figure."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from thor2exp.models.convergence import (accuracy, bn_state, convergence_report, first_bn_variance_ratio,
                                         population_bn_statistics, set_bn_statistics, verdict)
from thor2exp.models.app import run_train
from thor2exp.models.library import load_model
from thor2exp.models.mlp import ThorMLP
from thor2exp.models.schedule import longest_first, plan_units, unit_cost

from test_models_app import base_overrides, compose_cfg, lib, small_net  # noqa: F401 (fixtures)


def _data(n=200, d=12, classes=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    y = torch.arange(n) % classes
    x = torch.randn(n, d, generator=g) * 0.01 + torch.nn.functional.one_hot(y, d).float() * 0.05
    return x, y


def _rows(x, y):
    return lambda pos: (x[torch.as_tensor(pos)], y[torch.as_tensor(pos)])


def _model(d=12, classes=3):
    return ThorMLP(d, classes, {"hidden": [16, 8]}, seed=3)


def test_population_statistics_are_the_inference_time_moments_layer_by_layer():
    x, y = _data()
    m = _model()
    stats = population_bn_statistics(m, _rows(x, y), len(x), chunk=37)
    m.eval()
    with torch.no_grad():
        h = m.linears[0](x).double()
        assert torch.allclose(stats["norms.0.running_mean"].double(), h.mean(0), atol=1e-6)
        assert torch.allclose(stats["norms.0.running_var"].double(), h.var(0, unbiased=True), rtol=1e-5)
        # layer 2 sees layer 1 normalised with ITS population statistics (not the model's running ones)
        bn = m.norms[0]
        z = torch.relu((h.float() - stats["norms.0.running_mean"]) / torch.sqrt(stats["norms.0.running_var"] + bn.eps)
                       * bn.weight + bn.bias)
        h2 = m.linears[1](z).double()
        assert torch.allclose(stats["norms.1.running_mean"].double(), h2.mean(0), atol=1e-5)
    assert set(stats) == {"norms.0.running_mean", "norms.0.running_var", "norms.1.running_mean",
                          "norms.1.running_var", "out_norm.running_mean", "out_norm.running_var"}


def test_the_checks_leave_the_model_bit_for_bit_as_it_was():
    x, y = _data()
    m = _model()
    m.train()
    with torch.no_grad():
        for i in range(0, len(x), 32):   # a few training-mode batches: running statistics move
            m(x[i:i + 32])
    before = {k: v.clone() for k, v in m.state_dict().items()}
    rep, stats = convergence_report(m, (_rows(x, y), len(x)), (_rows(x[:50], y[:50]), 50), batch_size=16)
    after = m.state_dict()
    assert m.training and before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)           # num_batches_tracked included
    assert set(rep["accuracy"]["train"]) == {"eval", "batch", "recalibrated"}
    assert rep["not_converged"] == bool(rep["reasons"])


def test_a_model_with_initial_running_statistics_is_not_converged_and_recalibration_fixes_it():
    x, y = _data(n=300)
    x = x + 1.0  # an offset: the first layer's outputs have a large mean that the running mean has not reached
    m = _model()
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    m.train()
    for _ in range(20):  # 120 batch-statistics steps; with momentum 0.01 the running statistics lag far behind
        for i in range(0, len(x), 50):
            opt.zero_grad()
            torch.nn.functional.cross_entropy(m(x[i:i + 50]), y[i:i + 50]).backward()
            opt.step()
    rows = _rows(x, y)
    ratio = first_bn_variance_ratio(m, rows, len(x))
    assert ratio > 1.25            # the first layer's outputs have a tiny variance; the running one is still ~1
    rep, stats = convergence_report(m, (rows, len(x)), (rows, len(x)))
    assert rep["not_converged"] and any("variance ratio" in r for r in rep["reasons"])
    set_bn_statistics(m, stats)
    assert first_bn_variance_ratio(m, rows, len(x)) == pytest.approx(1.0, abs=0.02)
    assert accuracy(m, rows, len(x), "eval") == rep["accuracy"]["val"]["recalibrated"]
    assert rep["accuracy"]["val"]["recalibrated"] > rep["accuracy"]["val"]["eval"]


def test_verdict_thresholds():
    ok = {"val": {"eval": 0.60, "recalibrated": 0.69}}
    assert verdict(ok, 1.0) == [] and verdict(ok, 0.8) == [] and verdict(ok, 1.25) == []
    assert "trails" in verdict({"val": {"eval": 0.50, "recalibrated": 0.61}}, 1.0)[0]
    assert "outside [0.8, 1.25]" in verdict(ok, 0.79)[0] and verdict(ok, float("nan"))
    assert len(verdict({"val": {"eval": 0.1, "recalibrated": 0.9}}, 400.0)) == 2


def test_bn_state_round_trip():
    m = _model()
    s = bn_state(m)
    assert all(k.endswith(("running_mean", "running_var")) for k in s)
    set_bn_statistics(m, {k: v + 1 for k, v in s.items()})
    assert torch.equal(m.norms[0].running_mean, s["norms.0.running_mean"] + 1)


@pytest.mark.parametrize("n_jobs", [1, 2, 3, 4])
def test_the_plan_covers_every_model_once_and_balances_the_processes(n_jobs):
    groups = [(922, 1024, list(range(1, 7))), (922, 1024, list(range(1, 7))), (1638, 1024, list(range(1, 7))),
              (922, 1737, list(range(1, 7))), (922, 1737, list(range(1, 7))), (1638, 1737, list(range(1, 7)))]
    units = plan_units(groups, n_jobs)
    for g, (_, _, layers) in enumerate(groups):
        assert sorted(v for gg, ls in units if gg == g for v in ls) == layers
    costs = [unit_cost(groups[g][0], groups[g][1], ls) for g, ls in units]
    assert costs == sorted(costs, reverse=True)            # submitted largest first
    _, span = longest_first(costs, n_jobs)
    whole = [unit_cost(*g) for g in groups]
    assert span <= longest_first(whole, n_jobs)[1]
    if n_jobs == 1:
        assert len(units) == len(groups)
    else:
        assert span <= 1.03 * sum(costs) / n_jobs          # within 3 % of a perfect split
    assert plan_units(groups, n_jobs) == units             # deterministic


def test_thor2_train_records_convergence_curves_and_recalibrated_statistics(lib, tmp_path):
    over = base_overrides(lib, tmp_path, "family=m1", "view_set=front", "train.epochs=3")
    s = run_train(compose_cfg(over), tmp_path / "run")
    conv = s["convergence"]
    assert conv["n_models"] == len(s["trained"]) >= 1
    assert conv["n_not_converged"] == sum(1 for m in s["models"] if m["not_converged"]) == len(conv["not_converged"])
    for m in conv["not_converged"]:
        assert m["reasons"]
    assert (tmp_path / "run" / "learning_curves.png").stat().st_size > 0
    folder = tmp_path / "library" / "m1" / "front" / "L1"
    info = json.loads((folder / "model.json").read_text())
    assert len(info["history"]["val_acc"]) == 3 and len(info["history"]["train_loss"]) == 3
    assert set(info["convergence"]["accuracy"]["val"]) == {"eval", "batch", "recalibrated"}
    assert info["steps"] > 0 and info["bn_recalibrated"] == "bn_recalibrated.safetensors"
    stats = load_file(str(folder / "bn_recalibrated.safetensors"))
    trained = load_model(folder).model
    recal = load_model(folder, bn_statistics="recalibrated").model
    for k, v in stats.items():
        assert torch.equal(dict(recal.named_buffers())[k], v)
        assert not torch.equal(dict(trained.named_buffers())[k], v)
    # the weights themselves are the same in both
    assert torch.equal(trained.linears[0].weight, recal.linears[0].weight)


def test_diagnose_bn_script_prints_what_thor2_train_recorded(lib, tmp_path):
    """scripts/diagnose_bn.py as a user runs it on a finished job folder: one line per model with the figures
    model.json holds (no recompute)."""
    import subprocess
    import sys

    over = base_overrides(lib, tmp_path, "family=m1", "view_set=front", "train.epochs=2")
    s = run_train(compose_cfg(over), tmp_path / "run")
    job = tmp_path / "job"
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "config.yaml").write_text("seed: 1\n")
    (job / "run_summary.json").write_text(json.dumps({"library": {"dir": str(tmp_path / "library")}}))
    script = Path(__file__).resolve().parents[1] / "scripts" / "diagnose_bn.py"
    p = subprocess.run([sys.executable, str(script), str(job), "m1", "front"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    rows = [ln for ln in p.stdout.splitlines() if ln.startswith("m1/front/L")]
    assert len(rows) == len(s["trained"]) >= 1
    info = json.loads((tmp_path / "library" / "m1" / "front" / "L1" / "model.json").read_text())
    conv = info["convergence"]
    (row,) = [r for r in rows if r.startswith("m1/front/L1 |")]
    cells = [c.strip() for c in row.split("|")]
    assert cells[1] == str(info["steps"])
    assert [float(v) for v in cells[2].split("/")] == [round(100 * conv["accuracy"]["val"][k], 1)
                                                       for k in ("eval", "batch", "recalibrated")]
    assert cells[4] == f"{conv['bn_ratio']:.3g}"
    assert cells[5] == ("converged" if not conv["not_converged"] else "NOT CONVERGED: " + "; ".join(conv["reasons"]))
