# @package _global_
# Table 5 from a training sweep (python -m lmc_kornia.train +sweep=table5):
#   python -m lmc_kornia.evaluate +eval_experiment=ablations sweep_dir=outputs/table5
# every finished run's lmc_refiner.pt (its best checkpoint) on each set below, the same pairs and
# estimator for all, beside RANSAC on every match; ablations.json and ablations.md in output_dir.
# The sets: the held-back validation scenes of the training caches (raw nearest-neighbour
# putatives, as in training) and the two pose sets of ../shared/data (OpenCV SIFT 2000 + NN).
defaults:
  - override /data: scenes
sweep_dir: ???
data:
  test: ${oc.env:LMC_PREPARED,outputs/prepared}/v3_val.h5
  mix: null
  num_workers: 0
ablations:
  sets:
    val_scenes: {}
    nerf_fox_a:
      pairs_file: ${oc.env:LMC_SHARED_DATA,../shared/data}/nerf_fox_a/pairs_with_gt.txt
      image_dir: ${oc.env:LMC_SHARED_DATA,../shared/data}/nerf_fox_a
    kitti_00:
      pairs_file: ${oc.env:LMC_SHARED_DATA,../shared/data}/kitti_odometry_00_first5/pairs_with_gt.txt
      image_dir: ${oc.env:LMC_SHARED_DATA,../shared/data}/kitti_odometry_00_first5
visualize: 0
plots: false
