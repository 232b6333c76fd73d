# thor2-train: THOR's M1 (TOPS) / M2 (TOPS2) view-set libraries, l = 1..L_max per (family, view set) (docs/models.md).
#   thor2-train dataset.root=outputs/default/views                          # all 6 (family, view set), 42 models
#   thor2-train dataset.root=... family=m1 view_set=front train.epochs=10   # one group
#   thor2-train -m dataset.root=... family=m1,m2 view_set=front,side,top hydra/launcher=joblib
#   thor2-train dataset.root=... trainer=ddp                                # Lightning DDP (2 CPU processes, gloo)
#   thor2-train dataset.root=... logger=wandb model=torch                  # wandb offline; PyTorch defaults
defaults:
  - paths: default
  - dataset: synthetic
  - descriptor: default
  - colornet: default
  - model: keras
  - trainer: default
  - logger: csv
  - hydra: default
  - _self_

family: [m1, m2]           # m1 = TOPS, m2 = TOPS2 (needs colornet); a list or one value (multirun: family=m1,m2)
view_set: [front, side, top]   # spec §5.1 sets; a list or one value
layers: null               # null = 1..L_max (the library's largest layer count, as the reference); or a list
library_dir: ${paths.output_root}/library/seed${seed}   # <family>/<view_set>/L<l>/ per model
cache_dir: ${paths.cache_dir}         # the descriptor cache (thor2-prepare's)
seed: 0                    # training seed: initial weights, dropout, epoch shuffles (lightning.seed_everything)
split:                     # thor2exp.data.library.SplitParams; the split seed is apart from the training seed
  mode: random             # random = the reference 80/20 stratified split | view_grouped
  val_fraction: 0.2
  seed: 2022               # THOR's shell default
train:                     # thor2exp.models.TrainParams (spec §5.3)
  lr: 0.01                 # epochs e <= decay_after_epoch (0-based)
  lr_decayed: 0.001        # epochs e > decay_after_epoch
  decay_after_epoch: 50
  epochs: 100
  adam_betas: [0.9, 0.999]
  adam_eps: 1.0e-07        # Keras' epsilon (model=torch sets PyTorch's 1e-8)
  weights: last            # last (THOR: final epoch) | best (best validation accuracy per model)
  optimizer_impl: fused    # fused | foreach | for_loop (same maths; fused is fastest on CPU)
batch_size: 32
num_workers: 0             # DataLoader workers (batches are single gathers from the memory maps)
group: true                # train the l = 1..L_max models of a (family, view set) side by side in one pass
prepare: true              # compute missing descriptors first (false: only load; a missing cache is an error)
prepare_workers: 1
progress: true
checkpoint_every_n_epochs: 1   # last.ckpt for resuming an interrupted run
jobs: 1                    # (family, view set) groups trained at once, one spawned process each (same weights)

hydra:
  job:
    name: thor2-train      # the run's log file: <run folder>/thor2-train.log
