# @package _global_
# The weight pose-v3-fast: pose-v3 with 2 LMCBlocks instead of 4 (the network's time about
# halves, in eager torch and in onnxruntime), distilled from pose-v3 on pose-v3's data; see
# MODEL_CARD.md. The caches are pose-v3's (conf/experiment/pose_v3.yaml, data/README.md):
#   python -m lmc_kornia.train +experiment=pose_v3_fast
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
