"""Layers of LMCNet (Sections 3.3-3.4) on ``(B, C, N)``: ContextNorm blocks, the LC-Layer (Eq. 7),
the CR-Layer (Eq. 6) and OANet's clustering, with the authors' norms, epsilons and order.

Every layer takes a ``(B, N)`` ``mask`` of real rows: a padded item gets what it gets alone.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lmc_kornia.graph import GraphLaplacian, filter_gain, solve_smooth
from lmc_kornia.model.norms import MaskedBatchNorm, instance_batch_norm, instance_norm, instance_norm_affine
from lmc_kornia.model.ops import (
    Conv1x1,
    full_precision,
    pointwise,
    widen,
)

ETA_INIT = 10.0


def _zero_pad(x: Tensor, mask: Tensor | None) -> Tensor:
    return x if mask is None else x * mask[:, None, :].to(x.dtype)


def _add_residual(y: Tensor, x: Tensor) -> Tensor:
    """``y + x`` written into ``y`` (a fresh output whose backward does not need it): one
    allocation less per residual."""
    return y.add_(x)


class NormActConv(nn.Module):
    """``[IN] → BN → ReLU → Conv1x1``, the reference's unit; ``bias_cancels``: the consumer removes
    each channel's constant over N, so the bias is skipped."""

    def __init__(self, c_in: int, c_out: int, in_eps: float | None, bias_cancels: bool = False) -> None:
        super().__init__()
        self.in_eps = in_eps
        self.bn = MaskedBatchNorm(c_in)
        self.conv = Conv1x1(c_in, c_out, bias_cancels)

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        bn = self.bn
        if self.in_eps is not None and mask is None and not bn.training and x.shape[-1] > 1:
            # eval: BN is a fixed affine map, folded into the instance norm's affine (one pass less)
            weight, bias = bn.eval_affine()
            y = instance_norm_affine(x, weight.to(x.dtype), bias.to(x.dtype), self.in_eps)
            return self.conv(F.relu(y, inplace=True))
        if self.in_eps is not None and bn.training:
            return self.conv(F.relu(instance_batch_norm(x, bn, self.in_eps, mask), inplace=True))
        if self.in_eps is not None:
            x = instance_norm(x, mask, self.in_eps)
        return self.conv(F.relu(bn(x, mask)))


class ContextNorm(nn.Module):
    """ContextNorm block: ``x + Unit(Unit(x))`` :math:`(B, d, N) → (B, d, N)`; ``in_eps``: 1e-3, or
    1e-5 in a CR-Layer's filter."""

    def __init__(self, channels: int = 128, in_eps: float = 1e-3, residual: bool = True) -> None:
        super().__init__()
        # unit1's bias cancels in unit2's instance norm
        self.unit1 = NormActConv(channels, channels, in_eps, bias_cancels=True)
        self.unit2 = NormActConv(channels, channels, in_eps)
        self.residual = residual

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        y = self.unit2(self.unit1(x, mask), mask)
        return _zero_pad(_add_residual(y, x) if self.residual else y, mask)


class LCLayer(nn.Module):
    """Local Consensus layer (Eq. 7): ``Conv(8→d)(max_j MLP(f_i − f_j))`` over the neighbours
    :math:`(B, N, k)`, :math:`(B, d, N) → (B, d, N)`. The linear head is applied before the
    difference (``g_i − g_j``, ``g = W_in W_down x``), so only 8 channels are gathered."""

    def __init__(self, channels: int = 128, bottleneck: int = 8) -> None:
        super().__init__()
        self.down = Conv1x1(channels, bottleneck)
        # its bias cancels in f_i - f_j: frozen, so DDP does not wait for its gradient
        assert self.down.bias is not None
        self.down.bias.requires_grad_(False)
        self.mlp_in = nn.Conv2d(bottleneck, bottleneck, 1)
        self.mlp_bn = MaskedBatchNorm(bottleneck)
        self.mlp_out = nn.Conv2d(bottleneck, bottleneck, 1)
        self.up = Conv1x1(bottleneck, channels)

    def forward(
        self, x: Tensor, knn_idx: Tensor, knn_valid: Tensor | None, mask: Tensor | None = None
    ) -> Tensor:
        """``knn_valid`` None: every slot is real. The differences run in float32 under autocast."""
        with full_precision(x.device):
            h = self._local(widen(x), knn_idx, knn_valid)
        return _zero_pad(self.up(h), mask)

    def _local(self, x: Tensor, knn_idx: Tensor, knn_valid: Tensor | None) -> Tensor:
        """The max-pooled MLP of the neighbour differences, :math:`(B, 8, N)`."""
        w_in = self.mlp_in.weight.flatten(1)
        b_in = self.mlp_in.bias
        bn = self.mlp_bn
        fold = not bn.training and bn.running_mean is not None and bn.running_var is not None
        if fold:
            # eval: BN(h) = scale h + shift, so scale W_in and absorb both biases
            scale, shift = bn.eval_affine()
            w_in = scale[:, None] * w_in
            b_in = shift if b_in is None else scale * b_in + shift
        g = pointwise(x, w_in @ self.down.weight.flatten(1))
        b, c, n = g.shape
        k = knn_idx.shape[-1]
        # (B, c, k, N) layout: the max over neighbours reduces a middle axis of contiguous rows
        nb = g.gather(2, knn_idx.transpose(1, 2).reshape(b, 1, k * n).expand(b, c, k * n))
        h = g.repeat(1, 1, k) - nb
        if b_in is not None:
            h = h + b_in[None, :, None]
        valid = None if knn_valid is None else knn_valid.transpose(1, 2).reshape(b, k * n)
        if not fold:
            h = bn(h, valid)
        h = pointwise(F.relu(h), self.mlp_out.weight, self.mlp_out.bias).reshape(b, c, k, n)
        if valid is not None:
            h = h.masked_fill(~valid.reshape(b, 1, k, n), float("-inf"))
            h = h.amax(2)
            return torch.where(torch.isfinite(h), h, torch.zeros((), dtype=h.dtype, device=h.device))
        return h.amax(2)


