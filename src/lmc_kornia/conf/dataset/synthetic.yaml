# Held-out synthetic pairs (lmc_kornia.data.synthetic), never used for model selection
kind: datamodule
name: synthetic
datamodule:
  _target_: lmc_kornia.data.SyntheticDataModule
  batch_size: 8
  val_size: 32
  seed: 0
  mode: static
  n_range: [500, 2000]
  outlier_ratio: [0.7, 0.95]
