# @package _global_
# Spec §5.3 / §9.1 item 10: the best-validation-accuracy weights instead of THOR's last epoch. The library must be
# trained with thor2-train train.weights=best; the evaluation refuses a library with other weights.
ablation: best_checkpoint
expect_weights: best
