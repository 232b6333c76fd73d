# Real YCB RGB-D images for the ViT's "S + x % YCB" rows. Keys = thor2exp.data.ycb.YCBRealReader arguments.
_target_: thor2exp.data.ycb.YCBRealReader
root: ???                  # the folder holding manifest.yaml (format thor2exp.ycb-real, docs/datasets.md)
manifest: manifest.yaml
classes: null              # null = the 17 UW-IS classes
aliases: null              # null = YCB names -> UW-IS classes
ignored: []
fraction: 1.0              # 0.2 for "S + 20 % YCB"
seed: 0                    # the subset's seed (nested subsets for one seed)
objects: null
strict: false
