# AdamW (decoupled weight decay) with the same schedule: optim=adamw optim.optimizer.weight_decay=1e-4
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 1.0e-3
  weight_decay: 1.0e-4
decay_start: 200000
decay_every: 20000
decay_factor: 0.5
min_lr: 1.0e-5
# train only the parameters under these name prefixes (e.g. [prune_heads]); the rest frozen, in eval mode
trainable: null
