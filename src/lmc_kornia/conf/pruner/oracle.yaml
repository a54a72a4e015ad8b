# the ground-truth labels (an upper bound; pairs with labels only)
_target_: lmc_kornia.twoview.pruners.Oracle
