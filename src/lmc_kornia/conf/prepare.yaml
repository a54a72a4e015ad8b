# python -m lmc_kornia.prepare: images -> SIFT -> NN matches -> labels -> HDF5 cache
source: detrac            # detrac | pairs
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
# features: OpenCV SIFT as the reference, plain nearest-neighbour matching
num_features: 2000
contrast_threshold: 1.0e-5
max_pairs: null
workers: 0                # processes computing pairs in parallel (0: in the main process)
progress: true

hydra:
  run:
    dir: outputs/prepare/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
