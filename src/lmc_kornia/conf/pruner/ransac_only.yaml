# RANSAC on every match, its inliers kept (the command gives it the pose estimator)
_target_: lmc_kornia.twoview.pruners.RansacOnly
f_threshold_px: ${estimator.f_threshold_px}
_runtime_: [pose]
