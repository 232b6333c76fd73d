# @package model
# ViT-Tiny/16 (timm vit_tiny_patch16_224: D 192, 12 blocks, 3 heads): the demo's and the tests' ViT.
arch: vit_tiny_patch16_224
img_size: 224
patch_size: 16
embed_dim: null
depth: null
num_heads: null
mlp_ratio: 4.0
fusion: late
drop_path_rate: 0.0
weights: null
init_seed: 0
