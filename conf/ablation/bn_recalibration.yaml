# @package _global_
# Spec §5.3 variant, not THOR's recipe (off by default; docs/DEVIATIONS.md "BatchNorm recalibration"): evaluate every
# model with its BatchNorm running means / variances re-estimated after training as the population values over its
# own training rows (thor2exp.models.convergence.population_bn_statistics: layer by layer, dropout off, the
# statistics that eval-mode inference sees). thor2-train records them beside the trained weights
# (bn_recalibrated.safetensors), so this ablation reuses the trained library: no retraining, only a new evaluation.
ablation: bn_recalibration
bn_statistics: recalibrated
