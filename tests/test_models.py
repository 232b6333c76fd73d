"""THOR's MLP (spec §5.3): architecture, Keras settings, the grouped trainer, the recipe, determinism."""

from __future__ import annotations

import math
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from thor2exp.data.datamodules import make_dataloader
from thor2exp.errors import ConfigError
from thor2exp.models import (LibraryModule, MLPParams, ModelGroup, ThorMLP, TrainParams,
                             clipped_categorical_crossentropy, lr_at_epoch, make_optimizer, model_seed)


def test_parameter_count_m1_l7_matches_the_keras_summary():
    m = ThorMLP(7 * 1024, 17)
    # Dense 7168->512, BN(512), 512->256, BN, 256->128, BN, 128->64, BN, 64->17, BN(17): by hand
    assert m.n_parameters() == 3_846_067
    buffers = sum(b.numel() for n, b in m.named_buffers() if "running" in n)
    assert buffers == 2 * (512 + 256 + 128 + 64 + 17)  # Keras' non-trainable moving mean / variance
    assert [lin.out_features for lin in m.linears] + [m.out.out_features] == [512, 256, 128, 64, 17]
    m2 = ThorMLP(7 * (1024 + 12 * 31), 17)
    assert m2.linears[0].in_features == 7 * (1024 + 372)


def test_keras_batchnorm_momentum_and_eps():
    m = ThorMLP(8, 3)
    for bn in [*m.norms, m.out_norm]:
        assert bn.eps == 1e-3 and bn.momentum == pytest.approx(0.01)
    bn = m.norms[0]
    bn.train()
    h = torch.randn(64, bn.num_features, generator=torch.Generator().manual_seed(0)) + 3.0
    bn(h)
    # Keras BatchNormalization(momentum=0.99): moving = 0.99 * moving + 0.01 * batch statistic
    assert torch.allclose(bn.running_mean, 0.01 * h.mean(0), atol=1e-6)
    assert torch.allclose(bn.running_var, 0.99 * 1.0 + 0.01 * h.var(0, unbiased=True), atol=1e-5)
    t = ThorMLP(8, 3, {"preset": "torch"})
    assert t.norms[0].eps == 1e-5 and t.norms[0].momentum == pytest.approx(0.1) and t.params.loss == "logits"


def test_glorot_uniform_init_and_zero_bias_and_seeded():
    m = ThorMLP(2048, 17, seed=3)
    w = m.linears[0].weight
    limit = math.sqrt(6.0 / (2048 + 512))
    w = w.detach()
    assert float(w.abs().max()) <= limit and float(w.abs().max()) > 0.99 * limit
    assert float(w.std()) == pytest.approx(limit / math.sqrt(3.0), rel=0.01)
    assert all(float(lin.bias.abs().max()) == 0.0 for lin in [*m.linears, m.out])
    again = ThorMLP(2048, 17, seed=3)
    other = ThorMLP(2048, 17, seed=4)
    assert torch.equal(again.linears[0].weight, w) and not torch.equal(other.linears[0].weight, w)
    t = ThorMLP(2048, 17, {"preset": "torch"}, seed=3)
    assert float(t.linears[0].bias.abs().max()) > 0 and float(t.linears[0].weight.abs().max()) <= 1 / math.sqrt(2048)


def test_forward_shapes_dropout_and_unknown_keys():
    m = ThorMLP(16, 4)
    x = torch.randn(5, 16)
    m.eval()
    assert m(x).shape == (5, 4) and torch.allclose(m.predict_proba(x).sum(1), torch.ones(5))
    assert torch.equal(m(x), m(x))  # eval: no dropout
    m.train()
    a, b = m(x), m(x)
    assert not torch.equal(a, b)  # train: dropout masks differ per call
    before = m.norms[0].running_mean.clone()
    one = m(x[:1])  # a last batch of one sample: running statistics, no update
    assert one.shape == (1, 4) and torch.equal(m.norms[0].running_mean, before)
    with pytest.raises(ConfigError, match="hiden"):
        ThorMLP(16, 4, {"hiden": [3]})
    with pytest.raises(ConfigError, match="preset"):
        MLPParams(preset="tf")


def test_clipped_categorical_crossentropy_is_keras():
    scores = torch.tensor([[2.0, 0.0, -1.0], [0.0, 0.0, 40.0]])
    y = torch.tensor([0, 0])
    p = torch.softmax(scores, 1)
    expect = -(math.log(float(p[0, 0])) + math.log(1e-7)) / 2  # second sample: p ~ e^-40 is clipped to 1e-7
    assert float(clipped_categorical_crossentropy(scores, y)) == pytest.approx(expect, rel=1e-6)
    s = scores.clone().requires_grad_(True)
    clipped_categorical_crossentropy(s, y).backward()
    assert float(s.grad[1].abs().max()) == 0.0  # clipped: no gradient, as tf.clip_by_value


def test_lr_schedule_by_epoch():
    p = TrainParams()
    assert (p.lr, p.lr_decayed, p.decay_after_epoch, p.epochs, p.adam_eps) == (1e-2, 1e-3, 50, 100, 1e-7)
    assert [lr_at_epoch(e, p) for e in (0, 49, 50, 51, 99)] == [1e-2, 1e-2, 1e-2, 1e-3, 1e-3]
    with pytest.raises(ConfigError, match="weights"):
        TrainParams(weights="middle")


