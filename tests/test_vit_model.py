"""The plain-torch ViT (models/vit.py): timm parameter layout, weight loading from local files, fusion shapes."""

import collections

import pytest
import torch

from thor2exp.errors import ConfigError, DatasetError
from thor2exp.models.vit import RGBDViT, ViTParams, WeightsMismatch, load_timm_weights


def timm_keys(D, depth, tokens=197, chans=3, classes=1000):
    """timm's vit_*_patch16_224 state-dict layout, written out here independently of the library."""
    sd = collections.OrderedDict()
    sd["cls_token"] = (1, 1, D)
    sd["pos_embed"] = (1, tokens, D)
    sd["patch_embed.proj.weight"] = (D, chans, 16, 16)
    sd["patch_embed.proj.bias"] = (D,)
    for i in range(depth):
        for name, shape in [("norm1.weight", (D,)), ("norm1.bias", (D,)), ("attn.qkv.weight", (3 * D, D)),
                            ("attn.qkv.bias", (3 * D,)), ("attn.proj.weight", (D, D)), ("attn.proj.bias", (D,)),
                            ("norm2.weight", (D,)), ("norm2.bias", (D,)), ("mlp.fc1.weight", (4 * D, D)),
                            ("mlp.fc1.bias", (4 * D,)), ("mlp.fc2.weight", (D, 4 * D)), ("mlp.fc2.bias", (D,))]:
            sd[f"blocks.{i}.{name}"] = shape
    sd["norm.weight"], sd["norm.bias"] = (D,), (D,)
    sd["head.weight"], sd["head.bias"] = (classes, D), (classes,)
    return sd


def fake_weights(layout, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(s, generator=g) for k, s in layout.items()}


def shapes(model):
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


@pytest.mark.parametrize("arch,D", [("vit_tiny_patch16_224", 192), ("vit_base_patch16_224", 768)])
def test_parameter_layout_equals_timm(arch, D):
    m = RGBDViT(ViTParams(arch=arch, fusion="rgb"), n_classes=1000)
    assert shapes(m) == dict(timm_keys(D, 12))
    late = RGBDViT(ViTParams(arch=arch), n_classes=17) if arch.startswith("vit_tiny") else None
    if late is not None:
        want = dict(timm_keys(D, 12, classes=17))
        want["head.weight"] = (17, 2 * D)
        assert shapes(late) == want


@pytest.mark.parametrize("suffix", [".safetensors", ".pth"])
def test_weights_round_trip_from_a_timm_layout_file(tmp_path, suffix):
    sd = fake_weights(timm_keys(192, 12))
    path = tmp_path / f"vit_tiny{suffix}"
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file(sd, str(path))
    else:
        torch.save({"state_dict": sd}, str(path))
    m = RGBDViT(ViTParams(arch="vit_tiny_patch16_224", weights=str(path)), n_classes=5)
    rep = m.load_report
    assert set(rep.ignored) == {"head.weight", "head.bias"} and not rep.adapted and len(rep.loaded) == len(sd) - 2
    own = m.state_dict()
    for k, v in sd.items():
        if not k.startswith("head."):
            assert torch.equal(own[k], v), k
    assert own["head.weight"].shape == (5, 384)
    # the same file and init seed give the same model, twice
    m2 = RGBDViT(ViTParams(arch="vit_tiny_patch16_224", weights=str(path)), n_classes=5)
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        assert torch.equal(m.eval()(x, x), m2.eval()(x, x))
    # include_head loads a classifier of the right shape
    m3 = RGBDViT(ViTParams(arch="vit_tiny_patch16_224", fusion="rgb"), n_classes=1000)
    load_timm_weights(m3, path, include_head=True)
    assert torch.equal(m3.head.weight, sd["head.weight"])


