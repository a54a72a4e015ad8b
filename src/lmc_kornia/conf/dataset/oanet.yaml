# OANet test dumps (yfcc-sift-2000-test.hdf5 or sun3d-...) under root
kind: datamodule
name: oanet
datamodule:
  _target_: lmc_kornia.data.OANetDataModule
  root: null
  name: yfcc               # yfcc | sun3d
  num_workers: 0
