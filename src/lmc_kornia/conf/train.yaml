# Training LMCNet. The bare command runs the quick CPU profile on synthetic data
# (minutes on a laptop); the paper's settings are in experiment/ and trainer/paper.yaml.
defaults:
  - model: lmcnet
  - data: synthetic
  - loss: default
  - optim: adam
  - trainer: default
  - callbacks: default
  - logger: default
  - hydra: default
  - _self_

task_name: train
seed: 0
# inlier threshold on sigmoid(logit), the reference's 0.95
threshold: 0.95
# pick the saved refiner's threshold by the best mean F1 on the validation pairs (false: keep
# `threshold`, with a warning when the validation's best F1 is far above its F1)
tune_threshold: true
# warm start from a weight (name or path): tensors of the same name and shape are copied
init_from: null
# resume from a Lightning checkpoint (e.g. outputs/.../checkpoints/last.ckpt); auto: the run
# directory's own last.ckpt when there is one, nothing at all when the run finished (sweeps)
ckpt_path: null
# Laplacian Motion Fitting scored on the validation pairs as a reference line (null: off)
lmf:
  k_e: 128
  eta: 10.0
  threshold: 0.025

hydra:
  help:
    app_name: python -m lmc_kornia.train
    template: |-
      python -m lmc_kornia.train: train LMCNet (Lightning + Hydra). The run directory gets
      checkpoints/last.ckpt (resume: ckpt_path=...), lmc_refiner.pt (LMCRefiner.from_pretrained) and summary.json.

      Config groups (group=option; +experiment=<option>, +sweep=<option>):
      $APP_CONFIG_GROUPS

      Examples:
        python -m lmc_kornia.train                                  # the quick CPU profile, synthetic pairs
        python -m lmc_kornia.train +experiment=ablation_ke16
        python -m lmc_kornia.train +experiment=pose_v2 trainer=gpu data.batch_size=32

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG
