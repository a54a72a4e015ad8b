"""The network's norms: masked instance norm (ContextNorm), batch norm, and the two fused.

Written here: torch's instance norm has no mask, its training statistics are a slow Welford pass
on the CPU, and no torch op fuses IN → BN. Each equals the torch composition it replaces (tests,
gradcheck in float64); speed-ups: docs/speed.md, "Kernels".
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lmc_kornia.model.ops import full_precision, widen


class _MaskedInstanceNorm(torch.autograd.Function):
    """Instance norm over each item's real rows (``w = 1``): ``y = w (x − μ) r``,
    ``r = (var + eps)^{-1/2}``; ``dx = r w (g − mean_w(g) − y mean_w(g y))``."""

    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, eps: float) -> Tensor:  # type: ignore[override]
        cnt = w.sum(-1, keepdim=True).clamp_min(1.0)  # (B, 1, 1)
        mean = torch.bmm(x, w.transpose(1, 2)) / cnt  # (B, C, 1): a GEMV, no (B, C, N) temporary
        y = (x - mean).mul_(w)
        rstd = torch.linalg.vector_norm(y, dim=-1, keepdim=True).square_().div_(cnt).add_(eps).rsqrt_()
        y.mul_(rstd)
        ctx.save_for_backward(y, rstd, w, cnt)
        return y

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor, None, None]:  # type: ignore[override]
        y, rstd, w, cnt = ctx.saved_tensors
        mean_g = torch.bmm(g, w.transpose(1, 2)) / cnt
        mean_gy = (g * y).sum(-1, keepdim=True) / cnt
        return torch.addcmul(g - mean_g, y, mean_gy, value=-1.0).mul_(w).mul_(rstd), None, None


class _MaskedBatchNorm(torch.autograd.Function):
    """Training batch norm over the real rows: ``y = w (γ x̂ + β)``, ``x̂ = (x − μ) r``;
    ``dx = γ r w (g − mean_w(g) − x̂ mean_w(g x̂))``. Returns ``y``, the mean and biased variance."""

    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, weight: Tensor, bias: Tensor, eps: float):  # type: ignore[override]
        cnt = w.sum().clamp_min(1.0)
        mean = torch.bmm(x, w.transpose(1, 2)).sum(0, keepdim=True) / cnt  # (1, C, 1)
        xhat = (x - mean).mul_(w)
        # over the contiguous last axis first: a strided (0, 2) reduction is several times slower
        var = torch.linalg.vector_norm(xhat, dim=-1, keepdim=True).square_().sum(0, keepdim=True).div_(cnt)
        rstd = (var + eps).rsqrt()
        xhat.mul_(rstd)
        y = (xhat * weight.view(1, -1, 1)).addcmul_(bias.view(1, -1, 1), w)
        ctx.save_for_backward(xhat, w, rstd, weight, cnt)
        ctx.mark_non_differentiable(mean, var)
        return y, mean.reshape(-1), var.reshape(-1)

    @staticmethod
    def backward(ctx, g: Tensor, *_: Tensor):  # type: ignore[override]
        xhat, w, rstd, weight, cnt = ctx.saved_tensors
        sum_g = torch.bmm(g, w.transpose(1, 2)).sum(0, keepdim=True)  # over real rows only
        sum_gx = (g * xhat).sum(-1, keepdim=True).sum(0, keepdim=True)  # x̂ is 0 on padding rows
        dx = torch.addcmul(g - sum_g / cnt, xhat, sum_gx / cnt, value=-1.0).mul_(w)
        dx.mul_(weight.view(1, -1, 1) * rstd)
        return dx, None, sum_gx.reshape(-1), sum_g.reshape(-1), None


def instance_norm(x: Tensor, mask: Tensor | None, eps: float) -> Tensor:
    """``(x − mean_N) / sqrt(var_N + eps)`` of :math:`(B, C, N)` over the real rows of ``mask``
    :math:`(B, N)` (or all), biased variance, no affine; padding rows 0."""
    if mask is None and x.shape[-1] > 1:
        if torch.is_grad_enabled() and x.requires_grad and _raw_moment_norm_ok(x):
            b, c, n = x.shape
            return _BatchNormTrain.apply(x.reshape(1, b * c, n), None, None, eps)[0].reshape(b, c, n)
        return F.instance_norm(x, eps=eps)
    with full_precision(x.device):
        x = widen(x)
        w = torch.ones_like(x[:, :1]) if mask is None else mask[:, None, :].to(x.dtype)
        return _MaskedInstanceNorm.apply(x, w, eps)


def _tracing() -> bool:
    """Under ``torch.compile``/``torch.export``, where the plain ops trace into one program."""
    compiler = torch.compiler
    return bool(compiler.is_compiling() or (hasattr(compiler, "is_exporting") and compiler.is_exporting()))


# above this mean² / var the raw-moment variance E[x²] − mean² loses digits: two-pass instead
_RAW_MOMENT_MAX_RATIO = 100.0


def _raw_moment_norm_ok(x: Tensor) -> bool:
    return (
        x.dim() == 3
        and x.device.type == "cpu"
        and x.dtype in (torch.float32, torch.float64)
        and not _tracing()
    )


class _BatchNormTrain(torch.autograd.Function):
    """``F.batch_norm(x, training=True)`` of an unmasked :math:`(B, C, N)` with raw-moment statistics
    (no Welford pass), one eval-mode pass and torch's backward. Returns ``y``, mean, biased var
    :math:`(C,)`; an instance norm is this on the ``(1, B C, N)`` view. First-order gradients."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor | None, bias: Tensor | None, eps: float):  # type: ignore[override]
        b, _, n = x.shape
        cnt = b * n
        mean = x.sum(-1).sum(0).div_(cnt)
        var = torch.linalg.vector_norm(x, dim=-1).square_().sum(0).div_(cnt).sub_(mean.square())
        if bool((mean.square() > _RAW_MOMENT_MAX_RATIO * var).any()):
            var = torch.linalg.vector_norm(x - mean[:, None], dim=-1).square_().sum(0).div_(cnt)
        y = F.batch_norm(x, mean, var, weight, bias, eps=eps)
        ctx.save_for_backward(x, weight, mean, (var + eps).rsqrt_())
        ctx.eps = eps
        ctx.mark_non_differentiable(mean, var)
        return y, mean, var

    @staticmethod
    def backward(ctx, g: Tensor, *_: Tensor):  # type: ignore[override]
        x, weight, mean, invstd = ctx.saved_tensors
        need = ctx.needs_input_grad
        dx, dw, db = torch.ops.aten.native_batch_norm_backward(
            g, x, weight, None, None, mean, invstd, True, ctx.eps, [need[0], need[1], need[2]]
        )
        return dx, dw, db, None


