# @package _global_
# The paper's SUN3D setting: OANet dumps, batch 32, 500k steps, geometric loss after 20k
# python -m lmc_kornia.train +experiment=sun3d data.root=/path/to/oanet/dumps
defaults:
  - override /data: sun3d
  - override /trainer: paper
task_name: sun3d
