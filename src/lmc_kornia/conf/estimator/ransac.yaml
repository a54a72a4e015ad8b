# OpenCV findEssentialMat (RANSAC) + recoverPose on every candidate E. The pair's threshold
# (estimator.preset / threshold / confidence / yfcc_threshold_px) is set in eval.yaml for every estimator
_target_: lmc_kornia.twoview.estimators.OpenCVEstimator
method: ransac            # ransac | usac_magsac (OpenCV's flag)
max_iters: 10000
seed: 0                   # OpenCV's RNG reset before every estimate (null: not)
