# @package _global_
# The raw OANet releases (root=raw_data/yfcc100m or sun3d); pairs from pairs/<seq>-te-*-pairs.pkl or visibility
root: null
split: test
sequences: null
vis_threshold: 50
pairs_per_sequence: 1000
seed: 0
label_threshold_px: 5.0
source:
  _target_: lmc_kornia.data.datasets.oanet.OANetRawSource
  root: ${root}
  split: ${split}
  sequences: ${sequences}
  vis_threshold: ${vis_threshold}
  pairs_per_sequence: ${pairs_per_sequence}
  seed: ${seed}
  label_threshold_px: ${label_threshold_px}
