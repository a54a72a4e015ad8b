# @package _global_
# pose-v3 with 2 LMCBlocks instead of 4, distilled from pose-v3 on pose-v3's data: the candidate
# pose-v3-fast of issue #30. Run once (2026-12-24, 41 min on 2 CPU cores): about 1.3x faster end
# to end, but 1.5 points of validation AUC@10 below pose-v3 at its F1 threshold (and 3.4 on the
# held-out sets), so it is not shipped; docs/speed.md has the numbers. The caches are pose-v3's
# (conf/experiment/pose_v3.yaml, data/README.md):
#   python -m lmc_kornia.train +experiment=pose_v3_fast callbacks.model_checkpoint.save_top_k=-1
defaults:
  - pose_v3
task_name: pose_v3_fast
model:
  num_blocks: 2
# blocks 0-1, the embedding and the predictor copied from pose-v3: step 0 is pose-v3 cut after
# its second block
init_from: pose-v3
loss:
  distill_from: pose-v3
  distill_weight: 1.0
optim:
  optimizer:
    lr: 3.0e-4
  decay_start: 1500
  decay_every: 500
  decay_factor: 0.5
trainer:
  max_steps: 3000
  val_check_interval: 500
