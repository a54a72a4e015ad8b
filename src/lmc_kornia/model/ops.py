"""Fast operations of the network: 1x1 convolutions as GEMMs and the (masked) norms.

Written here rather than taken from ``torch.nn`` because of measured costs on the CPU:
oneDNN's 1x1 convolution swings 3-5x with N where MKL's batched GEMM is steady
(:func:`pointwise`), torch's instance norm has no mask and its training-mode statistics are a
slow Welford pass (:func:`instance_norm`, :func:`instance_norm_affine`), and masked norms made of
autograd elementwise ops doubled a padded training step (:class:`MaskedBatchNorm`). Each gives
the same numbers as the torch composition it replaces (tests compare them, gradcheck in float64).
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def autocast_enabled(device: torch.device) -> bool:
    """Whether ``torch.autocast`` is on for ``device``'s type (Lightning's ``bf16-mixed``/``16-mixed``)."""
    try:
        return bool(torch.is_autocast_enabled(device.type))
    except (TypeError, RuntimeError):  # torch < 2.4: no device argument
        if device.type == "cpu":
            return bool(torch.is_autocast_cpu_enabled())
        return device.type == "cuda" and bool(torch.is_autocast_enabled())


def full_precision(device: torch.device) -> contextlib.AbstractContextManager:
    """A context with autocast off on ``device`` (a no-op where it is not on).

    Mixed precision (``bf16-mixed``: bfloat16 GEMMs) is for the network's 1x1 convolutions and
    norms; what needs float32 runs in this context on float32 inputs (:func:`widen`): the graph
    and eigenpairs, the CR-Layers' spectral smoothing ``R(η) f − f`` (a difference of nearly
    equal values), the LC-Layers' neighbour differences, the masked norms, the clustering
    softmax, and the losses (the weighted 8-point solve).
    """
    if not autocast_enabled(device):
        return contextlib.nullcontext()
    return torch.autocast(device.type, enabled=False)


def widen(x: Tensor) -> Tensor:
    """``x`` in float32 if it is a 16-bit float (autocast's outputs), else unchanged (float64 stays)."""
    return x.float() if x.dtype in (torch.bfloat16, torch.float16) else x


def pointwise(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """A 1x1 convolution as one batched GEMM: :math:`(B, C_{in}, L) → (B, C_{out}, L)`.

    ``weight`` is a ``Conv1d``/``Conv2d`` kernel of size 1 (``(C_out, C_in, 1[, 1])``). The same
    numbers as ``nn.Conv1d`` up to rounding, but through BLAS: on CPU oneDNN's 1x1 convolution
    runs 3-5x slower than this GEMM for some lengths L (e.g. 2001 or 4000 at 128 channels) and
    1.4x faster for others, which made the network's time swing with N; the GEMM is steady.
    """
    w = weight.reshape(weight.shape[0], -1).expand(x.shape[0], -1, -1)
    if bias is None:
        return torch.bmm(w, x)
    return torch.baddbmm(bias.reshape(1, -1, 1), w, x)


class Conv1x1(nn.Conv1d):
    """``nn.Conv1d(c_in, c_out, 1)`` (same parameters and state dict) run by :func:`pointwise`."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(c_in, c_out, 1)

    def forward(self, x: Tensor) -> Tensor:  # type: ignore[override]
        return pointwise(x, self.weight, self.bias)


class _MaskedInstanceNorm(torch.autograd.Function):
    """Instance norm over the real rows of each item, forward and backward in a few fused passes.

    Written here since torch's instance norm has no mask: composed of elementwise ops with
    autograd, the masked norms made a padded training step twice as slow as an unpadded one
    (measured: 2.4 ms against 1.1 ms forward + backward at (8, 128, 550)).
    ``y = w (x − μ) r`` with ``μ``, ``r = (var + eps)^{-1/2}`` over the rows where ``w = 1``;
    ``dx = r w (g − mean_w(g) − y mean_w(g y))``.
    """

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
    """Training-mode batch norm over the real rows of a ``(B, C, N)`` batch, fused (see above).

    ``y = w (γ x̂ + β)``, ``x̂ = (x − μ) r`` with per-channel statistics over all real rows;
    ``dx = γ r w (g − mean_w(g) − x̂ mean_w(g x̂))``. Returns ``y`` and the batch statistics
    (mean, biased variance) for the running averages.
    """

    @staticmethod
    def forward(ctx, x: Tensor, w: Tensor, weight: Tensor, bias: Tensor, eps: float):  # type: ignore[override]
        cnt = w.sum().clamp_min(1.0)
        mean = torch.bmm(x, w.transpose(1, 2)).sum(0, keepdim=True) / cnt  # (1, C, 1)
        xhat = (x - mean).mul_(w)
        # per (item, channel) over the contiguous last axis, then over items: a strided (0, 2)
        # reduction is several times slower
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
    """Instance norm over the correspondences of each item (no affine).

    ``(x − mean_N) / sqrt(var_N + eps)`` with the biased variance, over real rows only
    (:class:`_MaskedInstanceNorm`), padding rows 0.

    Args:
        x: :math:`(B, C, N)`; mask: :math:`(B, N)` or None.
    """
    if mask is None and x.shape[-1] > 1:
        return F.instance_norm(x, eps=eps)
    with full_precision(x.device):
        x = widen(x)
        w = torch.ones_like(x[:, :1]) if mask is None else mask[:, None, :].to(x.dtype)
        return _MaskedInstanceNorm.apply(x, w, eps)


def _tracing() -> bool:
    """Under ``torch.compile`` or ``torch.export``: the plain ops trace into one program (the
    CPU fast path branches on the batch size)."""
    compiler = torch.compiler
    return bool(compiler.is_compiling() or (hasattr(compiler, "is_exporting") and compiler.is_exporting()))


def instance_norm_affine(x: Tensor, weight: Tensor, bias: Tensor, eps: float) -> Tensor:
    """``weight · IN(x) + bias`` per channel, for an unmasked :math:`(B, C, N)`, ``N > 1``.

    The same numbers as ``F.instance_norm(x, weight=weight, bias=bias, eps=eps)`` up to rounding,
    faster on CPU: the statistics are two plain reductions over the contiguous last axis (the
    mean, then the norm of ``x − mean``: the two-pass variance, no cancellation) and the map is
    one eval-mode ``batch_norm`` pass with them as its "running" statistics. Torch's own
    instance norm runs a training-mode batch norm on a ``(1, B C, N)`` view, whose Welford
    statistics are slow on CPU: 240 µs against 70 µs at ``(1, 128, 2000)`` in isolation, and
    the eval forward of LMCNet (about 50 instance norms) 5-7 % faster. With gradients required,
    and off the CPU (not measured there: cuDNN's fused norm may well be faster), it is
    ``F.instance_norm`` (batch norm has no gradient for its running statistics).

    Args:
        x: :math:`(B, C, N)`; weight, bias: :math:`(C,)`.
    """
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad or bias.requires_grad)
    if needs_grad or x.device.type != "cpu" or _tracing():
        return F.instance_norm(x, weight=weight, bias=bias, eps=eps)
    b, c, n = x.shape
    mean = x.sum(-1) / n
    var = torch.linalg.vector_norm(x - mean.unsqueeze(-1), dim=-1).square_() / n
    if b == 1:
        return F.batch_norm(x, mean[0], var[0], weight, bias, False, 0.0, eps)
    stats = (mean.reshape(-1), var.reshape(-1), weight.repeat(b), bias.repeat(b))
    return F.batch_norm(x.reshape(1, b * c, n), *stats, False, 0.0, eps).reshape(b, c, n)


class MaskedBatchNorm(nn.BatchNorm1d):
    """``BatchNorm1d`` over ``(B, C, N)`` whose training statistics count real rows only.

    Its parameters and buffers are those of ``nn.BatchNorm1d``, so checkpoints load as is.
    In eval mode (running statistics) it is exactly ``BatchNorm1d``.
    """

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
        if mask is None or not self.training or bool(mask.all()):
            return super().forward(x)
        with full_precision(x.device):
            x = widen(x)
            w = mask[:, None, :].to(x.dtype)
            weight = self.weight if self.affine else torch.ones(x.shape[1], dtype=x.dtype, device=x.device)
            bias = self.bias if self.affine else torch.zeros(x.shape[1], dtype=x.dtype, device=x.device)
            y, mean, var = _MaskedBatchNorm.apply(x, w, weight, bias, self.eps)
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                assert self.num_batches_tracked is not None
                self.num_batches_tracked += 1
                mom = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                cnt = w.sum()
                unbiased = var * cnt / (cnt - 1).clamp_min(1.0)
                self.running_mean.lerp_(mean.to(self.running_mean.dtype), mom)
                self.running_var.lerp_(unbiased.to(self.running_var.dtype), mom)
        return y
