# Synthetic two-view pairs (lmc_kornia.data.datasets.synthetic): the embedded default, no download
_target_: lmc_kornia.data.SyntheticDataModule
batch_size: 8
num_workers: 0
val_size: 32
seed: 0
mode: static             # "dynamic": moving objects over a static background (DETRAC setting)
n_range: [200, 600]      # the paper uses 2000; small pairs keep the quick profile quick
outlier_ratio: [0.7, 0.95]
structured_fraction: 0.15
features: false          # simulate SIFT attributes and build LMCNet-F features
eig: null                # e.g. {k_e: 32}: compute eigenpairs in the data workers
train_virtual: true      # virtual matches in training pairs; off by itself when the geometric loss cannot start
