# @package _global_
# pose-v3 trained on with lower-inlier pairs (#25, item 2): the nearest-neighbour putatives of
# 6000 SIFT keypoints an image instead of 2000, whose weaker keypoints repeat less, so a pair's
# inlier share falls towards that of internet photos (5-8 %); a training sample keeps a random
# subset of its rows (data.max_rows), as 2000 putatives of 6000 keypoints. Caches as pose_v3 plus
# (data/README.md, "Lower-inlier pairs"), under $LMC_PREPARED:
#   v3_train_li.h5  the training scenes of v3_train.h5 and v3_internet.h5, 6000 keypoints, >= 2 % inliers
#   python -m lmc_kornia.train +experiment=pose_v3_li
# Run once (2026-12-24, 2000 steps): 0.1 points above pose-v3 on validation, not shipped
# (docs/training.md).
defaults:
  - pose_v3
task_name: pose_v3_li
data:
  train:
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_li.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_li.h5
optim:
  optimizer:
    lr: 1.0e-4
  decay_start: 1000
  decay_every: 500
  decay_factor: 0.5
trainer:
  max_steps: 2000
init_from: pose-v3
