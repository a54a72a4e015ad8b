# @package _global_
# Table 5 of the paper: LMCNet with k_e = 64 eigenpairs
task_name: ablation_ke64
model:
  k_e: 64
