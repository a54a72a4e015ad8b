# OpenCV contrib's GMS (grid-based motion statistics)
_target_: lmc_kornia.twoview.pruners.GMS
