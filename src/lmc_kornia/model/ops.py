"""Fast operations of the network: 1x1 convolutions as GEMMs and the (masked) norms.

Written here rather than taken from ``torch.nn`` because of measured costs on the CPU:
oneDNN's 1x1 convolution swings 3-5x with N where MKL's batched GEMM is steady
(:func:`pointwise`), torch's instance norm has no mask and the training-mode statistics of its
batch and instance norms are a slow Welford pass (:func:`instance_norm`,
:func:`instance_norm_affine`, :class:`_BatchNormTrain`: the default training step 1.06x faster),
and masked norms made of autograd elementwise ops doubled a padded training step
(:class:`MaskedBatchNorm`). Each gives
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
        if torch.is_grad_enabled() and x.requires_grad and _raw_moment_norm_ok(x):
            b, c, n = x.shape
            return _BatchNormTrain.apply(x.reshape(1, b * c, n), None, None, eps)[0].reshape(b, c, n)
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


# the raw-moment variance E[x²] − mean² loses ~eps·(1 + mean²/var) of itself to cancellation:
# above this ratio (rare: a channel far from zero mean) the centred two-pass variance instead
_RAW_MOMENT_MAX_RATIO = 100.0


def _raw_moment_norm_ok(x: Tensor) -> bool:
    return (
        x.dim() == 3
        and x.device.type == "cpu"
        and x.dtype in (torch.float32, torch.float64)
        and not _tracing()
    )


class _BatchNormTrain(torch.autograd.Function):
    """Training-mode batch norm of an unmasked :math:`(B, C, N)`, statistics over ``(B, N)``.

    The numbers of ``F.batch_norm(x, None, None, weight, bias, training=True)`` up to rounding,
    with fewer passes over memory on the CPU: torch's training forward takes its statistics in
    a Welford pass that is slow there (~360 µs at ``(8, 128, 400)`` on 2 cores, ~570 µs within
    a training step, against ~13 µs for a sum and ~25 µs for a row norm of the same tensor). Here
    the mean and the biased variance come from the raw moments (a sum and a norm over the
    contiguous last axis; the centred two-pass variance where ``mean² > 100 var``, whose raw form
    would lose digits), the output from one eval-mode ``batch_norm`` pass with them, and the
    backward is torch's ``native_batch_norm_backward``. An instance norm is this on the
    ``(1, B C, N)`` view (:func:`instance_norm`). Returns ``y`` and the batch's mean and biased
    variance :math:`(C,)` (for the running averages). First-order gradients only.
    """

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
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                assert self.num_batches_tracked is not None
                self.num_batches_tracked += 1
                mom = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                unbiased = var * cnt / (cnt - 1).clamp_min(1.0)
                self.running_mean.lerp_(mean.to(self.running_mean.dtype), mom)
                self.running_var.lerp_(unbiased.to(self.running_var.dtype), mom)
        return y
