"""Smoothing a field on the graph: Proposition 1, truncated (``spectral_smooth``) or exact (``solve_smooth``).

``s = (I + ηL)^{-1} f = U diag(1 / (1 + ηλ)) Uᵀ f``: with the ``k_e`` smallest eigenpairs as the
paper, or by batched conjugate gradients with implicit differentiation (ours).
"""

from __future__ import annotations

import torch
from torch import Tensor

from lmc_kornia.graph.laplacian import GraphLaplacian


def filter_gain(eigvals: Tensor, eta: Tensor | float) -> Tensor:
    """The gain ``1 / (1 + ηλ)`` of Proposition 1 :math:`(B, k)`; ``eta`` a float, 0-d or :math:`(B,)`."""
    eta_t = torch.as_tensor(eta, dtype=eigvals.dtype, device=eigvals.device)
    if eta_t.dim() == 1 and eta_t.numel() > 1 and eta_t.numel() == eigvals.shape[0]:  # no guard on B
        eta_t = eta_t[:, None]
    return 1.0 / (1.0 + eta_t * eigvals)


def spectral_smooth(f: Tensor, eigvals: Tensor, eigvecs: Tensor, eta: Tensor | float) -> Tensor:
    """``s = U diag(1 / (1 + ηλ)) Uᵀ f`` (Proposition 1, truncated) of ``f`` :math:`(B, N, C)` with
    eigenpairs :math:`(B, k)`, :math:`(B, N, k)`; differentiable in ``f`` and ``eta``.

    Example:
        >>> from lmc_kornia.graph import laplacian_eigs
        >>> xs = torch.rand(1, 300, 4, dtype=torch.float64)
        >>> vals, vecs = laplacian_eigs(xs, k_e=32)
        >>> motion = xs[..., 2:] - xs[..., :2]
        >>> smooth = spectral_smooth(motion, vals, vecs, eta=10.0)
        >>> smooth.shape, bool(smooth.norm() < motion.norm())  # a low-pass filter
        (torch.Size([1, 300, 2]), True)
    """
    if f.dim() != 3 or eigvecs.dim() != 3 or eigvals.dim() != 2:
        raise ValueError(
            "spectral_smooth expects f (B, N, C), eigvals (B, k), eigvecs (B, N, k); got "
            f"{tuple(f.shape)}, {tuple(eigvals.shape)}, {tuple(eigvecs.shape)}"
        )
    if eigvecs.shape[:2] != f.shape[:2] or eigvals.shape != (eigvecs.shape[0], eigvecs.shape[2]):
        raise ValueError(
            f"shapes do not agree: f {tuple(f.shape)}, eigvals {tuple(eigvals.shape)}, "
            f"eigvecs {tuple(eigvecs.shape)}"
        )
    g = filter_gain(eigvals, eta)
    coef = eigvecs.transpose(1, 2) @ f
    return eigvecs @ (g.unsqueeze(-1) * coef)


class _SolveFn(torch.autograd.Function):
    """``s = (I + ηL)^{-1} f`` with implicit differentiation in ``f`` and ``η``.

    ``∂/∂f = (I + ηL)^{-1}`` (symmetric) and ``ds/dη = −(I + ηL)^{-1} L s``.
    """

    @staticmethod
    def forward(ctx, f, eta, lap, tol, max_iter):  # type: ignore[override]
        s = _cg(lap, f, eta.detach(), tol, max_iter)
        ctx.save_for_backward(s, eta)
        ctx.lap, ctx.tol, ctx.max_iter = lap, tol, max_iter
        return s

    @staticmethod
    def backward(ctx, grad_s):  # type: ignore[override]
        s, eta = ctx.saved_tensors
        lap = ctx.lap
        grad_f = _cg(lap, grad_s, eta.detach(), ctx.tol, ctx.max_iter)
        grad_eta = None
        if ctx.needs_input_grad[1]:
            ls = lap.matvec(s.to(lap.diag.dtype)).to(s.dtype)
            g = -(grad_f * ls).sum(dim=(1, 2))
            grad_eta = g.sum().reshape(eta.shape) if eta.numel() == 1 else g.reshape(eta.shape)
        return grad_f, grad_eta, None, None, None


def _cg(lap: GraphLaplacian, f: Tensor, eta: Tensor, tol: float, max_iter: int) -> Tensor:
    """Batched conjugate gradients on ``(I + ηL) s = f`` for every column of ``f`` ``(B, N, C)``."""
    dtype = lap.diag.dtype
    eta_b = eta.to(dtype).reshape(-1, 1, 1) if eta.numel() > 1 else eta.to(dtype).reshape(1, 1, 1)
    rhs = f.to(dtype) * lap.mask.unsqueeze(-1)

    def op(v: Tensor) -> Tensor:
        return v + eta_b * lap.matvec(v)

    x = rhs.clone()
    r = rhs - op(x)
    p = r.clone()
    rs = (r * r).sum(1, keepdim=True)
    stop = (tol**2) * (rhs * rhs).sum(1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
    for _ in range(max_iter):
        if bool((rs <= stop).all()):
            break
        ap = op(p)
        denom = (p * ap).sum(1, keepdim=True)
        alpha = torch.where(denom > 0, rs / denom.clamp_min(torch.finfo(dtype).tiny), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        rs_new = (r * r).sum(1, keepdim=True)
        beta = torch.where(rs > 0, rs_new / rs.clamp_min(torch.finfo(dtype).tiny), 0.0)
        p = r + beta * p
        rs = rs_new
    return x.to(f.dtype)


def solve_smooth(
    f: Tensor, lap: GraphLaplacian, eta: Tensor | float, tol: float = 1e-8, max_iter: int = 500
) -> Tensor:
    """``s = (I + ηL)^{-1} f`` :math:`(B, N, C)` by batched conjugate gradients (Proposition 1 with all
    N pairs; ours), differentiable by one more solve; ``eta >= 0``; padding rows 0."""
    if f.dim() != 3 or tuple(f.shape[:2]) != lap.shape:
        raise ValueError(f"f must have shape {lap.shape} + (C,), got {tuple(f.shape)}")
    eta_t = torch.as_tensor(eta, dtype=f.dtype, device=f.device)
    if bool((eta_t.detach() < 0).any()):
        raise ValueError("eta must be >= 0 for the exact solve")
    return _SolveFn.apply(f, eta_t, lap, tol, max_iter)
