# @package _global_
# THOR2 as the paper (spec §8.1, A17): M1 and M2 decisions, the more confident one, a tie to M1. The defaults.
ablation: thor2
