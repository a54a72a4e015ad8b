# UA-DETRAC caches written by python -m lmc_kornia.prepare source=detrac (see data/README.md)
_target_: lmc_kornia.data.PreparedDataModule
train: null               # e.g. /data/detrac_train.h5 (the 60 DETRAC-train sequences)
val: null                 # default: test
test: null                # e.g. /data/detrac_test.h5 (the 40 DETRAC-test sequences)
features: false
batch_size: 16
num_workers: 2
