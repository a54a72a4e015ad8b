# OpenCV findEssentialMat (RANSAC) + recoverPose on every candidate E. The pair's threshold
# (estimator.preset / threshold / confidence / yfcc_threshold_px) is set in eval.yaml for every estimator
_target_: lmc_kornia.twoview.estimators.OpenCVEstimator
method: ransac            # ransac | usac_magsac (OpenCV's flag)
max_iters: 10000
seed: 0                   # s > 0: the matches in permutation s's order, another RANSAC draw (0: as given)
