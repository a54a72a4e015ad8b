# @package _global_
# The weight pose-v3: LMCNet with side information (each match's Lowe ratio and mutual flag,
# lmc_kornia.model.side) on the real posed scenes of train_scenes, internet photos included;
# see MODEL_CARD.md. The caches (data/README.md gives the three prepare commands), under $LMC_PREPARED:
#   v3_train.h5     every scene but the validation and internet-photo ones
#   v3_internet.h5  the two training internet-photo scenes, lower-inlier pairs kept (>= 3 %)
#   v3_val.h5       the held-back validation scenes, one of them internet photos
#   python -m lmc_kornia.train +experiment=pose_v3
defaults:
  - override /data: scenes
task_name: pose_v3
model:
  side_info: [ratio, mutual]
data:
  # the internet-photo cache three times: about a fifth of the samples come from it
  train:
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
  val: ${oc.env:LMC_PREPARED,outputs/prepared}/v3_val.h5
  test: ${oc.env:LMC_PREPARED,outputs/prepared}/v3_val.h5
loss:
  geom_loss_weight: 0.5
  geom_loss_start: 0
# from pose-v2 (its geometry embedding widened by the side channels, which start at zero: step 0
# is pose-v2); a lower start than v2's 1e-3, halved every 500 steps from step 1500, to step
# 3500. (The run began with 6000 steps, halving every 1000 from 2000; at step 1141 it was cut to
# 4000 steps halving every 500 from 1500, at step 2308 to 3500, to fit the session, the steps
# before each cut unchanged: the recipe committed is the one that ran.)
optim:
  optimizer:
    lr: 3.0e-4
  decay_start: 1500
  decay_every: 500
  decay_factor: 0.5
trainer:
  max_steps: 3500
  val_check_interval: 500
callbacks:
  model_checkpoint:
    monitor: val/auc@10   # selected on validation pose accuracy (weighted 8-point), all input regimes
  last_checkpoint:
    every_n_train_steps: 250
tune_threshold: true
init_from: pose-v2
