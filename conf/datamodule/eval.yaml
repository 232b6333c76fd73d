# thor2exp.data.datamodules.EvalDataModule (UW-IS / generated scenes / OCID objects, docs/cache.md).
# Keys = constructor arguments. Compose next to a frame dataset, descriptor, colornet and a cache_dir.
_target_: thor2exp.data.datamodules.EvalDataModule
_recursive_: false       # pass the dataset / descriptor / colornet configs as values, not objects
dataset: ${dataset}
cache_dir: ${cache_dir}
descriptor: ${descriptor}  # the descriptor parameters (conf/descriptor/); enter the cache key
colornet: ${colornet}
layers: 7                  # L of the test-time descriptors X_L, 1-based (THOR: always 7)
batch_size: 256
num_workers: 0
prepare_workers: 1
progress: false
strict: false
frames_per_unit: 64        # frames per cache work unit; null = one unit per video / sequence
