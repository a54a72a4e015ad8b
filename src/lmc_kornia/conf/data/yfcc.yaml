# OANet HDF5 dumps (yfcc-sift-2000-{train,val,test}.hdf5 in data.root); see data/README.md
_target_: lmc_kornia.data.OANetDataModule
root: null
name: yfcc
batch_size: 32
num_workers: 4
label_rule: oanet        # ys < 1e-4; "reference": mean point-to-epipolar-line distance < 1e-2
threshold: null
max_points: null
seed: 0
