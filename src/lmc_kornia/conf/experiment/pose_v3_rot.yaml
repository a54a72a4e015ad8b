# @package _global_
# pose-v3 trained on with in-plane turns (issue #25's rotation augmentation): each image of a
# training pair is rolled about its optical axis with probability 0.5 by an angle in
# [-180°, 180°] (lmc_kornia.data.pipeline.augment.InPlaneRoll; labels kept, the pose turned
# alike). pose-v3 falls below RANSAC alone when one photo of a pair is turned by 90° or 180°.
# Run once (2026-12-24, 39 min on 2 CPU cores): turned pairs fixed, upright ones 1.3 points lower
# on validation and far lower on KITTI, so it is not shipped (docs/training.md, "In-plane
# turns"). The caches are pose-v3's (data/README.md):
#   python -m lmc_kornia.train +experiment=pose_v3_rot callbacks.model_checkpoint.save_top_k=-1
defaults:
  - pose_v3
task_name: pose_v3_rot
data:
  roll:
    prob: 0.5
    max_deg: 180
init_from: pose-v3
optim:
  optimizer:
    lr: 3.0e-4
  decay_start: 1500
  decay_every: 500
  decay_factor: 0.5
trainer:
  max_steps: 2500
  val_check_interval: 500
