# Laplacian Motion Fitting (Algorithm 1, Proposition 1) with the top-level lmf settings
_target_: lmc_kornia.twoview.pruners.LMF
k_e: ${lmf.k_e}
eta: ${lmf.eta}
threshold: ${lmf.threshold}
