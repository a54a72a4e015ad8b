# Caches of a SuperGlue-style pairs file, written by python -m lmc_kornia.prepare source=pairs
_target_: lmc_kornia.data.PreparedDataModule
train: null
val: null
test: null
features: false
batch_size: 16
num_workers: 2
max_rows: null           # cut training pairs to random subsets of this many rows (faster steps)
synthetic: null          # e.g. {size: 2000, mode: static}: synthetic pairs mixed into training
