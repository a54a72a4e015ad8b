"""k nearest neighbours of correspondences in 4-D: a k-d tree on the CPU (pykdtree, else scipy), a
chunked exact ``cdist`` + ``topk`` elsewhere; the same neighbours, ties aside."""

from __future__ import annotations

import functools
import importlib.util
import os
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lmc_kornia.checks import check_mask, masked_fill_rows

_CDIST_CHUNK_ELEMS = 1 << 24
_KDTREE_MIN_N = 256
# one thread: a second one competes with torch's spinning OpenMP workers
_KDTREE_WORKERS = 1
#: the CPU kNN's k-d tree: "pykdtree" when it is installed (the ``fast`` extra), else "scipy"
KNN_BACKEND = "pykdtree" if importlib.util.find_spec("pykdtree") is not None else "scipy"


def knn_graph(xs: Tensor, knn: int = 8, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """k nearest neighbours of every correspondence in the 4-D space, the node itself included.

    Args:
        xs: :math:`(B, N, D)`; knn: neighbours besides the node (``min(knn + 1, N)`` returned).
        mask: :math:`(B, N)` real rows; padding is never a neighbour.

    Returns:
        ``(idx, dist2, valid)`` :math:`(B, N, k)`; ``valid`` false for missing slots and padding.

    Example:
        >>> idx, dist2, valid = knn_graph(torch.rand(2, 100, 4), knn=8)
        >>> idx.shape, bool((idx[..., 0] == torch.arange(100)).all())  # the node itself first
        (torch.Size([2, 100, 9]), True)
    """
    if xs.dim() != 3:
        raise ValueError(f"xs must have shape (B, N, D), got {tuple(xs.shape)}")
    if knn < 0:
        raise ValueError(f"knn must be >= 0, got {knn}")
    b, n, _ = xs.shape
    m = check_mask(mask, xs)
    k = min(knn + 1, n)
    if n == 0 or b == 0:
        empty = torch.zeros(b, n, k, dtype=torch.long, device=xs.device)
        return empty, empty.to(xs.dtype), empty.bool()
    # half precision has no cdist on the CPU, and neighbours of a 16-bit grid tie: float32 at least
    x = masked_fill_rows(xs if xs.dtype in (torch.float32, torch.float64) else xs.float(), m)
    if xs.device.type == "cpu" and n >= _KDTREE_MIN_N:
        return _knn_kdtree(x, m, k)
    chunk = max(1, _CDIST_CHUNK_ELEMS // max(1, b * n))
    idx_parts, d_parts = [], []
    padded = not bool(m.all())
    for s in range(0, n, chunk):
        # exact differences, not the matmul expansion: neighbours must not depend on rounding
        d = torch.cdist(x[:, s : s + chunk], x, compute_mode="donot_use_mm_for_euclid_dist")
        if padded:
            d.masked_fill_(~m[:, None, :], float("inf"))
        dk, ik = torch.topk(d, k, dim=-1, largest=False, sorted=True)
        idx_parts.append(ik)
        d_parts.append(dk)
    idx = torch.cat(idx_parts, 1)
    dist2 = torch.cat(d_parts, 1) ** 2
    valid = torch.isfinite(dist2) & m[:, :, None]
    dist2 = torch.where(valid, dist2, torch.zeros((), dtype=xs.dtype, device=xs.device))
    idx = torch.where(valid, idx, torch.arange(n, device=xs.device)[None, :, None].expand_as(idx))
    return idx, dist2, valid


def _knn_kdtree(x: Tensor, m: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """Exact kNN on the CPU with a k-d tree (:data:`KNN_BACKEND`), item by item."""
    b, n, _ = x.shape
    idx = torch.arange(n)[None, :, None].expand(b, n, k).clone()
    dist2 = torch.zeros(b, n, k, dtype=torch.float64)
    valid = torch.zeros(b, n, k, dtype=torch.bool)
    xn = x.detach().double().numpy()
    mn = m.cpu().numpy()
    for i in range(b):
        rows = np.flatnonzero(mn[i])
        kk = min(k, len(rows))
        if kk == 0:
            continue
        d, j = _kdtree_query(xn[i, rows], kk)  # a fancy index: a contiguous copy
        # an item without padding takes plain slices: scattered writes are slow
        r = slice(0, n) if len(rows) == n else torch.from_numpy(rows)
        idx[i, r, :kk] = torch.from_numpy(j if len(rows) == n else rows[j])
        dist2[i, r, :kk] = torch.from_numpy(d**2)
        valid[i, r, :kk] = True
    return idx, dist2.to(x.dtype), valid


@functools.cache
def _pykdtree() -> Any:
    """pykdtree's ``KDTree``, its own libgomp loaded with ``OMP_WAIT_POLICY=PASSIVE`` (unless the user
    set one), so that its threads sleep instead of spinning on torch's cores."""
    saved = os.environ.get("OMP_WAIT_POLICY")
    if saved is None:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    try:
        from pykdtree.kdtree import KDTree
    finally:
        if saved is None:
            del os.environ["OMP_WAIT_POLICY"]
    return KDTree


def _kdtree_query(pts: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices :math:`(n, k)` of the ``k`` nearest points of each of ``pts`` :math:`(n, D)`,
    itself first (pykdtree with the ``fast`` extra, else scipy)."""
    if KNN_BACKEND == "pykdtree":
        d, j = _pykdtree()(pts).query(pts, k=k)
    else:
        from scipy.spatial import cKDTree

        d, j = cKDTree(pts).query(pts, k=k, workers=_KDTREE_WORKERS)
    n = len(pts)
    return np.asarray(d, dtype=np.float64).reshape(n, k), np.asarray(j, dtype=np.int64).reshape(n, k)
