# LMCNet with the weight checkpoint= (its threshold, pre-filter, turn search and device from the top level)
_target_: lmc_kornia.twoview.pruners.LMCNetPruner
checkpoint: ${checkpoint}
threshold: ${lmcnet_threshold}
pseudo_focal: ${pseudo_focal}
device: ${device}
prefilter: ${lmcnet_prefilter}
turn_search: ${lmcnet_turn_search}
