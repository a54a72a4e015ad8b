# @package _global_
# pose-v3 trained on with images changed to look like internet photos (#25, item 2): each image of
# the training scenes, with probability 0.8, zoomed 0.6-2x (a random crop enlarged, or the whole
# image shrunk; K adjusted), its tones changed (gamma, contrast, brightness) and JPEG-compressed at
# quality 25-95 before SIFT detection (lmc_kornia.data.datasets.looks). Caches as pose_v3 plus
# (data/README.md, "Internet-photo looks"), under $LMC_PREPARED:
#   v3_train_aug.h5  the training scenes of v3_train.h5 and v3_internet.h5, images changed, >= 3 % inliers
#   python -m lmc_kornia.train +experiment=pose_v3_aug
# pose_v3_li's recipe with this cache in place of the lower-inlier one. Run once (2026-12-24, 2000
# steps): 0.8 points below pose-v3 on validation, not shipped (docs/training.md).
defaults:
  - pose_v3_li
task_name: pose_v3_aug
data:
  train:
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_aug.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_aug.h5
