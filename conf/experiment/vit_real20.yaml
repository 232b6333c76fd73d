# @package _global_
# THOR2 Tables I-II row "ViT (S + 20 % YCB)": synthetic crops + a seeded 20 % of your real YCB images per object.
# Needs your YCB real-image manifest: real.root=/path/to/ycb_real (the folder holding manifest.yaml).
name: vit_real20
real:
  _target_: thor2exp.data.ycb.YCBRealReader
  root: ???
  manifest: manifest.yaml
  classes: null            # null = the synthetic library's classes
  aliases: null
  ignored: []
  fraction: 0.2
  seed: 0
  objects: null
  strict: false
