# The mismatch-removal benchmark format (mats/<id>.mat with X, Y, 1-based CorrectIndex; images/<id>_{l,r}.*)
kind: datamodule
name: mismatch
datamodule:
  _target_: lmc_kornia.data.MismatchDataModule
  root: null
  variant: large          # large (<id>.mat) | small (<id>_1.5.mat) | all
