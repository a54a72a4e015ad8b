"""lmc_kornia: Learnable Motion Coherence (LMCNet, Liu et al. CVPR 2021) for kornia pipelines.

The core install gives the kornia slots (:class:`LMCRefiner` after a matcher's flat dict,
:class:`LMCMatcher` in the matcher slot), the network (:class:`LMCNet`) and Laplacian Motion
Fitting (:func:`laplacian_motion_fitting`); the ``train`` and ``eval`` extras add the
command-line tools (``python -m lmc_kornia.train|evaluate|prepare|hloc_filter``).
"""

from lmc_kornia._version import __version__
from lmc_kornia.graph import knn_graph, laplacian_eigs, spectral_smooth
from lmc_kornia.lmf import LaplacianMotionFitting, laplacian_motion_fitting
from lmc_kornia.matcher import LMCMatcher
from lmc_kornia.model import LMCNet
from lmc_kornia.refiner import LMCRefiner
from lmc_kornia.runtime import tune_malloc

__all__ = [
    "LMCMatcher",
    "LMCNet",
    "LMCRefiner",
    "LaplacianMotionFitting",
    "__version__",
    "knn_graph",
    "laplacian_eigs",
    "laplacian_motion_fitting",
    "spectral_smooth",
    "tune_malloc",
]
