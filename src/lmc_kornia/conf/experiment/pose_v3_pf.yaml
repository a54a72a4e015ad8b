# @package _global_
# pose-v3 trained on what its mutual pre-filter gives it at inference (#25): with prefilter="auto"
# a raw input is scored as its mutual subset and a ratio-test input as its mutual ratio survivors,
# so this recipe draws only those regimes (and the clean one, a learned matcher's output) instead of
# pose-v3's raw and ratio ones; validation draws the same mix. Caches as pose_v3. Run once
# (2026-12-24, 40 min on 2 CPU cores): 1.1 points above pose-v3 on validation, 0.8 below it on
# the held-out sets, so not shipped (docs/training.md, "The pre-filter's own inputs").
#   python -m lmc_kornia.train +experiment=pose_v3_pf
defaults:
  - pose_v3
task_name: pose_v3_pf
data:
  mix:
    raw: 0.0
    ratio: 0.0
    mutual: 0.45
    mutual_ratio: 0.35
    clean: 0.2
optim:
  optimizer:
    lr: 1.0e-4
  decay_start: 1000
  decay_every: 500
  decay_factor: 0.5
trainer:
  max_steps: 2500
init_from: pose-v3
