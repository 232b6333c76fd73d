# @package _global_
# Spec §6.6 without RuleCodes: two differing set predictions are decided by confidence only (tie to the second set).
ablation: no_rule_codes
rules:
  mode: none
