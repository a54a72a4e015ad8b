# Mismatch-removal benchmark folders (mats/<id>.mat with X, Y, CorrectIndex; images/<id>_{l,r}.*)
_target_: lmc_kornia.data.MismatchDataModule
root: null
variant: large            # large: <id>.mat | small: <id>_1.5.mat | all
batch_size: 8
num_workers: 0
