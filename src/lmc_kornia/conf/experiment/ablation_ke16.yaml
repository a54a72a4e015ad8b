# @package _global_
# Table 5 of the paper: LMCNet with k_e = 16 eigenpairs
task_name: ablation_ke16
model:
  k_e: 16
