# Evaluation: every pruner on the same pairs (see lmc_kornia.evaluate)
defaults:
  - data: synthetic
  - _self_

pruners: [none, lmf, lmcnet]
# a named weight or a path (a training run's lmc_refiner.pt); needed by the lmcnet pruner
checkpoint: null
lmf:
  k_e: 128
  eta: 10.0
  threshold: 0.025
ransac:
  threshold: 1.0e-3
  confidence: 0.99
output_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
