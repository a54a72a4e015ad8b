# @package _global_
# Table 5: CR-Layers only (LC-Layers replaced by ContextNorm blocks)
task_name: ablation_cr
model:
  use_cr: true
  use_lc: false
