"""The RGB-D Vision Transformer baseline (Tziafas & Kasaei 2023) in plain torch.

Parameter names and shapes are those of timm's ``vit_*_patch16_224`` state dicts (``cls_token``, ``pos_embed``,
``patch_embed.proj.weight/bias``, ``blocks.N.norm1``, ``blocks.N.attn.qkv``, ``blocks.N.attn.proj``,
``blocks.N.norm2``, ``blocks.N.mlp.fc1``, ``blocks.N.mlp.fc2``, ``norm``, ``head``), so real pretrained weights
load from a local file (:func:`load_timm_weights`: safetensors, or a state-dict ``.pth`` read with
``torch.load(weights_only=True)``). Nothing downloads; the default is a seeded random initialisation (timm's
scheme: truncated normal σ = 0.02 for linear layers and the position embedding, 1e-6 for the class token).

Fusion of the RGB crop and the surface-normal crop (``fusion``):

* ``late`` (default, the paper's): one shared encoder runs on both images; the two final class tokens are
  concatenated, (B, 2·D), before the linear head ``head`` (n_classes, 2·D);
* ``early``: a 6-channel patch embedding (RGB ⊕ normals), one class token, head (n_classes, D);
* ``rgb``: RGB only (an ablation), head (n_classes, D).

Architecture (as timm's VisionTransformer with its defaults): pre-norm blocks, LayerNorm ε = 1e-6, qkv with
bias, exact (erf) GELU, MLP ratio 4, learned position embedding for the class token + the patch grid, final
LayerNorm, class-token pooling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from ..config import build_params
from ..errors import ConfigError, DatasetError

__all__ = ["VIT_PRESETS", "FUSIONS", "ViTParams", "RGBDViT", "WeightsMismatch", "LoadReport", "timm_layout",
           "read_state_dict", "load_timm_weights"]

#: timm architectures: name -> (embed_dim, depth, num_heads) with patch 16, 224 x 224 input.
VIT_PRESETS: dict[str, tuple[int, int, int]] = {
    "vit_tiny_patch16_224": (192, 12, 3),
    "vit_small_patch16_224": (384, 12, 6),
    "vit_base_patch16_224": (768, 12, 12),
}
FUSIONS = ("late", "early", "rgb")


@dataclass(frozen=True)
class ViTParams:
    """arch: a :data:`VIT_PRESETS` name; embed_dim / depth / num_heads override it when set (small test
    models); img_size, patch_size: input side and patch side (the position embedding has
    1 + (img_size / patch_size)² entries); mlp_ratio: MLP hidden = ratio · D; fusion: ``late`` | ``early`` |
    ``rgb``; drop_path_rate: stochastic depth, linearly increasing over the blocks (0 = off, timm's default);
    weights: a local file of pretrained timm weights (safetensors or .pth), or None (random init); init_seed:
    the seed of the random initialisation."""

    arch: str = "vit_base_patch16_224"
    img_size: int = 224
    patch_size: int = 16
    embed_dim: int | None = None
    depth: int | None = None
    num_heads: int | None = None
    mlp_ratio: float = 4.0
    fusion: str = "late"
    drop_path_rate: float = 0.0
    weights: str | None = None
    init_seed: int = 0

    def __post_init__(self) -> None:
        if self.arch not in VIT_PRESETS:
            raise ConfigError(f"model.arch={self.arch!r}: choose one of {list(VIT_PRESETS)}")
        if self.fusion not in FUSIONS:
            raise ConfigError(f"model.fusion={self.fusion!r}: choose one of {list(FUSIONS)}")
        for k in ("img_size", "patch_size"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"model.{k}={v!r}: a positive integer")
        if self.img_size % self.patch_size:
            raise ConfigError(f"model.img_size={self.img_size} must be a multiple of patch_size={self.patch_size}")
        d, _, h = self.dims
        if d % h:
            raise ConfigError(f"model.embed_dim={d} must be divisible by num_heads={h}")
        if not 0.0 <= self.drop_path_rate < 1.0:
            raise ConfigError(f"model.drop_path_rate={self.drop_path_rate!r}: in [0, 1)")

    @property
    def dims(self) -> tuple[int, int, int]:
        """(embed_dim, depth, num_heads) after overrides."""
        d, n, h = VIT_PRESETS[self.arch]
        return (self.embed_dim or d, self.depth or n, self.num_heads or h)

    @property
    def grid(self) -> int:
        return self.img_size // self.patch_size

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | "ViTParams" | None) -> "ViTParams":
        return build_params(cls, cfg, "model")

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("arch", "img_size", "patch_size", "embed_dim", "depth", "num_heads",
                                              "mlp_ratio", "fusion", "drop_path_rate", "weights", "init_seed")}


# ----------------------------------------------------------------------------------------------------------
# Modules with timm's names
# ----------------------------------------------------------------------------------------------------------


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, in_chans: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, N, D)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, D = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, D // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(B, N, D))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class DropPath(nn.Module):
    """Stochastic depth per sample (identity at evaluation or rate 0)."""

    def __init__(self, rate: float):
        super().__init__()
        self.rate = float(rate)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, drop_path: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.attn(self.norm1(x)))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class RGBDViT(nn.Module):
    """The ViT of :class:`ViTParams` for ``n_classes`` classes. ``forward(rgb, normals)`` with (B, 3, S, S)
    ImageNet-normalised crops (``normals`` ignored for ``fusion="rgb"``) -> logits (B, n_classes).

    ``params.weights`` set: the encoder's weights are loaded from that file (:func:`load_timm_weights`; the
    pretrained classifier ``head`` is not loaded); :attr:`load_report` tells what was loaded / adapted."""

    def __init__(self, params: ViTParams, n_classes: int):
        super().__init__()
        if isinstance(n_classes, bool) or not isinstance(n_classes, int) or n_classes < 1:
            raise ConfigError(f"n_classes={n_classes!r}: a positive integer")
        self.params, self.n_classes = params, int(n_classes)
        D, depth, heads = params.dims
        self.embed_dim = D
        in_chans = 6 if params.fusion == "early" else 3
        self.cls_token = nn.Parameter(torch.zeros(1, 1, D))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + params.grid ** 2, D))
        self.patch_embed = PatchEmbed(params.patch_size, in_chans, D)
        rates = [params.drop_path_rate * i / max(depth - 1, 1) for i in range(depth)]
        self.blocks = nn.ModuleList(Block(D, heads, params.mlp_ratio, r) for r in rates)
        self.norm = nn.LayerNorm(D, eps=1e-6)
        self.head = nn.Linear(2 * D if params.fusion == "late" else D, self.n_classes)
        self.reset_parameters(params.init_seed)
        self.load_report: LoadReport | None = None
        if params.weights:
            self.load_report = load_timm_weights(self, params.weights)

    @torch.no_grad()
    def reset_parameters(self, seed: int = 0) -> None:
        """timm's ViT initialisation, drawn from a generator seeded with ``seed`` (independent of the global RNG)."""
        g = torch.Generator().manual_seed(int(seed))
        nn.init.trunc_normal_(self.pos_embed, std=0.02, generator=g)
        nn.init.normal_(self.cls_token, std=1e-6, generator=g)
        for name, m in self.named_modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02, generator=g)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Conv2d):  # lecun normal on the patch embedding (timm's jax-style default)
                fan_in = m.in_channels * m.kernel_size[0] * m.kernel_size[1]
                nn.init.trunc_normal_(m.weight, std=math.sqrt(1.0 / fan_in) / 0.87962566103423978, generator=g)
                nn.init.zeros_(m.bias)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, S, S) -> the final class token (B, D)."""
        if x.ndim != 4 or x.shape[-1] != self.params.img_size or x.shape[-2] != self.params.img_size:
            raise ConfigError(f"ViT input: expected (B, {self.patch_embed.proj.in_channels}, {self.params.img_size}, "
                              f"{self.params.img_size}), got {tuple(x.shape)}")
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(t.shape[0], -1, -1), t], dim=1) + self.pos_embed
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)[:, 0]

    def features(self, rgb: torch.Tensor, normals: torch.Tensor | None = None) -> torch.Tensor:
        """The head's input: (B, 2D) late fusion, (B, D) early / rgb."""
        f = self.params.fusion
        if f == "rgb":
            return self.encode(rgb)
        if normals is None:
            raise ConfigError(f"fusion={f!r} needs the normal crops as well as the RGB crops")
        if f == "early":
            return self.encode(torch.cat([rgb, normals], dim=1))
        z = self.encode(torch.cat([rgb, normals], dim=0))  # one shared encoder, one pass
        B = rgb.shape[0]
        return torch.cat([z[:B], z[B:]], dim=1)

    def forward(self, rgb: torch.Tensor, normals: torch.Tensor | None = None) -> torch.Tensor:
        return self.head(self.features(rgb, normals))


