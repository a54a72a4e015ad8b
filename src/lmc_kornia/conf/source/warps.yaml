# @package _global_
# Real photographs warped by known motions (lmc_kornia.data.datasets.warps)
images: null              # glob patterns, e.g. ['photos/*.jpg']
pairs_per_image: 10
warp_mode: static         # static: a homography (pose setting) | dynamic: moving objects (DETRAC setting)
warp_strength: 1.0
warp_threshold_px: 3.0    # inlier if within this of the known motion
seed: 0
source:
  _target_: lmc_kornia.data.datasets.warps.WarpsSource
  images: ${images}
  pairs_per_image: ${pairs_per_image}
  mode: ${warp_mode}
  strength: ${warp_strength}
  threshold_px: ${warp_threshold_px}
  seed: ${seed}
