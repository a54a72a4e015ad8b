# @package _global_
# LMCNet-F: descriptor features in the reference's SIFT layout (134 + 2 channels)
task_name: lmcnet_f
model:
  image_feats_dim: 134
  geom_feats_dim: 2
data:
  features: true
