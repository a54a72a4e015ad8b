"""The LMCNet graph Laplacian of a batch, as one block-diagonal CSR matrix (int32 indices, the
diagonal stored): the form the eigensolver and the conjugate-gradient solve use."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from lmc_kornia.checks import check_finite_rows, check_mask, check_points
from lmc_kornia.graph.knn import knn_graph

LaplacianKind = Literal["reference", "normalized"]


def solver_dtype(device: torch.device | str) -> torch.dtype:
    """The eigen-solve's dtype on ``device``: float64, float32 on MPS (no float64 there)."""
    return torch.float32 if torch.device(device).type == "mps" else torch.float64


def _csr(crow: Tensor, col: Tensor, values: Tensor, size: int) -> Tensor:
    """A square CSR matrix with int32 indices where they fit (what MKL and cuSPARSE take), without
    torch's beta warning."""
    if values.numel() < 2**31 - 1 and size < 2**31 - 1:
        crow, col = crow.to(torch.int32), col.to(torch.int32)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(crow, col, values, (size, size), check_invariants=False)


def _sorted_unique(keys: Tensor) -> tuple[Tensor, Tensor]:
    """``torch.unique(keys, sorted=True, return_inverse=True)`` of non-negative int64 keys, on the
    CPU by one numpy sort of ``key << b | position`` (faster than ``torch.sort``)."""
    n = keys.numel()
    bits = max(1, (n - 1).bit_length())
    if keys.device.type != "cpu" or n == 0 or int(keys.max()) >= 1 << (63 - bits):
        return torch.unique(keys, sorted=True, return_inverse=True)
    packed = np.sort((keys.numpy() << bits) | np.arange(n, dtype=np.int64))
    sorted_keys = packed >> bits
    first = np.empty(n, dtype=bool)
    first[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    inverse = np.empty(n, dtype=np.int64)
    inverse[packed & ((1 << bits) - 1)] = np.cumsum(first) - 1
    return torch.from_numpy(sorted_keys[first]), torch.from_numpy(inverse)


@dataclass
class GraphLaplacian:
    """A batch of sparse graph Laplacians ``L = diag(r) − Â`` (block-diagonal storage).

    Attributes:
        matrix: ``L`` as one block-diagonal CSR matrix :math:`(B N, B N)`, diagonal stored.
        diag: :math:`(B, N)` ``r``: ``Â1`` (reference) or 1 (``I − Â``); 0 on padding rows.
        mask: :math:`(B, N)` real rows.
        knn_idx, knn_valid: the kNN graph it was built from, :math:`(B, N, k)`.
    """

    matrix: Tensor
    diag: Tensor
    mask: Tensor
    knn_idx: Tensor
    knn_valid: Tensor

    @property
    def shape(self) -> tuple[int, int]:
        return (self.diag.shape[0], self.diag.shape[1])

    def rows(self) -> Tensor:
        """Row of every stored entry of :attr:`matrix` (its COO row indices), :math:`(nnz,)`."""
        crow = self.matrix.crow_indices()
        return torch.repeat_interleave(torch.arange(crow.numel() - 1, device=crow.device), crow.diff())

    def matvec(self, x: Tensor) -> Tensor:
        """``L x`` for a block :math:`(B, N, C)`; returns :math:`(B, N, C)`."""
        b, n = self.shape
        return (self.matrix @ x.reshape(b * n, x.shape[-1])).reshape(x.shape)

    def to(self, dtype: torch.dtype) -> GraphLaplacian:
        """The same operator in another floating dtype."""
        if dtype == self.diag.dtype:
            return self
        return GraphLaplacian(
            self.matrix.to(dtype), self.diag.to(dtype), self.mask, self.knn_idx, self.knn_valid
        )

    def to_dense(self) -> Tensor:
        """The dense Laplacians :math:`(B, N, N)`; for tests and small graphs only."""
        b, n = self.shape
        a = self.matrix.to_dense().reshape(b, n, b, n)
        return a[torch.arange(b), :, torch.arange(b), :]

    def to_scipy(self, i: int = 0):  # noqa: ANN201 (scipy is imported lazily)
        """Item ``i`` as a ``scipy.sparse.csr_matrix`` over its real rows only (float64)."""
        import scipy.sparse as sp

        _, n = self.shape
        crow = self.matrix.crow_indices().cpu()
        lo, hi = int(crow[i * n]), int(crow[(i + 1) * n])  # item i's block: rows [i n, (i + 1) n)
        block = sp.csr_matrix(
            (
                self.matrix.values()[lo:hi].to(torch.float64).cpu().numpy(),
                (self.matrix.col_indices()[lo:hi].cpu() - i * n).numpy(),
                (crow[i * n : (i + 1) * n + 1] - lo).numpy(),
            ),
            shape=(n, n),
        )
        rows = np.flatnonzero(self.mask[i].cpu().numpy())
        return block if len(rows) == n else block[rows][:, rows].tocsr()

    def upper_bound(self, rows: Tensor | None = None) -> Tensor:
        """Gershgorin bound on each item's largest eigenvalue, :math:`(B,)`."""
        b, n = self.shape
        radius = torch.zeros(b * n, dtype=self.diag.dtype, device=self.diag.device)
        radius.index_add_(0, self.rows() if rows is None else rows, self.matrix.values().abs())
        return radius.reshape(b, n).amax(dim=1)


def graph_laplacian(
    xs: Tensor,
    knn: int = 8,
    sigma: float = 0.1,
    min_weight: float = 0.05,
    mask: Tensor | None = None,
    laplacian: LaplacianKind = "reference",
    dtype: torch.dtype | None = None,
) -> GraphLaplacian:
    """Build the LMCNet graph Laplacian of a batch of correspondences (steps 1-5 above).

    Args:
        xs: :math:`(B, N, 4)` correspondences.
        knn, sigma, min_weight: neighbours besides the node, ``w = exp(−d²/σ²)``, its lower clamp.
        mask: :math:`(B, N)` real rows (padding rows get no edges).
        laplacian: ``"reference"`` (``diag(Â1) − Â``, the authors') or ``"normalized"`` (``I − Â``).
        dtype: of the operator (default ``xs.dtype``).

    Returns:
        A :class:`GraphLaplacian`; no gradient flows through it.
    """
    check_points(xs)
    if laplacian not in ("reference", "normalized"):
        raise ValueError(f"laplacian must be 'reference' or 'normalized', got {laplacian!r}")
    if sigma <= 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    m = check_mask(mask, xs)
    dtype = dtype or xs.dtype
    xs = xs.detach()
    check_finite_rows(xs, m)
    b, n, _ = xs.shape
    idx, dist2, valid = knn_graph(xs, knn, m)
    k = idx.shape[-1]
    dev = xs.device
    bn = b * n
    w = torch.exp(-dist2.to(dtype) / sigma**2).clamp_min(min_weight)
    self_loop = idx == torch.arange(n, device=dev)[None, :, None]
    w = torch.where(valid & ~self_loop, w, torch.zeros((), dtype=dtype, device=dev))
    rows = torch.arange(bn, device=dev).repeat_interleave(k)
    cols = (idx + (torch.arange(b, device=dev) * n)[:, None, None]).reshape(-1)
    vals = 0.5 * w.reshape(-1)
    # A = (W + Wᵀ)/2 plus a zero diagonal, merged by keys row·BN + col (sorted: CSR order)
    diag_ids = torch.arange(bn, device=dev)
    keys = torch.cat([rows * bn + cols, cols * bn + rows, diag_ids * (bn + 1)])
    ukeys, inverse = _sorted_unique(keys)
    a = torch.zeros(ukeys.numel(), dtype=dtype, device=dev).index_add_(
        0, inverse, torch.cat([vals, vals, torch.zeros(bn, dtype=dtype, device=dev)])
    )
    ur, uc = ukeys // bn, ukeys % bn
    deg = torch.zeros(bn, dtype=dtype, device=dev).index_add_(0, ur, a)
    inv_sqrt = torch.where(deg > 0, deg.clamp_min(torch.finfo(dtype).tiny).rsqrt(), 0.0)
    a = a * inv_sqrt[ur] * inv_sqrt[uc]
    if laplacian == "reference":
        diag = torch.zeros(bn, dtype=dtype, device=dev).index_add_(0, ur, a)
    else:
        diag = m.reshape(-1).to(dtype)
    values = torch.where(ur == uc, diag[ur], -a)
    crow = torch.zeros(bn + 1, dtype=torch.long, device=dev)
    crow[1:] = torch.cumsum(torch.bincount(ur, minlength=bn), 0)
    matrix = _csr(crow, uc, values, bn)
    return GraphLaplacian(matrix=matrix, diag=diag.reshape(b, n), mask=m, knn_idx=idx, knn_valid=valid)


# per-degree growth <= 2·199 + 1 < 400, so 4 degrees stay below 400**4 ≈ 3e10, far inside float32
