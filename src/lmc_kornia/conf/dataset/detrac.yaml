# A DETRAC cache of python -m lmc_kornia.prepare source=detrac (labels +1 same vehicle, -1, 0 ignored)
kind: datamodule
name: detrac
datamodule:
  _target_: lmc_kornia.data.PreparedDataModule
  test: null
  num_workers: 0
  features: false         # true: LMCNet-F features for pose-sift-v1