def test_key_mismatch_error_lists_missing_unexpected_misshaped(tmp_path):
    from safetensors.torch import save_file

    sd = fake_weights(timm_keys(192, 12))
    del sd["blocks.3.attn.proj.bias"]
    sd["blocks.0.ls1.gamma"] = torch.ones(192)
    sd["blocks.5.attn.qkv.weight"] = torch.zeros(10, 192)
    path = tmp_path / "bad.safetensors"
    save_file(sd, str(path))
    with pytest.raises(WeightsMismatch) as ei:
        RGBDViT(ViTParams(arch="vit_tiny_patch16_224", weights=str(path)), n_classes=3)
    msg = str(ei.value)
    assert str(path) in msg
    assert "missing 1: ['blocks.3.attn.proj.bias']" in msg
    assert "unexpected 1: ['blocks.0.ls1.gamma']" in msg
    assert "blocks.5.attn.qkv.weight: file (10, 192), model (576, 192)" in msg
    # tiny weights into ViT-B: every parameter is mis-shaped, named
    good = tmp_path / "tiny.safetensors"
    save_file(fake_weights(timm_keys(192, 2)), str(good))
    with pytest.raises(WeightsMismatch, match="mis-shaped"):
        RGBDViT(ViTParams(arch="vit_tiny_patch16_224", embed_dim=64, depth=2, num_heads=2, weights=str(good)), 3)
    with pytest.raises(DatasetError, match="not found"):
        RGBDViT(ViTParams(arch="vit_tiny_patch16_224", weights=str(tmp_path / "none.pth")), 3)


class Evil:
    """Any pickled object that is not a tensor / container must not be unpickled."""


def test_pickled_objects_are_refused(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"state_dict": {"w": torch.ones(1)}, "obj": Evil()}, str(path))
    from thor2exp.models.vit import read_state_dict

    with pytest.raises(DatasetError, match="weights_only"):
        read_state_dict(path)


def test_adaptations_pos_embed_and_early_fusion(tmp_path):
    from safetensors.torch import save_file

    D = 64
    sd = fake_weights(timm_keys(D, 2))
    path = tmp_path / "small.safetensors"
    save_file(sd, str(path))
    p = ViTParams(arch="vit_tiny_patch16_224", embed_dim=D, depth=2, num_heads=4, img_size=32, fusion="early",
                  weights=str(path))
    m = RGBDViT(p, n_classes=4)
    assert set(m.load_report.adapted) == {"pos_embed", "patch_embed.proj.weight"}
    assert m.pos_embed.shape == (1, 5, D) and torch.equal(m.pos_embed[:, 0], sd["pos_embed"][:, 0])
    # RGB == normals: the 6-channel embedding answers like the pretrained 3-channel one
    x = torch.randn(2, 3, 32, 32)
    ref = torch.nn.functional.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=16)
    got = m.patch_embed.proj(torch.cat([x, x], 1))
    assert torch.allclose(got, ref, atol=1e-4)


def test_fusion_shapes_and_shared_encoder():
    kw = dict(arch="vit_tiny_patch16_224", embed_dim=32, depth=2, num_heads=2, img_size=32)
    rgb, nrm = torch.randn(3, 3, 32, 32), torch.randn(3, 3, 32, 32)
    late = RGBDViT(ViTParams(**kw), n_classes=7).eval()
    with torch.no_grad():
        f = late.features(rgb, nrm)
        assert f.shape == (3, 64) and late(rgb, nrm).shape == (3, 7)
        assert torch.allclose(f[:, :32], late.encode(rgb), atol=1e-5)  # one shared encoder for both images
        assert torch.allclose(f[:, 32:], late.encode(nrm), atol=1e-5)
    early = RGBDViT(ViTParams(fusion="early", **kw), n_classes=7).eval()
    assert early.patch_embed.proj.weight.shape == (32, 6, 16, 16) and early.head.weight.shape == (7, 32)
    with torch.no_grad():
        assert early.features(rgb, nrm).shape == (3, 32) and early(rgb, nrm).shape == (3, 7)
    only = RGBDViT(ViTParams(fusion="rgb", **kw), n_classes=7)
    assert only(rgb).shape == (3, 7)
    with pytest.raises(ConfigError, match="normal crops"):
        late(rgb)
    with pytest.raises(ConfigError, match="expected"):
        late(torch.randn(1, 3, 64, 64), torch.randn(1, 3, 64, 64))
    # seeded initialisation
    a, b = RGBDViT(ViTParams(**kw), 7), RGBDViT(ViTParams(**kw), 7)
    c = RGBDViT(ViTParams(init_seed=1, **kw), 7)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not torch.equal(a.pos_embed, c.pos_embed)
    with pytest.raises(ConfigError, match="fusion"):
        ViTParams(fusion="middle")
