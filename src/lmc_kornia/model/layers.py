"""Layers of LMCNet (Sections 3.3-3.4 of the paper) on ``(B, C, N)`` feature tensors.

Every layer acts per correspondence (a 1x1 convolution is a ``Conv1d(kernel_size=1)``)
or pools over the N correspondences of one item. All of them take a ``(B, N)`` bool
``mask`` of real rows, so padded batches give every item exactly what it gets alone:
instance norm and the clustering softmax pool over real rows only, batch norm statistics
count real rows only, padding rows are never neighbours and are zeroed on output.

Which norm, epsilon and order each block uses follows the authors' implementation (see
``shared/reference/official_lmcnet/README.md``): ContextNorm (Yi et al. 2018) blocks,
the LC-Layer (Eq. 7), the CR-Layer (Eq. 6) and OANet's order-aware clustering.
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
    """``y + x`` written into ``y``, a fresh output of a GEMM/mul whose backward does not need it.

    Saves one (B, d, N) allocation per residual: on CPU most of a forward's system time is the
    page faults of freshly allocated buffers, so fewer temporaries is measurably faster.
    """
    return y.add_(x)


class NormActConv(nn.Module):
    """``[IN] → BN → ReLU → Conv1x1``, the unit every block of the reference is made of.

    ``bias_cancels``: the consumer of the output removes each channel's constant over N (the
    next unit's instance norm, a softmax over N), so the convolution's bias is left out
    (:class:`~lmc_kornia.model.ops.Conv1x1`).
    """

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
    """ContextNorm block (``PointCN``): ``x + Unit(Unit(x))`` with ``Unit = IN → BN → ReLU → Conv``.

    Args:
        channels: d; in_eps: instance-norm epsilon (1e-3 in a ContextNorm block, 1e-5 in the
            filter of a CR-Layer).

    Shape: :math:`(B, d, N) → (B, d, N)`.
    """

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
    """Local Consensus layer (Eq. 7): max over the k neighbours of an MLP of ``f_i − f_j``.

    ``Conv(d→8)`` bottleneck, ``Conv(8→8) → BN → ReLU → Conv(8→8)`` on every difference,
    max over the neighbours (the node itself included), ``Conv(8→d)``.

    Computed without forming the ``(B, 8, N, k)`` differences of the bottleneck features: the
    bottleneck and the first 8→8 conv are linear, so ``W_in(f_i − f_j) = g_i − g_j`` with
    ``g = W_in W_down x`` (the biases cancel in the difference), and in eval mode the batch
    norm's affine map is folded into that product too. Only ``g`` (8 channels) is gathered.

    Shape: :math:`(B, d, N)` with neighbours :math:`(B, N, k)` → :math:`(B, d, N)`. Slots with
    ``knn_valid`` false are left out of the max and of the batch-norm statistics.
    """

    def __init__(self, channels: int = 128, bottleneck: int = 8) -> None:
        super().__init__()
        self.down = Conv1x1(channels, bottleneck)
        # the bottleneck's bias cancels in every difference f_i - f_j: its gradient is exactly 0.
        # Frozen (kept in the state dict, the authors' layout), so that DDP does not count it as
        # a parameter the loss failed to reach
        assert self.down.bias is not None
        self.down.bias.requires_grad_(False)
        self.mlp_in = nn.Conv2d(bottleneck, bottleneck, 1)
        self.mlp_bn = MaskedBatchNorm(bottleneck)
        self.mlp_out = nn.Conv2d(bottleneck, bottleneck, 1)
        self.up = Conv1x1(bottleneck, channels)

    def forward(
        self, x: Tensor, knn_idx: Tensor, knn_valid: Tensor | None, mask: Tensor | None = None
    ) -> Tensor:
        """``knn_valid`` None: every neighbour slot is real (no padding, N > k).

        Under autocast the neighbour differences and their MLP run in float32 (differences of
        nearly equal bfloat16 values would keep little of them; 8 channels, cheap), the 8 → d
        output projection in the autocast dtype.
        """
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
    """What a CR-Layer smooths with: truncated eigenpairs (``"eig"``) or the exact solve (``"solve"``).

    Built once per forward pass and shared by every CR-Layer.
    """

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
        """``R(η) x − x`` for features :math:`(B, C, N)` (the input of a CR-Layer's filter), in float32
        under autocast: ``__call__`` smooths in full precision, the difference is taken of widened values."""
        x = widen(x)
        if self.laplacian is not None:
            return self(x, eta) - x  # the solve saves its output for backward: no in-place here
        return self(x, eta).sub_(x)


class CRLayer(nn.Module):
    """Coherence Residual layer (Eq. 6): a filter of ``R(η) f − f`` with learnable η.

    The filter is ``IN(1e-5) → BN → ReLU → Conv → IN(1e-5) → BN → ReLU → Conv``.

    Shape: :math:`(B, d, N) → (B, d, N)`; η is a learnable scalar initialised to 10.
    """

    def __init__(self, channels: int = 128, eta_init: float = ETA_INIT) -> None:
        super().__init__()
        self.eta = nn.Parameter(torch.tensor([float(eta_init)]))
        self.filter = ContextNorm(channels, in_eps=1e-5, residual=False)

    def forward(self, x: Tensor, smoother: Smoother, mask: Tensor | None = None) -> Tensor:
        # η < 0 would make (I + ηL) indefinite; the reference never clamps, training keeps it > 0
        eta = self.eta.to(x.dtype).reshape(())
        return self.filter(smoother.residual(x, eta), mask)


class OrderAwareFilter(nn.Module):
    """OANet's order-aware filter on pooled clusters :math:`(B, d, M) → (B, d, M)`.

    ``u = Unit(x)`` (``IN → BN → ReLU → Conv`` over the M clusters), then with clusters as
    channels ``u += Conv(ReLU(BN(u)))``, then ``Unit(u)``, plus the identity.
    """

    def __init__(self, channels: int = 128, clusters: int = 128) -> None:
        super().__init__()
        self.unit1 = NormActConv(channels, channels, 1e-3)
        self.spatial = NormActConv(clusters, clusters, None)
        self.unit3 = NormActConv(channels, channels, 1e-3)

    def forward(self, x: Tensor, items: Tensor | None = None) -> Tensor:
        """``x`` :math:`(B, d, M)`; ``items`` :math:`(B,)` bool: false for items without real rows,
        whose (empty) clusters are left out of the batch-norm statistics. None: all items."""
        m_cl = m_ch = None
        if items is not None:
            m_cl = items[:, None].expand(-1, x.shape[2])
            m_ch = items[:, None].expand(-1, x.shape[1])
        u = self.unit1(x, m_cl).transpose(1, 2)
        u = _add_residual(self.spatial(u, m_ch), u)
        return _add_residual(self.unit3(u.transpose(1, 2), m_cl), x)


class ClusterLayer(nn.Module):
    """Order-aware clustering (OANet's DiffPool → OAFilter → DiffUnpool), 128 clusters.

    ``S = softmax_N(Unit(f))``, ``P = f Sᵀ``, ``P ← OAFilter(P)``,
    ``S' = softmax_M(Unit(f))``, output ``P S'``.

    Shape: :math:`(B, d, N) → (B, d, N)`.
    """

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
            # an item without real rows (a 0-match pair) has a softmax over nothing but -inf,
            # NaN, which BatchNorm would spread to the whole batch: it pools nothing instead, and
            # its clusters stay out of the order-aware filter's batch statistics
            s = torch.where(items[:, None, None], s, torch.zeros((), dtype=s.dtype, device=s.device))
        else:
            items = None
        pooled = self.filter(x @ s.transpose(1, 2), items)
        s_up = torch.softmax(widen(self.up(x, mask)), dim=1)
        return _zero_pad(pooled @ s_up, mask)


class LMCBlock(nn.Module):
    """One LMCBlock (Fig. 3): LC, ContextNorm, CR, clustering, LC, ContextNorm, CR.

    ``f += LC0(f); f = CN0(f); f += CR0(f); f += Cluster(f); f += LC1(f); f = CN1(f);
    f += CR1(f)``. With ``use_lc=False`` / ``use_cr=False`` (the paper's Table 5 ablations)
    each LC- or CR-Layer is replaced by a ContextNorm block of similar cost.

    Shape: :math:`(B, d, N) → (B, d, N)`.
    """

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
