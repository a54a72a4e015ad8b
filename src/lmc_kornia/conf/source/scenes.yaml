# @package _global_
# Real posed scenes (images/ + cameras.json with K and T_cw per image), e.g. train_scenes (lmc_kornia.data.datasets.scenes)
root: null                # a scene folder or a folder of scene folders
scenes: null              # only these scenes (null: all)
exclude_scenes: null      # leave these out (e.g. the validation scenes of a training cache)
label_threshold_px: 5.0   # inlier if the mean point-to-epipolar-line distance is below this
selection:
  rotation_deg: [0, 60]   # relative rotation range of candidate pairs
  max_candidates: 300     # candidate pairs per scene (a seeded random sample)
  min_inliers: 20         # kept if it has this many labelled inliers ...
  min_inlier_ratio: 0.05  # ... this share of inliers among the putatives ...
  min_tri_angle_deg: 1.0  # ... and this median triangulation angle of its inliers
  seed: 0
augment: null             # change each image before detection, e.g. {prob: 0.5} (fields and ranges: data/README.md)
source:
  _target_: lmc_kornia.data.datasets.scenes.ScenesSource
  root: ${root}
  scenes: ${scenes}
  exclude_scenes: ${exclude_scenes}
  selection: ${selection}
  label_threshold_px: ${label_threshold_px}
  augment: ${augment}
  chunk: 16                 # candidate pairs per job (a job shares its images' keypoints)
