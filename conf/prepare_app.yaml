# thor2-prepare: pre-compute (cache) the TOPS / TOPS2 descriptors of a dataset (docs/cache.md).
#   thor2-prepare dataset=synthetic dataset.root=data/views workers=2
#   thor2-prepare dataset=uwis dataset.root=/data/uwis shard=0/8        # one task of an array job
#   thor2-prepare dataset=uwis dataset.root=/data/uwis assemble_only=true
#   thor2-prepare dataset=synthetic dataset.root=data/views ~colornet    # TOPS only (no colour network)
defaults:
  - paths: default
  - dataset: synthetic
  - descriptor: default
  - colornet: default
  - hydra: default
  - _self_

cache_dir: ${paths.cache_dir}           # descriptor cache; the colour network is cached in <cache_dir>/colornet
workers: 1                 # worker processes (>= 1, or -1 = all cores; never part of the cache key)
shard: null                # "i/n": compute only the units u with u % n == i
strict: false              # true: corrupt inputs raise instead of being counted (overrides dataset.strict)
verify: checksum           # existing units: checksum (files changed since the last pass) | full | size | exists
assemble_only: false       # true: compute nothing, mark the entry complete once every shard has finished
progress: true
frames_per_unit: 64        # frame datasets: frames per work unit (longer videos are split); null = one per video

hydra:
  job:
    name: thor2-prepare    # the run's log file: <run folder>/thor2-prepare.log
