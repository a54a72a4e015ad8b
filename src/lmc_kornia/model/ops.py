"""Fast operations of the network: 1x1 convolutions as GEMMs and the mixed-precision guards.

Written here rather than taken from ``torch.nn``: oneDNN's 1x1 convolution swings 3-5x with N on
the CPU where a batched GEMM is steady (:func:`pointwise`). The norms are in
:mod:`~lmc_kornia.model.norms`.
"""

from __future__ import annotations

import contextlib

import torch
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
    numbers as ``nn.Conv1d`` up to rounding, through BLAS (steady in L, unlike oneDNN's).
    """
    w = weight.reshape(weight.shape[0], -1).expand(x.shape[0], -1, -1)
    if bias is None:
        return torch.bmm(w, x)
    return torch.baddbmm(bias.reshape(1, -1, 1), w, x)


class Conv1x1(nn.Conv1d):
    """``nn.Conv1d(c_in, c_out, 1)`` (same parameters and state dict) run by :func:`pointwise`.

    ``bias_cancels``: what consumes the output removes every channel's constant over the N
    correspondences (an instance norm, or a softmax over N), so the bias has no effect on
    anything downstream and its gradient is exactly 0. It is then not added and frozen, as the
    LC-Layer's bottleneck bias is; it stays in the state dict (the authors' layout).
    """

    def __init__(self, c_in: int, c_out: int, bias_cancels: bool = False) -> None:
        super().__init__(c_in, c_out, 1)
        self.bias_cancels = bias_cancels
        if bias_cancels:
            assert self.bias is not None
            self.bias.requires_grad_(False)

    def forward(self, x: Tensor) -> Tensor:  # type: ignore[override]
        return pointwise(x, self.weight, None if self.bias_cancels else self.bias)