class Smoother:
    """What every CR-Layer of a forward smooths with: eigenpairs (``"eig"``) or the exact solve."""

    def __init__(
        self,
        eigvals: Tensor | None = None,
        eigvecs: Tensor | None = None,
        laplacian: GraphLaplacian | None = None,
    ) -> None:
        if (eigvals is None or eigvecs is None) and laplacian is None:
            raise ValueError("a Smoother needs eigenpairs or a GraphLaplacian")
        self.eigvals, self.eigvecs, self.laplacian = eigvals, eigvecs, laplacian

    def __call__(self, x: Tensor, eta: Tensor) -> Tensor:
        """``R(η) x`` for features :math:`(B, C, N)`; in float32 under autocast (:func:`full_precision`)."""
        with full_precision(x.device):
            x = widen(x)
            if self.laplacian is not None:
                return solve_smooth(x.transpose(1, 2), self.laplacian, eta).transpose(1, 2)
            assert self.eigvals is not None and self.eigvecs is not None
            g = filter_gain(self.eigvals, eta)
            coef = x @ self.eigvecs
            return (coef * g.unsqueeze(1)) @ self.eigvecs.transpose(1, 2)

    def residual(self, x: Tensor, eta: Tensor) -> Tensor:
        """``R(η) x − x`` for features :math:`(B, C, N)`, in float32 under autocast."""
        x = widen(x)
        if self.laplacian is not None:
            return self(x, eta) - x  # the solve saves its output for backward: no in-place here
        return self(x, eta).sub_(x)


class CRLayer(nn.Module):
    """Coherence Residual layer (Eq. 6): two units on ``R(η) f − f``, learnable η (10 at first),
    :math:`(B, d, N) → (B, d, N)`."""

    def __init__(self, channels: int = 128, eta_init: float = ETA_INIT) -> None:
        super().__init__()
        self.eta = nn.Parameter(torch.tensor([float(eta_init)]))
        self.filter = ContextNorm(channels, in_eps=1e-5, residual=False)

    def forward(self, x: Tensor, smoother: Smoother, mask: Tensor | None = None) -> Tensor:
        # η < 0 would make (I + ηL) indefinite; the reference never clamps, training keeps it > 0
        eta = self.eta.to(x.dtype).reshape(())
        return self.filter(smoother.residual(x, eta), mask)


class OrderAwareFilter(nn.Module):
    """OANet's order-aware filter :math:`(B, d, M) → (B, d, M)`: a unit, a spatial-channel
    ``Conv(ReLU(BN(u)))`` residual over clusters, a unit, plus the identity."""

    def __init__(self, channels: int = 128, clusters: int = 128) -> None:
        super().__init__()
        self.unit1 = NormActConv(channels, channels, 1e-3)
        self.spatial = NormActConv(clusters, clusters, None)
        self.unit3 = NormActConv(channels, channels, 1e-3)

    def forward(self, x: Tensor, items: Tensor | None = None) -> Tensor:
        """``x`` :math:`(B, d, M)`; ``items`` :math:`(B,)`: false for items without real rows."""
        m_cl = m_ch = None
        if items is not None:
            m_cl = items[:, None].expand(-1, x.shape[2])
            m_ch = items[:, None].expand(-1, x.shape[1])
        u = self.unit1(x, m_cl).transpose(1, 2)
        u = _add_residual(self.spatial(u, m_ch), u)
        return _add_residual(self.unit3(u.transpose(1, 2), m_cl), x)