# ----------------------------------------------------------------------------------------------------------
# Pretrained weights from a local file
# ----------------------------------------------------------------------------------------------------------


class WeightsMismatch(DatasetError):
    """A weights file does not fit the model: it names the file and lists missing / unexpected / mis-shaped keys."""


@dataclass(frozen=True)
class LoadReport:
    """loaded: keys copied; ignored: keys of the file deliberately not loaded (the pretrained classifier);
    adapted: keys converted (``pos_embed`` resized to another grid, a 3-channel patch embedding spread over 6
    channels for early fusion), with how."""

    path: str
    loaded: tuple[str, ...]
    ignored: tuple[str, ...]
    adapted: Mapping[str, str]


def timm_layout(embed_dim: int, depth: int, n_tokens: int = 197, patch_size: int = 16, in_chans: int = 3,
                mlp_ratio: float = 4.0, head_in: int | None = None, n_classes: int = 1000) -> dict[str, tuple]:
    """Key -> shape of a timm ``vit_*_patch16_224`` state dict (what the loader expects in a file)."""
    D, H = embed_dim, int(embed_dim * mlp_ratio)
    out: dict[str, tuple] = {"cls_token": (1, 1, D), "pos_embed": (1, n_tokens, D),
                             "patch_embed.proj.weight": (D, in_chans, patch_size, patch_size),
                             "patch_embed.proj.bias": (D,)}
    for i in range(depth):
        p = f"blocks.{i}."
        out.update({p + "norm1.weight": (D,), p + "norm1.bias": (D,), p + "attn.qkv.weight": (3 * D, D),
                    p + "attn.qkv.bias": (3 * D,), p + "attn.proj.weight": (D, D), p + "attn.proj.bias": (D,),
                    p + "norm2.weight": (D,), p + "norm2.bias": (D,), p + "mlp.fc1.weight": (H, D),
                    p + "mlp.fc1.bias": (H,), p + "mlp.fc2.weight": (D, H), p + "mlp.fc2.bias": (D,)})
    out.update({"norm.weight": (D,), "norm.bias": (D,), "head.weight": (n_classes, head_in or D),
                "head.bias": (n_classes,)})
    return out


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a local weights file: ``.safetensors`` (safetensors), else a state dict read with
    ``torch.load(weights_only=True)`` (a ``{"state_dict": ...}`` / ``{"model": ...}`` wrapper and a ``module.``
    prefix are removed). No pickle is executed; nothing is downloaded."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(p, "weights file not found; download the timm weights yourself (e.g. the safetensors "
                              "file of vit_base_patch16_224) and point model.weights at it")
    try:
        if p.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(p), device="cpu")
        else:
            sd = torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as e:  # a corrupt or foreign file: name it
        raise DatasetError(p, f"cannot read weights ({type(e).__name__}: {e}); expected safetensors or a state-dict "
                              f".pth that torch.load(weights_only=True) accepts") from None
    for wrapper in ("state_dict", "model"):
        if isinstance(sd, Mapping) and wrapper in sd and isinstance(sd[wrapper], Mapping):
            sd = sd[wrapper]
    if not isinstance(sd, Mapping) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise DatasetError(p, "not a state dict (a mapping of parameter names to tensors)")
    return {(k[7:] if k.startswith("module.") else k): v for k, v in sd.items()}


