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
  - _self_

task_name: train
seed: 0
# inlier threshold on sigmoid(logit), the reference's 0.95
threshold: 0.95
# pick the saved refiner's threshold by the best mean F1 on the validation pairs
tune_threshold: false
# when a GPU is present (and trainer.accelerator is not cpu): batch size x batch and
# max_steps / val_check_interval x steps, e.g. {batch: 4, steps: 2}; null: the same run anywhere
gpu_profile: null
# warm start from a weight (name or path): tensors of the same name and shape are copied
init_from: null
# resume from a Lightning checkpoint (e.g. outputs/.../checkpoints/last.ckpt)
ckpt_path: null
# Laplacian Motion Fitting scored on the validation pairs as a reference line (null: off)
lmf:
  k_e: 128
  eta: 10.0
  threshold: 0.025

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
