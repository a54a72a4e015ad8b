# @package _global_
# pose_v3_aug without the zoom (#25, item 2): the images of the training scenes, with probability
# 0.8, only toned (gamma, contrast, brightness) and JPEG-compressed at quality 25-95 before SIFT
# detection, to tell the photometric changes' part from the zoom's. Caches as pose_v3 plus
# (data/README.md, "Internet-photo looks"), under $LMC_PREPARED:
#   v3_train_tone.h5  the training scenes of v3_train.h5 and v3_internet.h5, augment.zoom=[1,1]
#   python -m lmc_kornia.train +experiment=pose_v3_tone
# Run once (2026-12-24, 2000 steps): 0.3 points below pose-v3 on validation, not shipped
# (docs/training.md).
defaults:
  - pose_v3_aug
task_name: pose_v3_tone
data:
  train:
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_tone.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_tone.h5