class _InstanceBatchNormTrain(torch.autograd.Function):
    """``BN(IN(x))`` in training mode, unmasked :math:`(B, C, N)`: one set of statistics, one pass.

    ``x̂ = (x − μ) r`` has mean 0 and variance ``q = v r²``, so the BN sees ``σ² = mean_B(q)``:
    ``y = γ s r (x − μ) + β``, ``s = (σ² + ε_BN)^{-1/2}``. Backward with ``w = γ s``,
    ``G1 = Σ_N g``, ``G2 = Σ_N g x̂``, ``P = Σ_B G2 / (B N)``:
    ``dx = w r (g − G1/N − x̂ (G2/N + s² P (1 − q)))``, ``dγ = s Σ_B G2``, ``dβ = Σ_B G1``.
    Returns ``y`` and ``σ²`` :math:`(C,)`. First-order gradients only.
    """

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor | None, bias: Tensor | None, in_eps: float, bn_eps: float):  # type: ignore[override]
        b, c, n = x.shape
        mean = x.sum(-1).div_(n)
        var = torch.linalg.vector_norm(x, dim=-1).square_().div_(n).sub_(mean.square())
        if bool((mean.square() > _RAW_MOMENT_MAX_RATIO * var).any()):
            var = torch.linalg.vector_norm(x - mean.unsqueeze(-1), dim=-1).square_().div_(n)
        rstd = (var + in_eps).rsqrt()
        q = var * rstd.square()
        bvar = q.mean(0)
        s = (bvar + bn_eps).rsqrt()
        scale = s if weight is None else weight * s
        shift = None if bias is None else bias.expand(b, c).reshape(-1)
        flat = x.reshape(1, b * c, n)
        rows = scale.expand(b, c).reshape(-1)
        y = F.batch_norm(flat, mean.reshape(-1), var.reshape(-1), rows, shift, False, 0.0, in_eps)
        ctx.save_for_backward(x, weight, mean, rstd, q, s)
        ctx.in_eps = in_eps
        ctx.mark_non_differentiable(bvar)
        # not a view for autograd, so that the unit's ReLU may run in place on it
        return torch.ops.aten._unsafe_view(y, (b, c, n)), bvar

    @staticmethod
    def backward(ctx, g: Tensor, *_: Tensor):  # type: ignore[override]
        x, weight, mean, rstd, q, s = ctx.saved_tensors
        b, c, n = x.shape
        w = s if weight is None else weight * s
        dx, g2, g1 = torch.ops.aten.native_batch_norm_backward(
            g.reshape(1, b * c, n),
            x.reshape(1, b * c, n),
            w.expand(b, c).reshape(-1),
            None,
            None,
            mean.reshape(-1),
            rstd.reshape(-1),
            True,
            ctx.in_eps,
            [True, True, True],
        )
        g2, g1 = g2.reshape(b, c), g1.reshape(b, c)
        # the batch norm's dependence on every row's variance: −w r² s² P (1 − q) (x − μ)
        e = (w * s.square() * g2.sum(0) / (b * n)) * rstd.square() * (q - 1)
        dx = dx.reshape(b, c, n).addcmul_(x, e.unsqueeze(-1)).sub_((e * mean).unsqueeze(-1))
        need = ctx.needs_input_grad
        dweight = s * g2.sum(0) if need[1] else None
        dbias = g1.sum(0) if need[2] else None
        return dx, dweight, dbias, None, None


