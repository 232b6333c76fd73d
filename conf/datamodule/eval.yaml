# thor2exp.data.datamodules.EvalDataModule (UW-IS / generated scenes / OCID objects, docs/cache.md).
# Keys = constructor arguments. Compose next to a frame dataset, descriptor, colornet and a cache_dir.
_target_: thor2exp.data.datamodules.EvalDataModule
_recursive_: false       # pass the dataset / descriptor / colornet configs as values, not objects
dataset: ${dataset}
cache_dir: ${cache_dir}
describe: ${descriptor}
colornet: ${colornet}
layers: 7                  # the test-time descriptor length (THOR: always 7 layers)
batch_size: 256
num_workers: 0
prepare_workers: 1
progress: false
strict: false
frames_per_unit: 64        # frames per cache work unit; null = one unit per video / sequence
