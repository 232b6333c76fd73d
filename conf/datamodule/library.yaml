# thor2exp.data.datamodules.SyntheticLibraryDataModule (M1 / M2 training library, docs/cache.md).
# Keys = constructor arguments. Compose next to dataset=synthetic, descriptor, colornet and a cache_dir.
_target_: thor2exp.data.datamodules.SyntheticLibraryDataModule
_recursive_: false       # pass the dataset / descriptor / colornet configs as values, not objects
root: ${dataset.root}
cache_dir: ${cache_dir}
view_set: front            # front | side | top | all (spec §5.1)
layers: 7                  # L of X_L, 1-based (THOR trains L = 1..7)
features: tops             # tops (M1) | tops2 (M2, needs colornet)
descriptor: ${descriptor}  # the descriptor parameters (conf/descriptor/); enter the cache key
colornet: ${colornet}
split:
  mode: random             # random (the reference 80/20 stratified split) | view_grouped
  val_fraction: 0.2
  seed: 2022               # split seed, separate from the training seed (THOR: 2019..2023, same number)
  group_azimuth_deg: 30    # view_grouped: block of neighbouring views
  group_polar_deg: 30
sample_order: reference    # reference (CPython set order of the reference trainer) | sorted
objects: null              # null = every object of the library, in class order
batch_size: 32
num_workers: 0
shuffle_seed: 0            # the training seed drives the epoch shuffles
prepare_workers: 1
progress: false
strict: false
