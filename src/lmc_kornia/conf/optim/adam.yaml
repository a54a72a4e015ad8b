# Adam 1e-3, then the reference's schedule: x decay_factor every decay_every steps from decay_start (floor min_lr)
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-3
decay_start: 200000
decay_every: 20000
decay_factor: 0.5
min_lr: 1.0e-5
# train only the parameters under these name prefixes (e.g. [prune_heads]); the rest frozen, in eval mode
trainable: null
