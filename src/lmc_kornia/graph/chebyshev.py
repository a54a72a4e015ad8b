"""Batched Chebyshev-filtered subspace iteration (Zhou, Saad et al., J. Comput. Phys. 2006) for the
smallest eigenpairs of a batch's block-diagonal CSR Laplacian, linear in N. Written here: no
library offers it for a batch of sparse matrices on CPU and CUDA. Entry: :func:`eigs_chebyshev`.
"""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import torch
from torch import Tensor

from lmc_kornia.graph.laplacian import GraphLaplacian, _csr

# the first filter damps [cut, λ_max], cut = max(0.1, 1.5 p / n) λ_max for p columns on n nodes:
# near the p-th eigenvalue of these kNN graphs, so the wanted pairs are not damped too
_FIRST_CUT = 0.1
_FIRST_CUT_PER_COLUMN = 1.5
_FIRST_CUT_MAX = 0.5
# extra block columns beyond k_e: a wider gap to the cut speeds convergence up
_OVERSAMPLE = 0.5

# the filter's iterates may grow by this factor between two rescalings (float32 holds 3e38)
_MAX_GROWTH = 1e25

# Rayleigh-Ritz whitens the block by its Gram matrix's Cholesky factor where cond <= 1e6, else by
# its eigenpairs where cond <= 1e8 (the Ritz vectors are orthonormal to ~eps·cond(Gram))
_CHOL_MAX_COND = 1e6
_GRAM_MAX_COND = 1e8


def _scaled_gram(y: Tensor) -> tuple[Tensor, Tensor]:
    """``D`` :math:`(B, p)`, the inverse column norms, and the Jacobi-scaled Gram matrix
    ``S' = D yᵀy D`` :math:`(B, p, p)` (unit diagonal, near-optimal condition) of :math:`(B, N, p)`."""
    gram = y.transpose(1, 2) @ y
    scale = torch.diagonal(gram, dim1=1, dim2=2).clamp_min(torch.finfo(y.dtype).tiny).rsqrt()
    return scale, gram * scale.unsqueeze(1) * scale.unsqueeze(2)