def _resize_pos_embed(pe: torch.Tensor, n_tokens: int) -> torch.Tensor:
    g0, g1 = math.isqrt(pe.shape[1] - 1), math.isqrt(n_tokens - 1)
    grid = pe[:, 1:].reshape(1, g0, g0, -1).permute(0, 3, 1, 2).float()
    grid = F.interpolate(grid, size=(g1, g1), mode="bicubic", align_corners=False)
    return torch.cat([pe[:, :1].float(), grid.permute(0, 2, 3, 1).reshape(1, g1 * g1, -1)], dim=1).to(pe.dtype)


@torch.no_grad()
def load_timm_weights(model: RGBDViT, path: str | Path, include_head: bool = False) -> LoadReport:
    """Copy a timm-layout state dict from ``path`` into ``model``.

    Every encoder parameter must be in the file with its shape, and the file may hold nothing else; the exceptions:
    ``head.*`` (the pretrained classifier, ignored unless ``include_head``), a ``pos_embed`` of another square
    grid (bicubic resize), and, for early fusion, a 3-channel ``patch_embed.proj.weight`` (copied to both
    channel groups and halved, so a constant image pair gives the pretrained response). Anything else raises
    :class:`WeightsMismatch` listing the missing, unexpected and mis-shaped keys.
    """
    sd = read_state_dict(path)
    own = model.state_dict()
    want = {k for k in own if include_head or not k.startswith("head.")}
    ignored = sorted(k for k in sd if k.startswith("head.") and not include_head)
    missing = sorted(want - set(sd))
    unexpected = sorted(k for k in sd if k not in want and k not in ignored)
    adapted: dict[str, str] = {}
    new: dict[str, torch.Tensor] = {}
    bad: list[str] = []
    for k in sorted(want & set(sd)):
        v, target = sd[k], own[k]
        if tuple(v.shape) != tuple(target.shape):
            if k == "pos_embed" and v.ndim == 3 and v.shape[2] == target.shape[2] and v.shape[0] == 1 \
                    and math.isqrt(v.shape[1] - 1) ** 2 == v.shape[1] - 1:
                v = _resize_pos_embed(v, target.shape[1])
                adapted[k] = f"resized {tuple(sd[k].shape)} -> {tuple(target.shape)} (bicubic)"
            elif k == "patch_embed.proj.weight" and v.ndim == 4 and v.shape[1] == 3 and target.shape[1] == 6 \
                    and v.shape[0] == target.shape[0] and v.shape[2:] == target.shape[2:]:
                v = torch.cat([v, v], dim=1) * 0.5
                adapted[k] = "3 -> 6 input channels (copied to RGB and normals, halved)"
            else:
                bad.append(f"{k}: file {tuple(v.shape)}, model {tuple(target.shape)}")
                continue
        new[k] = v.to(target.dtype)
    if missing or unexpected or bad:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)}: {missing[:8]}{' ...' if len(missing) > 8 else ''}")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)}: {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}")
        if bad:
            parts.append(f"mis-shaped {len(bad)}: {bad[:8]}{' ...' if len(bad) > 8 else ''}")
        d, n, h = model.params.dims
        raise WeightsMismatch(path, "does not fit the model (arch " + model.params.arch +
                              f", embed_dim {d}, depth {n}, heads {h}, fusion {model.params.fusion}): " +
                              "; ".join(parts) + ". Use the timm weights of the same architecture "
                              "(vit_tiny_patch16_224 / vit_base_patch16_224 state dicts)")
    own.update(new)
    model.load_state_dict(own)
    return LoadReport(str(path), tuple(sorted(new)), tuple(ignored), adapted)
