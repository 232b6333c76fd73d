# @package model
# ViT-B/16 (timm vit_base_patch16_224: D 768, 12 blocks, 12 heads), the paper's ViT. thor2exp.models.vit.ViTParams.
arch: vit_base_patch16_224
img_size: 224
patch_size: 16
embed_dim: null            # null = the arch's
depth: null
num_heads: null
mlp_ratio: 4.0
fusion: late               # late (paper: shared encoder, two class tokens concatenated) | early (6-channel) | rgb
drop_path_rate: 0.1
weights: null              # a local timm weights file (safetensors / state-dict .pth); null = random init
init_seed: 0