def _ritz_coefficients(lap: GraphLaplacian, y: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Rayleigh-Ritz of ``L`` on ``span(y)`` :math:`(B, N, p)`: ``(θ, Y, LY, V)`` with Ritz values
    ascending, a basis ``Y``, ``LY`` and ``V`` such that the Ritz vectors are ``Y V``. Whitened by
    the Cholesky factor of ``D yᵀy D``, else its eigenpairs, else a QR of ``y``."""
    ly = lap.matvec(y)
    yt = y.transpose(1, 2)
    scale, scaled = _scaled_gram(y)
    chol, info = torch.linalg.cholesky_ex(scaled)
    pivots = torch.diagonal(chol, dim1=1, dim2=2)
    # S' = R Rᵀ has a unit diagonal, so cond(S') >= 1 / min(R_ii)²
    if bool((info == 0).all()) and bool((pivots.amin(1).square() * _CHOL_MAX_COND > 1).all()):
        # W = D R^{-T}: Wᵀ yᵀ L y W = R^{-1} (D yᵀ L y D) R^{-T}, two triangular solves
        a = (yt @ ly) * scale.unsqueeze(1) * scale.unsqueeze(2)
        h = torch.linalg.solve_triangular(chol, a, upper=False)
        h = torch.linalg.solve_triangular(chol, h.transpose(1, 2), upper=False)
        theta, w = torch.linalg.eigh(0.5 * (h + h.transpose(1, 2)))
        v = scale.unsqueeze(2) * torch.linalg.solve_triangular(chol.transpose(1, 2), w, upper=True)
        return theta, y, ly, v
    gram_vals, gram_vecs = torch.linalg.eigh(scaled)
    if bool((gram_vals[:, :1] * _GRAM_MAX_COND > gram_vals[:, -1:]).all()):
        white = scale.unsqueeze(2) * gram_vecs * gram_vals.rsqrt().unsqueeze(1)
        h = white.transpose(1, 2) @ (yt @ ly) @ white
        theta, w = torch.linalg.eigh(0.5 * (h + h.transpose(1, 2)))
        return theta, y, ly, white @ w
    q = torch.linalg.qr(y)[0].contiguous()  # LAPACK's Q is column-major: one copy, faster products
    lq = lap.matvec(q)
    h = q.transpose(1, 2) @ lq
    theta, v = torch.linalg.eigh(0.5 * (h + h.transpose(1, 2)))
    return theta, q, lq, v


def lanczos_upper_bound(
    lap: GraphLaplacian, steps: int = 10, seed: int = 0, gershgorin: Tensor | None = None
) -> Tensor:
    """Upper estimate of every item's ``λ_max`` :math:`(B,)`: the top Ritz value of ``steps``
    Lanczos steps plus its residual (Zhou, Saad et al. 2006, Sec. 4), capped by Gershgorin's."""
    b, n = lap.shape
    dtype, dev = lap.diag.dtype, lap.diag.device
    gersh = lap.upper_bound() if gershgorin is None else gershgorin
    steps = max(1, min(steps, int(lap.mask.sum(1).min())))
    gen = torch.Generator(device="cpu").manual_seed(seed)
    v = (torch.rand(b, n, 1, generator=gen, dtype=dtype).to(dev) - 0.5) * lap.mask.unsqueeze(-1)
    v = v / v.norm(dim=1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
    v_prev = torch.zeros_like(v)
    beta = torch.zeros(b, 1, 1, dtype=dtype, device=dev)
    alphas, betas = [], []
    for _ in range(steps):
        w = lap.matvec(v) - beta * v_prev
        alpha = (w * v).sum(1, keepdim=True)
        w = w - alpha * v
        beta = w.norm(dim=1, keepdim=True)
        alphas.append(alpha.reshape(b))
        betas.append(beta.reshape(b))
        v_prev, v = v, w / beta.clamp_min(torch.finfo(dtype).tiny)
    off = torch.stack(betas[:-1], 1) if steps > 1 else torch.zeros(b, 0, dtype=dtype, device=dev)
    t = torch.diag_embed(torch.stack(alphas, 1)) + torch.diag_embed(off, 1) + torch.diag_embed(off, -1)
    theta, s = torch.linalg.eigh(t)
    # a bound unless the start missed the top eigenvector (_subspace_iteration then falls back)
    return torch.minimum(theta[:, -1] + betas[-1] * s[:, -1, -1].abs(), gersh)


def _chebyshev_filter(
    lap: GraphLaplacian, rows: Tensor, x: Tensor, degree: int, cut: Tensor, upper: Tensor
) -> Tensor:
    """``T_m(M) x`` :math:`(B N, p)`, ``M = (L − cI)/e`` mapping ``[cut, upper]`` to ``[−1, 1]``:
    one sparse ``addmm`` per degree, both iterates rescaled before they could overflow float32."""
    b, n = lap.shape
    mat = lap.matrix
    e = (upper - cut) / 2
    c = (upper + cut) / 2
    item = torch.div(rows, n, rounding_mode="floor")
    col = mat.col_indices()
    shifted = (mat.values() - torch.where(col == rows, c[item], 0.0)) / e[item]
    m = _csr(mat.crow_indices(), col, shifted.to(x.dtype), mat.shape[0])
    y_prev, y = x, m @ x
    # |T_j(t)| <= (2 max|t| + 1)^j, max|t| = c / e (at λ = 0): rescale before that reaches 1e25
    growth = 2.0 * max(float((c / e).abs().max()), 1.0) + 1.0
    every = max(1, int(math.log(_MAX_GROWTH) / math.log(growth)))
    for j in range(2, degree + 1):
        if j == 2:
            y_prev, y = y, torch.addmm(y_prev, m, y, beta=-1.0, alpha=2.0)
        else:
            y_prev, y = y, y_prev.addmm_(m, y, beta=-1.0, alpha=2.0)
        if j % every == 0:
            # the recurrence is linear in (y_j, y_{j-1}): scaling both alike keeps it exact
            yb = y.view(b, n, -1)
            s = yb.abs().sum(1, keepdim=True).clamp_min(torch.finfo(y.dtype).tiny).reciprocal()
            yb.mul_(s)
            y_prev.view(b, n, -1).mul_(s)
    return y


# pairs are locked once their residual is this fraction of the tolerance: near the float32
# filter's floor (0.06-0.09 tol), so only pairs that cannot get better are frozen
_LOCK_BELOW = 0.12


def _cholesky_qr(y: Tensor) -> Tensor | None:
    """An orthonormal basis of ``span(y)`` :math:`(B, N, p)` by Cholesky QR (to ~eps·cond: enough to
    steer the next filter), or None if the scaled Gram matrix is singular."""
    scale, scaled = _scaled_gram(y)
    chol, info = torch.linalg.cholesky_ex(scaled)
    if bool((info != 0).any()):
        return None
    eye = torch.eye(chol.shape[-1], dtype=chol.dtype, device=chol.device).expand_as(chol)
    inv = torch.linalg.solve_triangular(chol.transpose(1, 2), eye, upper=True)
    return y @ (scale.unsqueeze(2) * inv)


@functools.lru_cache(maxsize=4)
def _start_block(b: int, n: int, p: int, dtype: torch.dtype, seed: int) -> Tensor:
    """The seeded random start block :math:`(B, N, p)` (read-only), kept for calls of one shape."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    return torch.randn(b, n, p, generator=gen, dtype=dtype)


# from this block size per item a CPU solve reorders the nodes first (:func:`_locality_order`)
_REORDER_MIN_BYTES = 256 * 1024


def _block_width(lap: GraphLaplacian, k_e: int) -> int:
    """Columns of the iterated block: ``k_e`` plus oversampling, at most the smallest item's rows."""
    return min(int(lap.mask.sum(1).min()), k_e + max(8, int(_OVERSAMPLE * k_e)))


def _locality_order(lap: GraphLaplacian) -> tuple[GraphLaplacian, Tensor]:
    """``P L Pᵀ`` with every item's nodes in reverse Cuthill-McKee order (scipy), and the order
    :math:`(B, N)` (``u[order] = u'``): neighbours lie close, so the filter's block rows come from
    cache."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    b, n = lap.shape
    mat = lap.matrix
    size = mat.shape[0]
    csr = sp.csr_matrix(
        (mat.values().numpy(), mat.col_indices().numpy(), mat.crow_indices().numpy()), shape=(size, size)
    )
    rcm = reverse_cuthill_mckee(csr, symmetric_mode=True).astype(np.int64)
    perm = rcm[np.argsort(rcm // n, kind="stable")]
    inv = np.empty_like(perm)
    inv[perm] = np.arange(size, dtype=np.int64)
    rows = csr[perm]
    cols = inv[rows.indices]
    matrix = _csr(
        torch.from_numpy(rows.indptr.astype(np.int64)),
        torch.from_numpy(cols),
        torch.from_numpy(rows.data),
        size,
    )
    order = torch.from_numpy(perm.reshape(b, n) - np.arange(b)[:, None] * n)
    inverse = torch.from_numpy(inv.reshape(b, n) - np.arange(b)[:, None] * n)
    k = lap.knn_idx.shape[-1]
    at = order.unsqueeze(-1).expand(b, n, k)
    knn_idx = inverse.gather(1, lap.knn_idx.gather(1, at).reshape(b, n * k)).reshape(b, n, k)
    reordered = GraphLaplacian(
        matrix, lap.diag.gather(1, order), lap.mask.gather(1, order), knn_idx, lap.knn_valid.gather(1, at)
    )
    return reordered, order


def eigs_chebyshev(
    lap: GraphLaplacian,
    k_e: int,
    tol: float,
    max_iter: int,
    degree: int,
    seed: int,
    filter_dtype: torch.dtype | None = None,
) -> tuple[Tensor, Tensor]:
    """``k_e`` smallest eigenpairs by :func:`_subspace_iteration` from a seeded block (on a large
    CPU block in :func:`_locality_order`, the same iteration up to rounding)."""
    b, n = lap.shape
    fd = filter_dtype or lap.diag.dtype
    p = _block_width(lap, k_e)
    start = _start_block(b, n, p, fd, seed).to(lap.diag.device)
    gersh = lap.upper_bound()
    upper = lanczos_upper_bound(lap, seed=seed, gershgorin=gersh)
    big = n * p * torch.empty((), dtype=fd).element_size() >= _REORDER_MIN_BYTES
    if lap.diag.device.type != "cpu" or not big:
        return _subspace_iteration(lap, k_e, tol, max_iter, degree, start, upper, gersh)
    reordered, order = _locality_order(lap)
    start = start.gather(1, order.unsqueeze(-1).expand(b, n, p))
    vals, vecs = _subspace_iteration(reordered, k_e, tol, max_iter, degree, start, upper, gersh)
    return vals, torch.empty_like(vecs).scatter_(1, order.unsqueeze(-1).expand_as(vecs), vecs)


def _subspace_iteration(
    lap: GraphLaplacian,
    k_e: int,
    tol: float,
    max_iter: int,
    degree: int,
    start: Tensor,
    upper: Tensor,
    gersh: Tensor,
) -> tuple[Tensor, Tensor]:
    """Chebyshev-filtered subspace iteration from ``start`` :math:`(B, N, p)` with locking of
    converged pairs; ``upper``, ``gersh``: the Lanczos and Gershgorin bounds of ``λ_max``. Each
    step's reason: docs/speed.md ("LMF at N = 2000")."""
    # the filter may run in float32 (it only steers the block); Rayleigh-Ritz stays in lap's dtype
    b, n = lap.shape
    dtype, dev = lap.diag.dtype, lap.diag.device
    fd = start.dtype
    p = start.shape[-1]
    rows = lap.rows()
    upper, gersh = upper * 1.01, gersh * 1.01
    x = start * lap.mask.unsqueeze(-1)
    # a random block's Ritz values lie mid-spectrum: the first filter damps [cut, λ_max]
    rows_per_item = lap.mask.sum(1).clamp_min(1).to(dtype)
    width_cut = _FIRST_CUT_PER_COLUMN * p / rows_per_item
    cut = upper * width_cut.clamp(_FIRST_CUT, _FIRST_CUT_MAX)
    iters = max(1, max_iter)
    # a cut that follows the block's width is near λ_p: a Cholesky QR replaces the first Ritz step
    keep_cut = iters > 1 and bool((width_cut >= _FIRST_CUT).all())
    # the locked pairs (eigenvectors, eigenvalues); x, theta: the active block
    x_l = torch.zeros(b, n, 0, dtype=dtype, device=dev)
    theta_l = torch.zeros(b, 0, dtype=dtype, device=dev)
    for it in range(iters):
        pa = x.shape[-1]
        y = _chebyshev_filter(lap, rows, x.to(fd).reshape(b * n, pa), degree, cut, upper)
        if it == 0:
            # a second pass of the first filter, re-orthonormalised in between
            q = _cholesky_qr(y.reshape(b, n, pa).to(dtype))
            if q is not None:
                y = _chebyshev_filter(lap, rows, q.to(fd).reshape(b * n, pa), degree, cut, upper)
                q = _cholesky_qr(y.reshape(b, n, pa).to(dtype)) if keep_cut else None
                if q is not None:
                    x = q
                    continue
        y = y.reshape(b, n, pa).to(dtype)
        if x_l.shape[-1]:
            # the filter amplifies what is left of the locked (lowest) directions most: remove it
            y = y - x_l @ (x_l.transpose(1, 2) @ y)
        # a filtered random block is never converged: no residuals in the first round
        check = it > 0 or iters == 1
        theta, basis, lbasis, v = _ritz_coefficients(lap, y)
        if bool((theta[:, -1] > upper).any()):
            # the Lanczos estimate was below λ_max: the safe Gershgorin bound instead
            upper = torch.where(theta[:, -1] > upper, gersh, upper)
        cut = torch.minimum(theta[:, -1], upper * 0.99)  # the next filter's, if there is one
        if not check:
            x = basis @ v
            continue
        # rank of every active pair among all pairs, locked ones included (both are sorted)
        rank = torch.arange(pa, device=dev) + (theta_l.unsqueeze(1) < theta.unsqueeze(2)).sum(2)
        wanted = rank < k_e
        # the wanted pairs are the first columns (θ ascending): only their residuals are formed
        kw = max(1, int(wanted.sum(1).max()))
        wanted = wanted[:, :kw]
        x = basis @ v[..., :kw]
        res = (lbasis @ v[..., :kw] - x * theta[:, :kw].unsqueeze(1)).norm(dim=1)
        rel = res / (tol * upper.reshape(b, 1))
        converged = bool((rel[wanted] <= 1).all())
        if not converged and it == iters - 1:
            warnings.warn(
                f"laplacian eigenpairs: not converged after {iters} iterations "
                f"(relative residual {float(rel[wanted].max()) * tol:.2e} > tol {tol:.0e})",
                RuntimeWarning,
                stacklevel=3,
            )
        if converged or it == iters - 1:
            theta = theta[:, :kw]
            break
        x = torch.cat([x, basis @ v[..., kw:]], 2)
        # lock the wanted pairs at the filter's precision floor in every item
        lock = torch.zeros(pa, dtype=torch.bool, device=dev)
        lock[:kw] = (wanted & (rel <= _LOCK_BELOW)).all(0)
        n_lock = int(lock.sum())
        if n_lock and x_l.shape[-1] + n_lock >= p // 4:  # else not worth the projections
            x_l = torch.cat([x_l, x[..., lock]], 2)
            theta_l = torch.cat([theta_l, theta[:, lock]], 1)
            x, theta = x[..., ~lock], theta[:, ~lock]
    if x_l.shape[-1]:
        theta = torch.cat([theta_l, theta], 1)
        order = theta.argsort(dim=1)[:, :k_e]
        x = torch.cat([x_l, x], 2).gather(2, order.unsqueeze(1).expand(b, n, k_e))
        return theta.gather(1, order), x
    return theta[:, :k_e], x[..., :k_e]
