# @package _global_
# THOR2 Tables I-II row "ViT (S)": the RGB-D ViT trained on the synthetic crops only.
name: vit_synthetic
real: null
