# Lightning DDP on all visible GPUs; multi-node: trainer.num_nodes=N and launch with torchrun/SLURM
defaults:
  - default
accelerator: gpu
devices: -1
num_nodes: 1
strategy: ddp
sync_batchnorm: true
