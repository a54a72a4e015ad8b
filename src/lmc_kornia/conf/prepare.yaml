# python -m lmc_kornia.prepare: images -> SIFT -> NN matches -> labels -> HDF5 cache
source: detrac            # detrac | pairs | warps | davis | oanet_raw
output: null              # the HDF5 cache to write (appended to; existing pairs are skipped)
# detrac: folder with the sequence folders (MVI_xxxxx/img00001.jpg ...), XMLs under annotations
root: null
annotations: null         # default: root
sequences: null           # e.g. [MVI_20011, MVI_20012]; null: every annotated sequence
gap: 1                    # frame pairs gap apart
# pairs: SuperGlue-style pairs file and the folder its image names are relative to
pairs_file: null
image_dir: null
label_threshold_px: 5.0   # pairs: inlier if mean point-to-epipolar-line distance < this
# oanet_raw: root=raw_data/yfcc100m (or sun3d); pairs from pairs/<seq>-te-*-pairs.pkl (test) or visibility
split: test
vis_threshold: 50
pairs_per_sequence: 1000
# warps: real photographs (glob patterns) warped by known motions (lmc_kornia.data.warps)
images: null
pairs_per_image: 10
warp_mode: static         # static: a homography (pose setting) | dynamic: moving objects (DETRAC setting)
warp_strength: 1.0
warp_threshold_px: 3.0    # warps: inlier if within this of the known motion
seed: 0
# features: OpenCV SIFT as the reference (or kornia_sift), plain nearest-neighbour matching
detector: opencv_sift     # opencv_sift | kornia_sift | disk (with weights=<local DISK checkpoint>)
weights: null
num_features: 2000
contrast_threshold: 1.0e-5
max_pairs: null
# eigenpairs are computed on the fly by default; e.g. {k_e: 128} stores them with each pair
cache_eigs: null
workers: 0                # processes computing pairs in parallel (0: in the main process)
progress: true

hydra:
  run:
    dir: outputs/prepare/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
