# @package _global_
# UA-DETRAC: frame pairs `gap` apart; labels +1 same vehicle, -1, 0 ignored (lmc_kornia.data.datasets.detrac)
root: null                # folder of the sequence folders (MVI_xxxxx/img00001.jpg ...)
annotations: null         # folder searched for MVI_xxxxx*.xml (default: root)
sequences: null           # e.g. [MVI_20011, MVI_20012]; null: every annotated sequence
gap: 1
source:
  _target_: lmc_kornia.data.datasets.detrac.DetracSource
  root: ${root}
  annotations: ${annotations}
  sequences: ${sequences}
  gap: ${gap}
