# @package _global_
# LMCNet-F on pose-v3 (#25, item 5): pose-v3's inputs (coordinates, ratio, mutual flag) plus the
# matches' OpenCV SIFT features (134 image features, 2 geometry features: lmc_kornia.model.features),
# on pose-v3's caches (they store the features), from pose-v3 (all but the image feature
# embedding, which starts from random values as in pose_sift_v2). pose_v3_li's schedule.
#   python -m lmc_kornia.train +experiment=pose_sift_v3
# Run once (2026-12-25, one leg, 23.5 min): shipped as pose-sift-v3, step 2000 at threshold 0.6,
# chosen on validation pose AUC@10 (docs/training.md, MODEL_CARD.md).
defaults:
  - pose_v3
task_name: pose_sift_v3
model:
  image_feats_dim: 134
  geom_feats_dim: 2
data:
  features: true
optim:
  optimizer:
    lr: 1.0e-4
  decay_start: 1000
  decay_every: 500
  decay_factor: 0.5
trainer:
  max_steps: 2000
init_from: pose-v3
