# @package _global_
# Table 5 of the paper: LMCNet with k_e = 32 eigenpairs
task_name: ablation_ke32
model:
  k_e: 32
