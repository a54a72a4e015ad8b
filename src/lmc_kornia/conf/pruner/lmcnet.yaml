# LMCNet with the weight checkpoint= (its threshold, pre-filter and device from the top level)
_target_: lmc_kornia.twoview.pruners.LMCNetPruner
checkpoint: ${checkpoint}
threshold: ${lmcnet_threshold}
pseudo_focal: ${pseudo_focal}
device: ${device}
prefilter: ${lmcnet_prefilter}
