"""The smallest eigenpairs of a batch of sparse graph Laplacians (:func:`laplacian_eigenpairs`):
Chebyshev subspace iteration for large graphs, dense ``eigh`` for small ones, or scipy's ``eigsh``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import Tensor

from lmc_kornia.graph.chebyshev import eigs_chebyshev
from lmc_kornia.graph.laplacian import GraphLaplacian, LaplacianKind, _csr, graph_laplacian, solver_dtype

EigMethod = Literal["auto", "chebyshev", "dense", "scipy"]


def _eigs_scipy(lap: GraphLaplacian, k: int) -> tuple[Tensor, Tensor]:
    from scipy.sparse.linalg import eigsh

    b, n = lap.shape
    mask = lap.mask.cpu().numpy()
    vals = np.zeros((b, k))
    vecs = np.zeros((b, n, k))
    for i in range(b):
        rows = np.flatnonzero(mask[i])  # padding rows are isolated nodes: leave them out
        lap_i = lap.to_scipy(i)
        kk = min(k, len(rows))
        if kk >= len(rows) - 1:
            w, v = np.linalg.eigh(lap_i.toarray())
        else:
            w, v = eigsh(lap_i, k=kk, which="SA", tol=1e-10)
        order = np.argsort(w)[:kk]
        vals[i, :kk] = w[order]
        vecs[i][np.ix_(rows, np.arange(kk))] = v[:, order]
    return torch.from_numpy(vals), torch.from_numpy(vecs)


def laplacian_eigenpairs(
    lap: GraphLaplacian,
    k_e: int,
    method: EigMethod = "auto",
    tol: float = 1e-6,
    max_iter: int = 100,
    degree: int = 24,
    dense_below: int | None = None,
    seed: int = 0,
    filter_dtype: torch.dtype | None = torch.float32,
) -> tuple[Tensor, Tensor]:
    """The ``k_e`` smallest eigenpairs of each Laplacian of a batch.

    Items with fewer than ``k_e`` rows get zero columns beyond their pairs; padding rows are 0.

    Args:
        lap: the batch of Laplacians (:func:`graph_laplacian`).
        k_e: number of eigenpairs.
        method: ``"chebyshev"``, ``"dense"`` (``eigh``), ``"scipy"`` (``eigsh``, the reference's) or
            ``"auto"``: dense up to ``dense_below`` rows (None: 350 for one item, 200 for more).
        tol: ``‖Lu − λu‖ <= tol·λ_max`` for every pair; max_iter, degree: the Chebyshev rounds.
        filter_dtype: of the filter's products (None: ``lap``'s); seed: of the start block.

    Returns:
        ``eigvals`` :math:`(B, k_e)` ascending and ``eigvecs`` :math:`(B, N, k_e)`.
    """
    if method not in ("auto", "chebyshev", "dense", "scipy"):
        raise ValueError(f"method must be auto|chebyshev|dense|scipy, got {method!r}")
    if k_e < 1:
        raise ValueError(f"k_e must be >= 1, got {k_e}")
    b, n = lap.shape
    dtype, dev = lap.diag.dtype, lap.diag.device
    vals = torch.zeros(b, k_e, dtype=dtype, device=dev)
    vecs = torch.zeros(b, n, k_e, dtype=dtype, device=dev)
    n_valid = lap.mask.sum(1)
    if n == 0 or b == 0:
        return vals, vecs
    if dense_below is None:
        dense_below = 350 if int((n_valid > 0).sum()) <= 1 else 200
    big = n_valid > max(dense_below, 3 * k_e) if method == "auto" else n_valid > 0
    if method in ("chebyshev", "auto") and bool(big.any()):
        sel = big.nonzero().squeeze(1)
        sub = _select(lap, sel)
        kk = min(k_e, int(n_valid[sel].min()))
        if method == "chebyshev" and kk < k_e:
            raise ValueError(f"method='chebyshev' needs at least k_e={k_e} rows per item")
        w, v = eigs_chebyshev(sub, kk, tol, max_iter, degree, seed, filter_dtype)
        vals[sel, :kk], vecs[sel, :, :kk] = w, v
    small = ~big if method in ("chebyshev", "auto") else n_valid > 0
    for i in small.nonzero().squeeze(1).tolist():
        nv = int(n_valid[i])
        if nv == 0:
            continue
        sub = _select(lap, torch.tensor([i], device=dev))
        rows = lap.mask[i].nonzero().squeeze(1)
        kk = min(k_e, nv)
        if method == "scipy":
            w, v = _eigs_scipy(sub, kk)
        else:
            dense = sub.to_dense()[0][rows][:, rows]
            w_all, v_all = torch.linalg.eigh(dense)
            w, v = w_all[None, :kk], torch.zeros(1, n, kk, dtype=dtype, device=dev)
            v[0, rows] = v_all[:, :kk]
        vals[i, :kk], vecs[i, :, :kk] = w[0].to(vals), v[0].to(vecs)
    return vals, vecs


def _select(lap: GraphLaplacian, sel: Tensor) -> GraphLaplacian:
    """The sub-batch ``sel`` of a batch of Laplacians."""
    b, n = lap.shape
    if sel.numel() == b:
        return lap
    crow = lap.matrix.crow_indices()
    starts, ends = crow[sel * n], crow[(sel + 1) * n]
    counts = ends - starts
    offsets = torch.cumsum(counts, 0) - counts  # where each selected block starts in the new matrix
    # entries of the selected blocks, in order, shifted to their new block positions
    pos = torch.repeat_interleave(starts - offsets, counts) + torch.arange(
        int(counts.sum()), device=crow.device
    )
    shift = torch.repeat_interleave((torch.arange(sel.numel(), device=sel.device) - sel) * n, counts)
    block_rows = crow.reshape(-1)[: b * n].reshape(b, n)[sel] - starts[:, None]
    new_crow = torch.cat([(block_rows + offsets[:, None]).reshape(-1), counts.sum().reshape(1)])
    matrix = _csr(new_crow, lap.matrix.col_indices()[pos] + shift, lap.matrix.values()[pos], sel.numel() * n)
    return GraphLaplacian(matrix, lap.diag[sel], lap.mask[sel], lap.knn_idx[sel], lap.knn_valid[sel])


def laplacian_eigs(
    xs: Tensor,
    k_e: int = 32,
    knn: int = 8,
    sigma: float = 0.1,
    min_weight: float = 0.05,
    mask: Tensor | None = None,
    laplacian: LaplacianKind = "reference",
    method: EigMethod = "auto",
) -> tuple[Tensor, Tensor]:
    """The ``k_e`` smallest eigenpairs of the LMCNet graph Laplacian, on the fly.

    :func:`graph_laplacian` then :func:`laplacian_eigenpairs` in float64, no gradient. ``xs``
    :math:`(B, N, 4)`, ``mask`` :math:`(B, N)`; ``k_e``: 32 in the network, 128 for LMF.

    Returns:
        ``eigvals`` :math:`(B, k_e)` and ``eigvecs`` :math:`(B, N, k_e)` in ``xs.dtype``.

    Example:
        >>> xs = torch.rand(2, 500, 4)
        >>> lam, u = laplacian_eigs(xs, k_e=32)
        >>> lam.shape, u.shape
        (torch.Size([2, 32]), torch.Size([2, 500, 32]))
    """
    with torch.no_grad():
        lap = graph_laplacian(xs, knn, sigma, min_weight, mask, laplacian, dtype=solver_dtype(xs.device))
        vals, vecs = laplacian_eigenpairs(lap, k_e, method=method)
    return vals.to(xs.dtype), vecs.to(xs.dtype)
