# @package _global_
# DAVIS 2016: frames `gap` apart, foreground-mask labels (lmc_kornia.data.datasets.davis)
root: null                # folder with JPEGImages/ and Annotations/
sequences: null
gap: 1
source:
  _target_: lmc_kornia.data.datasets.davis.DavisSource
  root: ${root}
  sequences: ${sequences}
  gap: ${gap}
