# kornia's AdaLAM (top-level adalam: overrides of its default config)
_target_: lmc_kornia.twoview.pruners.AdaLAM
config: ${adalam}
device: ${device}
