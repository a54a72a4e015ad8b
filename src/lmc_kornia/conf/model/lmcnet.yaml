# LMCNet options: every key of lmc_kornia.model.LMCNet.default_conf (its docstring says what each
# does), stored as the node model/lmcnet_defaults by lmc_kornia.cli.train; add overrides below it
defaults:
  - lmcnet_defaults
  - _self_
