# @package _global_
# THOR2 Tables I-II row "ViT (S + 100 % YCB)": synthetic crops + all of your real YCB images per object.
# Needs your YCB real-image manifest: real.root=/path/to/ycb_real (the folder holding manifest.yaml).
name: vit_real100
real:
  _target_: thor2exp.data.ycb.YCBRealReader
  root: ???
  manifest: manifest.yaml
  classes: null            # null = the synthetic library's classes
  aliases: null
  ignored: []
  fraction: 1.0
  seed: 0
  objects: null
  strict: false
