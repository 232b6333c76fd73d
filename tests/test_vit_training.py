"""ViT training pieces (models/vit_module.py): warm-up + cosine schedule, weight-decay groups, predict_crops."""

import math

import numpy as np
import pytest
import torch

from thor2exp.data.crops import CropRecord, to_tensor
from thor2exp.errors import ConfigError
from thor2exp.models.vit import RGBDViT, ViTParams
from thor2exp.models.vit_module import (ViTModule, ViTTrainParams, lr_factor, param_groups, predict_crops,
                                        vit_method_columns)

SMALL = dict(arch="vit_tiny_patch16_224", embed_dim=32, depth=1, num_heads=2, img_size=32)


def test_warmup_then_cosine():
    f = [lr_factor(s, 100, 10, 0.01) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert f[10] == pytest.approx(1.0) and all(a >= b for a, b in zip(f[10:], f[11:]))
    assert lr_factor(55, 100, 10, 0.01) == pytest.approx(0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert lr_factor(100, 100, 10, 0.01) == pytest.approx(0.01)
    assert lr_factor(0, 10, 0, 0.0) == pytest.approx(1.0)


def test_no_weight_decay_on_norms_biases_and_embeddings():
    m = RGBDViT(ViTParams(**SMALL), 3)
    decay, no = param_groups(m, 0.05)
    names = {id(p): n for n, p in m.named_parameters()}
    nd = {names[id(p)] for p in no["params"]}
    assert {"pos_embed", "cls_token", "norm.weight", "head.bias", "blocks.0.attn.qkv.bias"} <= nd
    assert "blocks.0.attn.qkv.weight" in {names[id(p)] for p in decay["params"]}
    assert len(decay["params"]) + len(no["params"]) == len(list(m.parameters()))
    with pytest.raises(ConfigError, match="min_lr"):
        ViTTrainParams(lr=1e-4, min_lr=1e-3)


def test_predict_crops_forms_agree_and_method_columns():
    module = ViTModule(n_classes=3, class_names=["a", "b", "c"], model=dict(SMALL))
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    nrm = rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    lab, prob = predict_crops(module, (rgb, nrm), batch_size=2)
    assert lab.shape == (5,) and lab.dtype == np.int64 and prob.dtype == np.float64
    with torch.no_grad():
        p = torch.softmax(module.vit.eval()(to_tensor(rgb), to_tensor(nrm)), 1).numpy()
    assert np.array_equal(lab, p.argmax(1)) and np.allclose(prob, p.max(1), atol=1e-6)
    batches = [{"rgb": to_tensor(rgb[:3]), "normals": to_tensor(nrm[:3])},
               {"rgb": to_tensor(rgb[3:]), "normals": to_tensor(nrm[3:])}]
    lab2, prob2 = predict_crops(module.vit, batches)
    assert np.array_equal(lab, lab2) and np.allclose(prob, prob2, atol=1e-6)
    recs = [CropRecord(i, f"41/{i:06d}", 1, "a", 0, {}) for i in range(5)]
    cols = vit_method_columns(recs, lab, prob, ["a", "b", "c"])
    assert cols[("41/000002", 1)] == {"vit_label": "abc"[lab[2]], "vit_prob": f"{prob[2]:.6f}"}
    with pytest.raises(ConfigError):
        vit_method_columns(recs[:2], lab, prob, ["a", "b", "c"])
