# python -m lmc_kornia.hloc_filter: LMCNet on hloc's matches (see lmc_kornia.hloc). A config folder of
# its own: its keys (features=, matches=, ...) are file paths, not the config groups of the other commands

defaults:
  - override hydra/job_logging: stdout   # no log file: the command writes only its output
  - _self_

task_name: hloc_filter
features: null            # hloc's features.h5
matches: null             # hloc's matches.h5
pairs: null               # the pairs list (name0 name1 per line) whose matches are filtered
output: null              # the filtered matches.h5 to write (same layout)
cameras: null             # optional: per-image intrinsics, 'name MODEL W H params...' (hloc's query lists)
checkpoint: pose-v3       # a weight without LMCNet-F features (name or path): pose-v3, pose-v2
threshold: null           # null: the weight's own (and its threshold_ratio_tested); a value: one for every pair
matcher: auto             # what made matches.h5: nn (NN-ratio/NN-mutual) | learned (SuperGlue, LightGlue: its scores) | auto (per pair)
pseudo_focal: 1.0         # K^{-1} weights without cameras: focal this x the long side
batch_size: 8             # pairs per batched refiner call (the same verdicts as one by one, faster per pair)
device: auto              # auto: CUDA when available, else cpu | cpu | cuda | cuda:<i>
backend: torch            # torch | onnxruntime (the network exported once, run in onnxruntime on the CPU)
prefilter: auto           # auto: mutual for weights that read the mutual flag | none | mutual
turn_search: false        # true: the second image also scored turned back by 90/180/270 deg (EXIF not applied; 4x the work)

hydra:
  run:
    dir: .                # no run folder: nothing but `output` is written
  output_subdir: null
  job:
    chdir: false
  help:
    app_name: python -m lmc_kornia.hloc_filter
    template: |-
      python -m lmc_kornia.hloc_filter: reject bad matches of an hloc matches.h5 with LMCNet.

      python -m lmc_kornia.hloc_filter features=features.h5 matches=matches.h5 pairs=pairs.txt output=matches-lmc.h5

      == Config ==
      $CONFIG
