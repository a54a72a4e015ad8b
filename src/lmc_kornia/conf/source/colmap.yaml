# @package _global_
# A COLMAP sparse model (cameras, images, points3D as .bin or .txt) and its images (lmc_kornia.data.datasets.colmap)
sparse: null              # the sparse model folder, e.g. sparse/0
images: null              # the image folder
scene_name: null          # name in the pair names (default: the image folder's parent)
backend: auto             # auto: pycolmap when installed | python | pycolmap
label_threshold_px: 5.0
selection:
  rotation_deg: [0, 60]
  overlap: [0.1, 1.0]     # covisibility: shared 3-D points over the smaller image's count
  max_candidates: 300
  min_inliers: 20
  min_inlier_ratio: 0.05
  min_tri_angle_deg: 1.0
  seed: 0
source:
  _target_: lmc_kornia.data.datasets.colmap.ColmapSource
  sparse: ${sparse}
  images: ${images}
  scene_name: ${scene_name}
  backend: ${backend}
  selection: ${selection}
  label_threshold_px: ${label_threshold_px}
  chunk: 16                 # candidate pairs per job (a job shares its images' keypoints)
