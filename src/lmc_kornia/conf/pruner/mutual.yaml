# mutual nearest neighbours of descriptor matching
_target_: lmc_kornia.twoview.pruners.MutualNN
