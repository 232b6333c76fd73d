# thor2-colornet: build (or load from the cache) the Mapper colour network, print its summary and draw it.
#   thor2-colornet                          # the THOR2 defaults (32^3 grid), cached under <cache_dir>/<key>/
#   thor2-colornet colornet=grid16          # ablation of spec A1 (also grid8, grid64, arctan)
#   thor2-colornet colornet.eps=5.0 plot=false workers=2
# Writes run_info.json, summary.json and colornet.png into the run folder.
defaults:
  - _self_
  - paths: default
  - colornet: default
  - hydra: default

cache_dir: ${paths.cache_dir}/colornet   # artifacts: <cache_dir>/<key>/{network.npz,meta.json}
plot: true              # draw colornet.png (THOR2 Fig. 2 style)
workers: 1              # k-d tree threads (>= 1, or -1 = all cores); not part of the key
progress: true          # progress bars for the clustering and the 256^3 membership

hydra:
  job:
    name: thor2-colornet   # the run's log file: <run folder>/thor2-colornet.log