class _MaskedInstanceBatchNorm(torch.autograd.Function):
    """:class:`_InstanceBatchNormTrain` over each item's ``n_b`` real rows (weights ``w``):
    ``σ² = Σ_B n_b q / Σ_B n_b``, ``y = w (γ s x̂ + β)``; with ``G1 = Σ_N w g``, ``G2 = Σ_N g x̂``,
    ``P = Σ_B G2 / Σ_B n_b``: ``dx = w r γ s (g − G1/n_b − x̂ (G2/n_b + s² P (1 − q)))``."""

    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, weight: Tensor, bias: Tensor, in_eps: float, bn_eps: float):  # type: ignore[override]
        cnt = w.sum(-1, keepdim=True).clamp_min(1.0)  # (B, 1, 1)
        mean = torch.bmm(x, w.transpose(1, 2)) / cnt  # (B, C, 1)
        xhat = (x - mean).mul_(w)
        var = torch.linalg.vector_norm(xhat, dim=-1, keepdim=True).square_().div_(cnt)
        rstd = (var + in_eps).rsqrt_()
        xhat.mul_(rstd)
        q = var * rstd.square()
        rows = w.sum(-1, keepdim=True)  # (B, 1, 1): 0 for an item without real rows
        total = rows.sum().clamp_min(1.0)
        bvar = (q * rows).sum(0, keepdim=True).div_(total)  # (1, C, 1)
        s = (bvar + bn_eps).rsqrt()
        y = torch.addcmul(bias.view(1, -1, 1) * w, xhat, weight.view(1, -1, 1) * s)
        ctx.save_for_backward(xhat, w, cnt, rstd, q, s, weight, total)
        ctx.mark_non_differentiable(bvar)
        return y, bvar.reshape(-1)

    @staticmethod
    def backward(ctx, g: Tensor, *_: Tensor):  # type: ignore[override]
        xhat, w, cnt, rstd, q, s, weight, total = ctx.saved_tensors
        g1 = torch.bmm(g, w.transpose(1, 2))  # (B, C, 1): over real rows only
        g2 = (g * xhat).sum(-1, keepdim=True)  # x̂ is 0 on padding rows
        p = g2.sum(0, keepdim=True) / total
        k = g2 / cnt + s.square() * p * (1 - q)
        dx = torch.addcmul(g - g1 / cnt, xhat, k, value=-1.0).mul_(w).mul_(weight.view(1, -1, 1) * s * rstd)
        need = ctx.needs_input_grad
        dweight = (s * g2.sum(0, keepdim=True)).reshape(-1) if need[2] else None
        dbias = g1.sum(0).reshape(-1) if need[3] else None
        return dx, None, dweight, dbias, None, None


