# Lowe's ratio test at the top-level ratio.threshold
_target_: lmc_kornia.twoview.pruners.RatioTest
threshold: ${ratio.threshold}