class ClusterLayer(nn.Module):
    """Order-aware clustering :math:`(B, d, N) → (B, d, N)`: ``P = f softmax_N(Unit(f))ᵀ``,
    ``P ← OAFilter(P)``, output ``P softmax_M(Unit(f))``."""

    def __init__(self, channels: int = 128, clusters: int = 128) -> None:
        super().__init__()
        self.down = NormActConv(channels, clusters, 1e-3, bias_cancels=True)  # softmax over N
        self.filter = OrderAwareFilter(channels, clusters)
        self.up = NormActConv(channels, clusters, 1e-3)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        logits = self.down(x, mask)
        items = None
        if mask is not None:
            logits = logits.masked_fill(~mask[:, None, :], float("-inf"))
            items = mask.any(1)
        s = torch.softmax(widen(logits), dim=2)  # float32 under autocast (a sum over N)
        if items is not None and not bool(items.all()):
            # an item without real rows pools nothing (a softmax over -inf would spread NaN)
            s = torch.where(items[:, None, None], s, torch.zeros((), dtype=s.dtype, device=s.device))
        else:
            items = None
        pooled = self.filter(x @ s.transpose(1, 2), items)
        s_up = torch.softmax(widen(self.up(x, mask)), dim=1)
        return _zero_pad(pooled @ s_up, mask)


class LMCBlock(nn.Module):
    """One LMCBlock (Fig. 3) :math:`(B, d, N) → (B, d, N)`: LC, CN, CR, clustering, LC, CN, CR (each
    residual); ``use_lc``/``use_cr`` False put ContextNorm blocks in their place (Table 5)."""

    def __init__(
        self,
        channels: int = 128,
        clusters: int = 128,
        use_lc: bool = True,
        use_cr: bool = True,
        eta_init: float = ETA_INIT,
    ) -> None:
        super().__init__()
        self.use_lc, self.use_cr = use_lc, use_cr

        def lc() -> nn.Module:
            return LCLayer(channels) if use_lc else ContextNorm(channels, residual=False)

        def cr() -> nn.Module:
            return CRLayer(channels, eta_init) if use_cr else ContextNorm(channels, residual=False)

        self.lc0, self.cn0, self.cr0 = lc(), ContextNorm(channels), cr()
        self.cluster = ClusterLayer(channels, clusters)
        self.lc1, self.cn1, self.cr1 = lc(), ContextNorm(channels), cr()

    def _lc(
        self, layer: nn.Module, f: Tensor, knn: tuple[Tensor, Tensor | None], mask: Tensor | None
    ) -> Tensor:
        return layer(f, *knn, mask) if self.use_lc else layer(f, mask)

    def _cr(self, layer: nn.Module, f: Tensor, smoother: Smoother | None, mask: Tensor | None) -> Tensor:
        return layer(f, smoother, mask) if self.use_cr else layer(f, mask)

    def forward(
        self,
        f: Tensor,
        knn: tuple[Tensor, Tensor | None],
        smoother: Smoother | None,
        mask: Tensor | None = None,
    ) -> Tensor:
        f = _add_residual(self._lc(self.lc0, f, knn, mask), f)
        f = self.cn0(f, mask)
        f = _add_residual(self._cr(self.cr0, f, smoother, mask), f)
        f = _add_residual(self.cluster(f, mask), f)
        f = _add_residual(self._lc(self.lc1, f, knn, mask), f)
        f = self.cn1(f, mask)
        return _add_residual(self._cr(self.cr1, f, smoother, mask), f)


class PruneHead(nn.Module):
    """A cheap inlier logit after an early LMCBlock: ``BN → ReLU → Conv1x1``, the predictor's form,
    :math:`(B, d, N) → (B, N)`. LightGlue's per-layer confidence in spirit: the network drops the
    matches it calls confident outliers there and runs its later blocks on the rest
    (:attr:`LMCNet.default_conf` ``prune_*``)."""

    def __init__(self, channels: int = 128) -> None:
        super().__init__()
        self.bn = MaskedBatchNorm(channels)
        self.conv = Conv1x1(channels, 1)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        # float32 logits also under autocast, as the predictor's
        return widen(self.conv(F.relu(self.bn(x, mask))).squeeze(1))
