"""The correspondence graph of LMCNet, its Laplacian, eigenpairs and the smoothing operator.

Sections 3.1-3.2 of the paper: a kNN graph over the 4-D correspondences
(:mod:`~lmc_kornia.graph.knn`), its Laplacian as the authors build it
(:mod:`~lmc_kornia.graph.laplacian`), the ``k_e`` smallest eigenpairs
(:mod:`~lmc_kornia.graph.eigensolver`, :mod:`~lmc_kornia.graph.chebyshev`) and Proposition 1,
``s = U diag(1 / (1 + ηλ)) Uᵀ m`` (:mod:`~lmc_kornia.graph.smoothing`).
"""

from lmc_kornia.graph.chebyshev import lanczos_upper_bound
from lmc_kornia.graph.eigensolver import EigMethod, laplacian_eigenpairs, laplacian_eigs
from lmc_kornia.graph.knn import KNN_BACKEND, knn_graph
from lmc_kornia.graph.laplacian import GraphLaplacian, LaplacianKind, graph_laplacian, solver_dtype
from lmc_kornia.graph.smoothing import filter_gain, solve_smooth, spectral_smooth

__all__ = [
    "KNN_BACKEND",
    "EigMethod",
    "GraphLaplacian",
    "LaplacianKind",
    "filter_gain",
    "graph_laplacian",
    "knn_graph",
    "lanczos_upper_bound",
    "laplacian_eigenpairs",
    "laplacian_eigs",
    "solve_smooth",
    "solver_dtype",
    "spectral_smooth",
]
