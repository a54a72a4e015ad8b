"""lmc_kornia: Learnable Motion Coherence (LMCNet, Liu et al. CVPR 2021) for kornia pipelines."""

from lmc_kornia.graph import knn_graph, laplacian_eigs, spectral_smooth
from lmc_kornia.lmf import LaplacianMotionFitting, laplacian_motion_fitting
from lmc_kornia.model import LMCNet
from lmc_kornia.refiner import LMCRefiner
from lmc_kornia.runtime import tune_malloc

__version__ = "0.1.0"

__all__ = [
    "LMCNet",
    "LMCRefiner",
    "LaplacianMotionFitting",
    "knn_graph",
    "laplacian_eigs",
    "laplacian_motion_fitting",
    "spectral_smooth",
    "tune_malloc",
]
