# every putative kept (RANSAC alone on all of them follows in the pose metrics)
_target_: lmc_kornia.twoview.pruners.KeepAll
