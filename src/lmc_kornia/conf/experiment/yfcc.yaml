# @package _global_
# The paper's YFCC100M setting: OANet dumps, batch 32, 500k steps, geometric loss after 20k
# python -m lmc_kornia.train +experiment=yfcc data.root=/path/to/oanet/dumps
defaults:
  - override /data: yfcc
  - override /trainer: paper
task_name: yfcc
