# Adam 1e-3; after decay_start, x decay_factor every decay_every steps, floor min_lr (the reference's)
lr: 1.0e-3
decay_start: 200000
decay_every: 20000
decay_factor: 0.5
min_lr: 1.0e-5
