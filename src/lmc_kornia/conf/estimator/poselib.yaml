# poselib estimate_relative_pose (LO-RANSAC + refinement; pip install poselib)
_target_: lmc_kornia.twoview.estimators.PoselibEstimator
max_iters: 10000
