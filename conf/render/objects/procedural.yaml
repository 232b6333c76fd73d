# The embedded procedural object set (16 objects, kitchen / food / tools) -> thor2exp.render.ObjectSetParams
source: procedural
seed: 0
manifest: null
include: []      # optional subset of names, in class order
