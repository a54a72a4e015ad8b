# @package _global_
# Pruning heads for pose-v3 (issue #30's adaptive width, LightGlue's point pruning): pose-v3 frozen
# (its layers in eval mode, so with pruning off the weight gives pose-v3's logits exactly), a
# PruneHead after each of blocks 1-3 trained with the balanced BCE on pose-v3's data. Which head
# prunes at inference, and at what probability, is chosen afterwards on the validation scenes
# (benchmarks/eval_regimes.py, docs/speed.md). The caches are pose-v3's (data/README.md):
#   python -m lmc_kornia.train +experiment=pose_v3_prune
defaults:
  - pose_v3
task_name: pose_v3_prune
model:
  prune_heads: [1, 2, 3]
  prune_after: 0
init_from: pose-v3
loss:
  geom_loss_weight: 0.0   # the frozen network's loss has no gradient: only the heads' BCE trains
optim:
  trainable: [prune_heads]
  optimizer:
    lr: 1.0e-3
  decay_start: 1000
  decay_every: 500
  decay_factor: 0.5
trainer:
  max_steps: 2000
  val_check_interval: 500
callbacks:
  model_checkpoint:
    monitor: val/loss_prune
    mode: min
threshold: 0.7            # pose-v3's
tune_threshold: false     # pose-v3's logits do not change
