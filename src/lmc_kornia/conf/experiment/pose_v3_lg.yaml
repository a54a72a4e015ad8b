# @package _global_
# pose-v3 taught a learned matcher's confidence: DISK + LightGlue putatives of a subset of the
# training scenes with their scores (side channel match_scores) beside pose-v3's SIFT caches; the
# match_scores channel starts at zero (step 0 is pose-v3 on descriptor matches). Caches
# (data/README.md, "LightGlue putatives"), under $LMC_PREPARED:
#   v3_train_lg.h5         DISK + LightGlue (filter threshold 0.01) of 4 training scenes, 2 of internet photos
#   v3_val_internet_lg.h5  the internet-photo validation scene, DISK + LightGlue
#   python -m lmc_kornia.train +experiment=pose_v3_lg
defaults:
  - override /data: scenes
task_name: pose_v3_lg
model:
  side_info: [ratio, mutual, match_scores]
data:
  # internet photos three times (about a tenth of the samples), LightGlue's pairs three times (about a seventh)
  train:
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_lg.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_lg.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train_lg.h5
  val:
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_val.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_val_internet_lg.h5
  test: ${data.val}
  mix:
    lightglue_range: [0.01, 0.5]
loss:
  geom_loss_weight: 0.5
  geom_loss_start: 0
optim:
  optimizer:
    lr: 1.0e-4
  decay_start: 1000
  decay_every: 500
  decay_factor: 0.5
trainer:
  max_steps: 2000
  val_check_interval: 500
callbacks:
  model_checkpoint:
    monitor: val/auc@10
  last_checkpoint:
    every_n_train_steps: 250
tune_threshold: true
init_from: pose-v3
