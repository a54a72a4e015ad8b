# The quick profile: a few minutes on a 2-core CPU; accelerator auto uses a GPU when present
_target_: lightning.Trainer
accelerator: auto
devices: 1
max_steps: 400
val_check_interval: 100
check_val_every_n_epoch: null
log_every_n_steps: 10
num_sanity_val_steps: 0
enable_progress_bar: true
default_root_dir: ${hydra:runtime.output_dir}
