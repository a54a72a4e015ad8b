# @package _global_
# The paper's DETRAC setting: dynamic scenes, labels {+1, -1, 0}, image-size normalisation,
# no geometric loss (no single epipolar geometry): python -m lmc_kornia.train +experiment=detrac
#   data.train=/data/detrac_train.h5 data.test=/data/detrac_test.h5
defaults:
  - override /data: detrac
  - override /trainer: paper
task_name: detrac
loss:
  geom_loss_weight: 0.0
