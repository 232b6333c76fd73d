# Ablation of spec A3: the paper's literal hue lens xi + arctan(b*/a*). Otherwise as default.yaml.
defaults:
  - default
  - _self_

hue_mode: arctan