def instance_batch_norm(x: Tensor, bn: MaskedBatchNorm, in_eps: float, mask: Tensor | None = None) -> Tensor:
    """``bn(instance_norm(x, mask), mask)`` for :math:`(B, C, N)`, fused where it can be; ``bn``'s
    running statistics move as ``BatchNorm1d``'s would."""
    if mask is not None and not bool(mask.all()):
        if not (bn.training and bn.affine and x.shape[-1] > 1):
            return bn(instance_norm(x, mask, in_eps), mask)
        with full_precision(x.device):
            x = widen(x)
            w = mask[:, None, :].to(x.dtype)
            y, bvar = _MaskedInstanceBatchNorm.apply(x, w, bn.weight, bn.bias, in_eps, bn.eps)
        bn.update_running(torch.zeros_like(bvar), bvar, w.sum())
        return y
    if not (bn.training and x.shape[-1] > 1 and _raw_moment_norm_ok(x)):
        return bn(instance_norm(x, None, in_eps))
    b, _, n = x.shape
    y, bvar = _InstanceBatchNormTrain.apply(x, bn.weight, bn.bias, in_eps, bn.eps)
    bn.update_running(torch.zeros_like(bvar), bvar, float(b * n))
    return y


def instance_norm_affine(x: Tensor, weight: Tensor, bias: Tensor, eps: float) -> Tensor:
    """``F.instance_norm(x, weight, bias)`` of an unmasked :math:`(B, C, N)` (weight, bias
    :math:`(C,)`): on the CPU without gradients, two-pass statistics and one eval-mode pass."""
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad or bias.requires_grad)
    if needs_grad or x.device.type != "cpu" or _tracing():
        return F.instance_norm(x, weight=weight, bias=bias, eps=eps)
    b, c, n = x.shape
    mean = x.sum(-1) / n
    var = torch.linalg.vector_norm(x - mean.unsqueeze(-1), dim=-1).square_() / n
    if b == 1:
        return F.batch_norm(x, mean[0], var[0], weight, bias, False, 0.0, eps)
    rows = (weight.expand(b, c).reshape(-1), bias.expand(b, c).reshape(-1))
    stats = (mean.reshape(-1), var.reshape(-1), *rows)
    return F.batch_norm(x.reshape(1, b * c, n), *stats, False, 0.0, eps).reshape(b, c, n)


class MaskedBatchNorm(nn.BatchNorm1d):
    """``BatchNorm1d`` over ``(B, C, N)`` whose training statistics count real rows only (same
    parameters and buffers; in eval mode exactly ``BatchNorm1d``)."""

    def eval_affine(self) -> tuple[Tensor, Tensor]:
        """The eval-mode map ``BN(x) = scale · x + shift`` per channel, from the running statistics."""
        assert self.running_mean is not None and self.running_var is not None
        scale = torch.rsqrt(self.running_var + self.eps)
        if self.weight is not None:
            scale = self.weight * scale
        shift = -self.running_mean * scale
        if self.bias is not None:
            shift = self.bias + shift
        return scale, shift

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:  # type: ignore[override]
        if not self.training:
            return super().forward(x)
        if mask is None or bool(mask.all()):
            if not _raw_moment_norm_ok(x):
                return super().forward(x)
            y, mean, var = _BatchNormTrain.apply(x, self.weight, self.bias, self.eps)
            cnt = torch.tensor(float(x.shape[0] * x.shape[2]), dtype=var.dtype)
        else:
            with full_precision(x.device):
                x = widen(x)
                w = mask[:, None, :].to(x.dtype)
                ones = torch.ones(x.shape[1], dtype=x.dtype, device=x.device)
                weight = self.weight if self.affine else ones
                bias = self.bias if self.affine else torch.zeros_like(ones)
                y, mean, var = _MaskedBatchNorm.apply(x, w, weight, bias, self.eps)
            cnt = w.sum()
        self.update_running(mean, var, cnt)
        return y

    def update_running(self, mean: Tensor, var: Tensor, cnt: Tensor | float) -> None:
        """Move the running statistics towards a batch's ``mean`` and biased ``var`` over ``cnt``
        rows, as ``BatchNorm1d`` does."""
        if not (self.track_running_stats and self.running_mean is not None and self.running_var is not None):
            return
        with torch.no_grad():
            assert self.num_batches_tracked is not None
            self.num_batches_tracked += 1
            mom = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
            cnt = torch.as_tensor(cnt, dtype=var.dtype)
            unbiased = var * cnt / (cnt - 1).clamp_min(1.0)
            self.running_mean.lerp_(mean.to(self.running_mean.dtype), mom)
            self.running_var.lerp_(unbiased.to(self.running_var.dtype), mom)
