# @package _global_
# A SuperGlue-style pairs file (name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]); epipolar labels (lmc_kornia.data.datasets.pairs)
pairs_file: null
image_dir: null           # default: the pairs file's folder
label_threshold_px: 5.0   # inlier if the mean point-to-epipolar-line distance is below this
source:
  _target_: lmc_kornia.data.datasets.pairs.PairsFileSource
  pairs_file: ${pairs_file}
  image_dir: ${image_dir}
  label_threshold_px: ${label_threshold_px}
