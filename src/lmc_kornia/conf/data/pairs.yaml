# Caches of a SuperGlue-style pairs file, written by python -m lmc_kornia.prepare source=pairs
_target_: lmc_kornia.data.PreparedDataModule
train: null
val: null
test: null
features: false
batch_size: 16
num_workers: 2
