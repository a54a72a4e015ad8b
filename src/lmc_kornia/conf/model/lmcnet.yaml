# LMCNet options (lmc_kornia.model.LMCNet.default_conf): the paper's defaults
channels: 128
clusters: 128
num_blocks: 4
knn: 8
sigma: 0.1
min_weight: 0.05
laplacian: reference   # diag(Â1) − Â as the authors; "normalized" for I − Â
spectral: eig          # "solve": exact (I + ηL)^{-1} by conjugate gradients
k_e: 32
eta0: 10.0
eta_init: 10.0
eig_method: auto
image_feats_dim: 0
geom_feats_dim: 0
side_info: []          # side information channels: [ratio, mutual] (descriptor matching), [match_scores] (learned matchers)
use_lc: true
use_cr: true
