# The reference's schedule: 500k steps (use with data.batch_size=32)
defaults:
  - default
max_steps: 500000
val_check_interval: 5000
log_every_n_steps: 100
