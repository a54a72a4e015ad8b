"""The smallest eigenpairs of many sparse Laplacians at once: Chebyshev-filtered subspace iteration.

No library computes them for a batch of sparse matrices on CPU and CUDA, so this module
implements a batched Chebyshev-filtered subspace iteration (Zhou, Saad, Tiago & Chelikowsky,
J. Comput. Phys. 2006) on the block-diagonal CSR Laplacian: its cost is linear in N (sparse
products with an ``N x p`` block), unlike a dense ``eigh``. What makes it fast: a 10-step
Lanczos estimate of ``λ_max`` (Gershgorin overestimates it by ~50 %, which would widen the damped
interval), one fused sparse ``addmm`` per polynomial degree on a CSR matrix with int32 indices
and its diagonal stored, the filter in float32 and rescaled only as often as its growth requires,
a first round that filters the random block twice at a cut that follows the block's width (and,
where it does, ends in a Cholesky QR instead of a Rayleigh-Ritz step), a Rayleigh-Ritz step that
whitens the block with its Gram matrix's Cholesky factor instead of a QR and forms only the Ritz
vectors it needs, locking of converged pairs, and on the CPU, for large blocks, the nodes in
reverse Cuthill-McKee order (the filter's sparse products then read their block from cache).
Small graphs (a few hundred nodes) take the dense ``torch.linalg.eigh`` path, which is then
faster.
``scipy.sparse.linalg.eigsh`` (the reference's way) is available as ``method="scipy"`` for
comparison; see ``benchmarks/`` for the measurements.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from lmc_kornia.graph.laplacian import GraphLaplacian, LaplacianKind, _csr, graph_laplacian, solver_dtype

EigMethod = Literal["auto", "chebyshev", "dense", "scipy"]

# the first filter damps [cut, λ_max], cut = max(0.1, 1.5 p / n) λ_max for a block of p columns
# on n nodes: the p-th eigenvalue of these kNN graphs lies near (1.5-2) p / n λ_max (e.g. 0.13-0.19
# λ_max for p = 192 of n = 2000 on real pairs), and a cut below the wanted pairs damps them too:
# 0.1 λ_max made k_e = 128 at N = 2000 take 3-5 Rayleigh-Ritz rounds, 1.5 p / n (with the first
# round's two filter passes) takes 2
_FIRST_CUT = 0.1
_FIRST_CUT_PER_COLUMN = 1.5
_FIRST_CUT_MAX = 0.5
# extra block columns beyond k_e: a wider gap to the cut speeds convergence up
_OVERSAMPLE = 0.5

# the filter's iterates may grow by this factor between two rescalings (float32 holds 3e38)
_MAX_GROWTH = 1e25

# Rayleigh-Ritz whitens the block with its Gram matrix when that is well conditioned: by its
# Cholesky factor when the factor's pivots show cond >= 1 / min(R_ii)² is at most 1e6, else by
# its eigenpairs when cond <= 1e8 (the Ritz vectors are orthonormal to ~eps·cond(Gram))
_CHOL_MAX_COND = 1e6
_GRAM_MAX_COND = 1e8


def _scaled_gram(y: Tensor) -> tuple[Tensor, Tensor]:
    """``D`` :math:`(B, p)` and the Jacobi-scaled Gram matrix ``S' = D yᵀy D`` :math:`(B, p, p)` of a
    block :math:`(B, N, p)`, with ``D`` the inverse column norms (``S'`` has a unit diagonal): the
    filter leaves columns of very different norms, and equilibrating them takes ``cond(yᵀy)``
    down to (near) its optimum."""
    gram = y.transpose(1, 2) @ y
    scale = torch.diagonal(gram, dim1=1, dim2=2).clamp_min(torch.finfo(y.dtype).tiny).rsqrt()
    return scale, gram * scale.unsqueeze(1) * scale.unsqueeze(2)


def _ritz_coefficients(lap: GraphLaplacian, y: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Rayleigh-Ritz of ``L`` on ``span(y)`` for a block :math:`(B, N, p)`, in factored form.

    Returns ``(θ, Y, LY, V)``: Ritz values :math:`(B, p)` ascending, a basis ``Y`` of the span and
    ``LY`` (both :math:`(B, N, p)`) and coefficients ``V`` :math:`(B, p, p)`, so the Ritz vectors
    are ``X = Y V`` (orthonormal) and ``LX = LY V``. Factored, because a caller often needs only
    some of the columns (the wanted pairs of a round that converges): each of the two products
    is an ``N x p x p`` GEMM (0.9 ms at 2000 x 192 in float32, of a 6-8 ms step). The projection
    ``Wᵀ yᵀ L y W`` uses a whitening ``W`` of ``S = yᵀy`` (no ``N x p`` factorisation), with ``D``
    the inverse column norms and ``S' = D S D``: ``W = D R^{-T}`` from the Cholesky factor
    ``S' = R Rᵀ`` where its pivots show the block well conditioned (``1 / min R_ii² <= 1e6``:
    every round but the first, from a random block), else ``W = D V Λ^{-1/2}`` from
    ``S' = V Λ Vᵀ`` where ``cond(S') <= 1e8``. The Cholesky factor costs a fifteenth of that
    ``eigh`` (0.1 against 1.4 ms at p = 192). A block too ill-conditioned for both takes a
    Householder QR first (``Y`` is then that ``Q``). That happens when p is large next to N:
    e.g. once per solve of a training batch of 8 x 250 matches at k_e = 32, never at 400 or
    600, nor in LMF at N = 2000.
    """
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
    """Upper estimate of the largest eigenvalue of every item, :math:`(B,)`.

    ``steps`` Lanczos steps from a random start; the estimate is the largest Ritz value plus its
    residual norm (Zhou, Saad et al. 2006, Sec. 4), capped by the Gershgorin bound. It is
    typically within a few percent of ``λ_max`` where Gershgorin overestimates by ~50 %, which
    narrows the interval the Chebyshev filter must damp. ``gershgorin``: ``lap.upper_bound()``
    when the caller has it already.
    """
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
    # the largest Ritz value plus its residual norm |β_k s_k|: a bound that holds unless the
    # start vector missed the top eigenvector; _eigs_chebyshev checks for that and falls back
    return torch.minimum(theta[:, -1] + betas[-1] * s[:, -1, -1].abs(), gersh)


def _chebyshev_filter(
    lap: GraphLaplacian, rows: Tensor, x: Tensor, degree: int, cut: Tensor, upper: Tensor
) -> Tensor:
    """Chebyshev filter ``T_m(M) x``, ``M = (L − cI)/e`` mapping ``[cut, upper]`` to ``[−1, 1]``.

    ``x``: :math:`(B N, p)`; ``cut``/``upper``: :math:`(B,)`; ``rows``: row of every stored
    entry of ``lap.matrix``. ``T_m`` stays within ±1 on the damped interval and grows like
    ``cosh(m · acosh|t|)`` below it, so the wanted low end is amplified. ``M`` is formed once
    (its diagonal is stored), then every degree is one fused sparse ``addmm``:
    ``y_{j+1} = 2 M y_j − y_{j−1}``. A column grows by up to ``2|t| + 1`` per degree, with
    ``|t| <= 199`` once the cut nears ``0.99 λ_max`` (as it does for small items), so before
    the largest item could have grown by 1e25 both iterates are divided by the 1-norms of the
    columns of each item: without that a float32 filter of degree 24 overflowed to inf/NaN on
    real training batches. That is every 9 degrees at ``|t| = 199`` and never within 12 degrees
    at ``|t| = 1.3`` (LMF's later rounds): each rescaling is a pass over the block, 10 % of LMF
    when it was every 4 degrees. Per column, not per item, since the columns' growth can differ
    by more than float32's range; 1-norms, not maxima, since torch's column ``amax`` of a row-major
    ``(N, 48)`` block is a slow strided reduction (5x a column sum, 13 % of the filter).
    """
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
        # from the third degree on, y_{j-1}'s buffer is ours: overwrite it (no copy, no allocation)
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


# pairs are locked once their residual is this fraction of the tolerance: a float32 filter
# leaves residuals of ~0.06-0.09 tol (at tol = 1e-6), its floor, so only pairs that cannot get
# better are frozen. Locking at the tolerance itself froze pairs 10x less accurate than those
# of the last round: the reference logits with on-the-fly eigenpairs then moved by 2e-3
_LOCK_BELOW = 0.12


def _cholesky_qr(y: Tensor) -> Tensor | None:
    """An orthonormal basis of ``span(y)`` :math:`(B, N, p)` by Cholesky QR, or None if the
    (Jacobi-scaled) Gram matrix is numerically singular. Orthonormal to ~eps·cond(yᵀy): enough
    to steer the next filter, not for Ritz vectors. ``Q = y D R^{-T}`` is formed by inverting the
    ``p x p`` factor and one GEMM: the ``N x p`` triangular solve ran at two thirds of a GEMM's
    speed (1.47 against 0.92 ms at 2000 x 192, float32)."""
    scale, scaled = _scaled_gram(y)
    chol, info = torch.linalg.cholesky_ex(scaled)
    if bool((info != 0).any()):
        return None
    eye = torch.eye(chol.shape[-1], dtype=chol.dtype, device=chol.device).expand_as(chol)
    inv = torch.linalg.solve_triangular(chol.transpose(1, 2), eye, upper=True)
    return y @ (scale.unsqueeze(2) * inv)


@functools.lru_cache(maxsize=4)
def _start_block(b: int, n: int, p: int, dtype: torch.dtype, seed: int) -> Tensor:
    """The seeded random start block :math:`(B, N, p)` (read-only), kept for the next call.

    Drawing it took 1.3 ms of a 2000-match LMF call (k_e = 128); calls of one shape (a
    matcher's fixed number of matches) draw it once.
    """
    gen = torch.Generator(device="cpu").manual_seed(seed)
    return torch.randn(b, n, p, generator=gen, dtype=dtype)


# a CPU solve whose filter block holds at least this many bytes per item first reorders the
# nodes (reverse Cuthill-McKee, :func:`_locality_order`); below it the block stays in cache anyway
_REORDER_MIN_BYTES = 256 * 1024


def _block_width(lap: GraphLaplacian, k_e: int) -> int:
    """Columns of the iterated block: ``k_e`` plus oversampling, at most the smallest item's rows."""
    return min(int(lap.mask.sum(1).min()), k_e + max(8, int(_OVERSAMPLE * k_e)))


def _locality_order(lap: GraphLaplacian) -> tuple[GraphLaplacian, Tensor]:
    """``L`` with every item's nodes in reverse Cuthill-McKee order, and that order :math:`(B, N)`.

    Row ``i`` of item ``b`` of the returned operator is row ``order[b, i]`` of ``lap`` (``P L Pᵀ``,
    the same spectrum; eigenvectors map back by ``u[order] = u'``). The matches of a pair come in
    the matcher's order, so a node's graph neighbours lie anywhere in ``[0, N)`` (a mean
    ``|i − j|`` of ~450 over the stored entries of real 2000-match pairs): every degree of the
    filter gathers rows of the ``N x p`` block from all over it, a block of 1.5 MB at
    ``p = 192`` that does not stay in a core's cache. In RCM order the neighbours of a row lie
    within ~100 rows of it. Measured on real 2000-match pairs (float32, 192 columns): one
    degree 0.28-0.39 against 0.56-0.61 ms; with the ordering's cost (~0.5 ms) included, the
    k_e = 128 eigen-solve of LMF 1.16x and the network's k_e = 32 one 1.05x faster, both 1.35x
    at N = 8000 (docs/speed.md). Blocks that stay in cache gain nothing (``_REORDER_MIN_BYTES``:
    1000 rows at k_e = 32, or a training batch's 8 x 200-600).
    scipy's ``reverse_cuthill_mckee`` orders the whole block-diagonal matrix (one component or
    more per item), and a stable sort by item keeps every item's rows in their block. The
    reordered matrix's columns are relabelled, not re-sorted within rows (MKL does not need them
    sorted; sorting cost 0.4 ms and gained nothing).
    """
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


def _eigs_chebyshev(
    lap: GraphLaplacian,
    k_e: int,
    tol: float,
    max_iter: int,
    degree: int,
    seed: int,
    filter_dtype: torch.dtype | None = None,
) -> tuple[Tensor, Tensor]:
    """:func:`_subspace_iteration` from the seeded start block, on CPU in a locality order of the
    nodes where the block is large (:func:`_locality_order`; the start block's rows are reordered
    alike, so both orders run the same iteration up to rounding)."""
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
    """Chebyshev-filtered subspace iteration with locking of converged pairs.

    ``start``: the random block :math:`(B, N, p)` in the filter's dtype; ``upper``, ``gersh``
    :math:`(B,)`: the Lanczos estimate and the Gershgorin bound of ``λ_max``.

    Every round filters the active block, projects out the locked eigenvectors and runs
    Rayleigh-Ritz on what is left. A column of the active block is locked (hard locking: kept
    as it is, no longer filtered) when, in every item, it is one of the ``k_e`` wanted pairs
    and its residual is below ``_LOCK_BELOW`` times the tolerance. A last round that only
    fixes a few pairs then filters the rest: e.g. 20-30 of 48 columns at N = 2000, k_e = 32.
    The first round filters the random start block twice, with a Cholesky QR in between and
    its cut at ``max(0.1, 1.5 p / n) λ_max``: LMF (k_e = 128, N = 2000) then needs two rounds
    instead of three to five, and training batches' eigenpairs (k_e = 32, 8 x 200-600)
    come out more accurate (projector error 9e-8 against 1.1e-6) in less time. Where that cut
    follows the block's width (``1.5 p / n >= 0.1`` in every item) the first round ends in a
    second Cholesky QR, not a Rayleigh-Ritz step, and the next filter keeps the cut: LMF's
    solve then takes one Rayleigh-Ritz step, and a training batch's none but the last (the
    first one often took the Householder QR path there). A round that checks convergence
    forms the Ritz vectors and residuals of the wanted pairs only, the other Ritz vectors only
    if another round follows.
    """
    # the polynomial filter only has to point the block at the wanted subspace, so it may run
    # in float32 (2x cheaper sparse products); Rayleigh-Ritz and the residuals stay in lap's dtype
    # (a float32 Rayleigh-Ritz, tried for the rounds that only steer the block, squares cond(y)
    # in its Gram matrix: k_e = 128 then needed a round more)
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
    # where the first cut follows the block's width in every item (not its floor), it is
    # already near λ_p, and the first round's Rayleigh-Ritz step would only rotate the block and
    # set a similar cut: a Cholesky QR stands in for it (LMF at N = 2000, training batches).
    # Where the floor sets the cut (p small next to N: the network's k_e = 32 at N = 2000), it
    # lies far above λ_p, and the Ritz values' cut saves a round
    keep_cut = iters > 1 and bool((width_cut >= _FIRST_CUT).all())
    # the locked pairs (eigenvectors, eigenvalues); x, theta: the active block
    x_l = torch.zeros(b, n, 0, dtype=dtype, device=dev)
    theta_l = torch.zeros(b, 0, dtype=dtype, device=dev)
    for it in range(iters):
        pa = x.shape[-1]
        y = _chebyshev_filter(lap, rows, x.to(fd).reshape(b * n, pa), degree, cut, upper)
        if it == 0:
            # from a random block, a second pass of the first filter (re-orthonormalised in
            # between, the polynomial's growth would squeeze the block's low end together)
            # instead of a Rayleigh-Ritz step: the first round's Ritz values set a poor cut for
            # the second filter (often above λ_p), and the first cut is already near λ_p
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
        # a filtered random block is never converged (relative residuals ~1e-3): the first
        # round's residuals are not computed unless it is the only one
        check = it > 0 or iters == 1
        theta, basis, lbasis, v = _ritz_coefficients(lap, y)
        if bool((theta[:, -1] > upper).any()):
            # the Lanczos estimate was below λ_max (a start vector nearly orthogonal to its
            # eigenvector): fall back to the safe Gershgorin bound
            upper = torch.where(theta[:, -1] > upper, gersh, upper)
        cut = torch.minimum(theta[:, -1], upper * 0.99)  # the next filter's, if there is one
        if not check:
            x = basis @ v
            continue
        # rank of every active pair among all pairs, locked ones included (both are sorted)
        rank = torch.arange(pa, device=dev) + (theta_l.unsqueeze(1) < theta.unsqueeze(2)).sum(2)
        wanted = rank < k_e
        # the wanted pairs are the first columns of every item (θ ascending): only their Ritz
        # vectors and residuals are formed first, the others only if there is a next round
        # (and their residuals never: they are not locked)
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
        # lock the wanted pairs at the filter's precision floor in every item; pairs only just
        # below the tolerance keep improving, as without locking (only the first kw can be wanted)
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

    Items with fewer than ``k_e`` real rows get as many pairs as they have rows; the
    missing columns are zero vectors with eigenvalue 0, so they add nothing to
    ``U g(λ) Uᵀ``. Padding rows of every eigenvector are 0.

    Args:
        lap: the batch of Laplacians (:func:`graph_laplacian`).
        k_e: number of eigenpairs.
        method: ``"chebyshev"`` (batched subspace iteration, linear in N), ``"dense"``
            (``eigh``), ``"scipy"`` (``eigsh(which='SA')`` per item, the reference's way) or
            ``"auto"``: dense for items with at most ``dense_below`` real rows, else Chebyshev.
        dense_below: None picks it by the batch: the dense path solves item by item (cost
            ``~B n³``), the Chebyshev path all items at once, so the crossover falls with the batch
            size (measured on 2 CPU cores, k_e = 32: one item 5.1 vs 7.2 ms at n = 300 and 9.6 vs
            6.7 ms at n = 400; eight items 52 vs 36 ms at 300 and 25 vs 26 ms at 200): 350 for
            one item, 200 for more.
        tol: residual ``‖Lu − λu‖ <= tol·λ_max`` for every kept pair (Chebyshev only).
        max_iter, degree: filter + Rayleigh-Ritz rounds (at least 1) and polynomial degree of the
            Chebyshev filter.
        filter_dtype: dtype of the filter's sparse products (float32: twice as fast; the
            Rayleigh-Ritz steps and the residual test stay in ``lap``'s dtype). None: ``lap``'s.
        seed: seed of the random start block, so results are deterministic.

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
        w, v = _eigs_chebyshev(sub, kk, tol, max_iter, degree, seed, filter_dtype)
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

    Builds the graph of :func:`graph_laplacian` and solves in float64 on ``xs``'s device
    (no gradient flows through the eigendecomposition, as in the reference).

    Args:
        xs: :math:`(B, N, 4)` correspondences ``(x0, y0, x1, y1)``, normalised coordinates.
        k_e: number of eigenpairs (32 in the network, 128 for LMF in the paper).
        knn, sigma, min_weight, laplacian: the graph (see :func:`graph_laplacian`).
        mask: :math:`(B, N)` real rows of a padded batch.
        method: see :func:`laplacian_eigenpairs`.

    Returns:
        ``eigvals`` :math:`(B, k_e)` and ``eigvecs`` :math:`(B, N, k_e)` in ``xs.dtype``; an
        item with ``n < k_e`` real rows has zero columns beyond its ``n`` pairs.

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
