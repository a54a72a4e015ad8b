# @package _global_
# pose-v3 trained on with wider-baseline pairs (#25, item 2): pairs of the training scenes whose
# relative rotation is 30-90 degrees (v3_train.h5 keeps 0-60), as internet photos of a landmark
# taken from far-apart places, at least 3 % and 15 inliers. Caches as pose_v3 plus
# (data/README.md, "Wider-baseline pairs"), under $LMC_PREPARED:
#   v3_train_wb.h5  the training scenes of v3_train.h5 and v3_internet.h5, rotation 30-90 degrees
#   python -m lmc_kornia.train +experiment=pose_v3_wb
# pose_v3_li's recipe with this cache in place of the lower-inlier one. Run once (2026-12-24,
# 2000 steps): 0.1 points above pose-v3 on validation, not shipped (docs/training.md).
defaults:
  - pose_v3_li
task_name: pose_v3_wb
data:
  train:
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_wb.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_wb.h5
