# OpenCV findEssentialMat (USAC_MAGSAC) + recoverPose on every candidate E
defaults:
  - ransac
  - _self_
method: usac_magsac
