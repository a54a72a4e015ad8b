# A cache of python -m lmc_kornia.prepare (pairs, warps or detrac source)
kind: datamodule
name: prepared
datamodule:
  _target_: lmc_kornia.data.PreparedDataModule
  test: null
  num_workers: 0
  features: false         # true: LMCNet-F features for pose-sift-v1
