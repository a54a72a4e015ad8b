# @package _global_
# Table 5 baseline: CR- and LC-Layers replaced by ContextNorm blocks of similar cost
task_name: ablation_baseline
model:
  use_cr: false
  use_lc: false
