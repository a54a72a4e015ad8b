# @package _global_
# Ours: exact (I + ηL)^{-1} by conjugate gradients instead of k_e truncated eigenpairs
task_name: ablation_solve
model:
  spectral: solve
