"""The correspondence graph of LMCNet, its Laplacian, eigenpairs and the smoothing operator.

Section 3.1-3.2 of Liu et al., "Learnable Motion Coherence for Correspondence Pruning"
(CVPR 2021). A putative correspondence is a node ``(x0, y0, x1, y1)``; the graph links each
node to its k nearest nodes in that 4-D space. A motion field ``m`` (``(N, C)``) is smooth on
the graph when ``mᵀ L m`` is small, and the smooth field closest to the observed one,

    argmin_s ‖s − m‖² + η sᵀ L s                                   (Eq. 2)

is ``s = (I + ηL)^{-1} m = U diag(1 / (1 + ηλ)) Uᵀ m`` (Proposition 1), truncated in the
paper to the ``k_e`` smallest eigenpairs ``(λ, U)`` of ``L``.

The graph follows the authors' implementation exactly (their ``small_min`` graph):

1. k + 1 nearest nodes, the node itself included, squared Euclidean distance ``d²``;
2. ``w = exp(−d² / σ²)``, raised to at least ``min_weight``, the diagonal set to 0;
3. ``A = (W + Wᵀ) / 2``;  4. ``Â = D^{-1/2} A D^{-1/2}`` with ``D = diag(A1)``;
5. ``L = diag(Â1) − Â`` (``laplacian="reference"``) or the textbook ``I − Â``
   (``laplacian="normalized"``).

Modules: :mod:`~lmc_kornia.graph.knn` (step 1), :mod:`~lmc_kornia.graph.laplacian` (steps
2-5), :mod:`~lmc_kornia.graph.eigensolver` (the eigenpairs: dense, scipy, or the batched
Chebyshev subspace iteration of :mod:`~lmc_kornia.graph.chebyshev`),
:mod:`~lmc_kornia.graph.smoothing` (Proposition 1).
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
