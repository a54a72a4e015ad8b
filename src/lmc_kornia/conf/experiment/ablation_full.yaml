# @package _global_
# Table 5: the full model (CR- and LC-Layers)
task_name: ablation_full
model:
  use_cr: true
  use_lc: true