def _batches(n_batches: int, bs: int, dim: int, n_classes: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n_batches):
        b = bs if i < n_batches - 1 else bs - 3  # a last partial batch
        out.append((torch.rand(b, dim, generator=g), torch.randint(0, n_classes, (b,), generator=g)))
    return out


@pytest.mark.parametrize("impl", ["fused", "foreach", "for_loop"])
def test_group_trains_each_model_exactly_as_alone(impl):
    per, layers, k = 24, [1, 2, 3], 4
    tp = TrainParams(optimizer_impl=impl)
    batches = _batches(6, 16, per * 3, k)
    group = ModelGroup(per, layers, k, seed=7)
    opt = make_optimizer(group.parameters(), tp)
    group.train()
    for x, y in batches:
        opt.zero_grad()
        torch.stack(group.losses(group(x), y)).sum().backward()
        opt.step()
    for v in layers:
        alone = ThorMLP(v * per, k, seed=model_seed(7, v))
        assert all(torch.equal(a, b) for a, b in zip(alone.state_dict().values(),
                                                      ThorMLP(v * per, k, seed=model_seed(7, v)).state_dict().values()))
        o = make_optimizer(alone.parameters(), tp)
        alone.train()
        for x, y in batches:
            o.zero_grad()
            alone.loss(alone(x[:, :v * per].contiguous()), y).backward()
            o.step()
        got = group.model(v).state_dict()
        for name, t in alone.state_dict().items():
            assert torch.equal(t, got[name]), (v, name)
        assert not torch.equal(alone.linears[0].weight, ThorMLP(v * per, k, seed=model_seed(7, v)).linears[0].weight)


class _Arrays(torch.utils.data.Dataset):
    """Whole-batch gathers, as the cache datasets."""

    def __init__(self, x, y):
        self.x, self.y = x, y

    def __len__(self):
        return len(self.y)

    def __getitems__(self, idx):
        idx = torch.as_tensor(np.asarray(idx))
        return self.x[idx], self.y[idx]


def _fit(seed: int, epochs: int = 2, layers=(1, 2), weights: str = "last", **trainer_kw):
    L.seed_everything(seed, verbose=False)
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(90, 2 * 16, generator=g), torch.randint(0, 3, (90,), generator=g)
    x[y == 1, :4] += 1.0
    tr = make_dataloader(_Arrays(x[:70], y[:70]), 8, shuffle=True, seed=seed)
    va = make_dataloader(_Arrays(x[70:], y[70:]), 8)
    module = LibraryModule(16, list(layers), 3, ["a", "b", "c"], {}, {"epochs": epochs, "decay_after_epoch": 0,
                                                                       "weights": weights}, seed=seed)
    lrs = []

    class Rec(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if batch_idx == 0:
                lrs.append(trainer.optimizers[0].param_groups[0]["lr"])

    trainer = L.Trainer(max_epochs=epochs, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                        callbacks=[Rec()], **trainer_kw)
    trainer.fit(module, tr, va)
    return module, trainer, lrs


def test_lightning_module_same_seed_bit_identical_and_metrics():
    a, ta, lrs = _fit(5)
    b, _, _ = _fit(5)
    c, _, _ = _fit(6)
    sa, sb, sc = a.group.state_dict(), b.group.state_dict(), c.group.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert lrs == [1e-2, 1e-3]  # decay_after_epoch=0: epoch 0 at lr, epoch 1 decayed
    m = ta.callback_metrics
    for name in ("train/loss/L1", "train/acc/L2", "val/loss/L2", "val/acc/L1"):
        assert name in m and math.isfinite(float(m[name]))
    assert a.hparams["per_layer_dim"] == 16 and a.hparams["seed"] == 5
    assert LibraryModule(**a.hparams).group.input_dim == 32  # rebuilt from plain hyper-parameters


def test_best_weights_option_keeps_the_best_epoch():
    a, _, _ = _fit(5, epochs=3, layers=(1,), weights="best")
    assert a.best_epoch[0] in (0, 1, 2) and a.best_states[0] is not None
    best = a.final_state(1)
    assert all(torch.equal(best[k], v) for k, v in a.best_states[0].items())


def test_inference_imports_do_not_load_lightning():
    """thor2exp.models for inference, the crop stages (crop workers) and thor2-prepare's app with its parameter
    helpers (data.preparing) do not import Lightning; the training names still resolve."""
    import subprocess
    import sys

    code = ("import sys, thor2exp.data.crops, thor2exp.models.library, thor2exp.models.mlp; "
            "from thor2exp.data.preparing import describe_params; describe_params({}); "
            "assert 'lightning' not in sys.modules, 'lightning imported'; "
            "from thor2exp.models import TrainParams; assert 'lightning' in sys.modules; print('ok')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-1500:]


def test_thor2_prepare_does_not_import_lightning(tmp_path):
    """The descriptor app as a user runs it (here up to its missing-folder error, after the config is built)."""
    import os
    import subprocess
    import sys

    code = ("import atexit, sys; atexit.register(lambda: print('lightning' in sys.modules)); "
            "from thor2exp.cli import prepare; sys.argv = ['thor2-prepare', 'dataset.root=missing', '~colornet']; "
            "prepare()")
    env = dict(os.environ, THOR2EXP_OUTPUTS=str(tmp_path / "out"))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                          env=env)
    assert proc.returncode == 2 and "synthetic view library folder is missing" in proc.stderr, proc.stderr[-1500:]
    assert proc.stdout.strip().splitlines()[-1] == "False", "thor2-prepare imported Lightning"
