"""Adaptive width for LMCNet (LightGlue's point pruning): which matches a pruning head drops.

A :class:`~lmc_kornia.model.layers.PruneHead` after an early LMCBlock scores every match; in eval
mode :class:`~lmc_kornia.model.LMCNet` drops those below ``prune_threshold`` and runs its later
blocks, with a graph and eigenpairs of their own, on the rest (``prune_after``). Written here:
neither torch nor kornia has point pruning for a graph network whose later layers need the
survivors' own Laplacian eigenpairs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from lmc_kornia.flat import gather_rows, pack_rows

#: pruning keeps at least this many rows of an item (its highest head logits), so the later
#: blocks always have a graph to work on
PRUNE_MIN_KEEP = 64
#: pruning runs only where it drops at least this share of a batch's real rows: below it the
#: second graph and eigen-solve cost more than the later blocks save
PRUNE_MIN_DROP = 0.2


def check_pruning(after: Any, threshold: Any, heads: Any) -> None:
    """Reject a pruning setting the network cannot run: ``after`` 0 (off) or a block of ``heads``,
    ``threshold`` a probability in [0, 1)."""
    if not isinstance(after, int) or isinstance(after, bool) or (after != 0 and after not in heads):
        raise ValueError(
            f"LMCNet option prune_after must be 0 (no pruning) or a block with a head (prune_heads = "
            f"{list(heads)!r}), got {after!r}"
        )
    if isinstance(threshold, bool) or not isinstance(threshold, int | float) or not 0 <= threshold < 1:
        raise ValueError(f"LMCNet option prune_threshold must be a probability in [0, 1), got {threshold!r}")


def check_prune_conf(heads: Any, after: Any, threshold: Any, num_blocks: int) -> None:
    """Reject ``prune_heads`` that are not distinct blocks in ``[1, num_blocks - 1]``, and a bad
    ``prune_after``/``prune_threshold`` (:func:`check_pruning`)."""
    if (
        isinstance(heads, str | bytes)
        or not isinstance(heads, Sequence)
        or any(not isinstance(h, int) or isinstance(h, bool) or not 1 <= h < num_blocks for h in heads)
    ):
        raise ValueError(
            f"LMCNet option prune_heads must list blocks in [1, num_blocks - 1] = [1, {num_blocks - 1}] "
            f"after which a pruning head sits, got {heads!r}"
        )
    if len(set(heads)) != len(heads):
        raise ValueError(f"LMCNet option prune_heads lists a block twice: {heads!r}")
    check_pruning(after, threshold, heads)


def prune_cut(threshold: float) -> float:
    """The logit below which a head's row is pruned: ``logit(threshold)`` (−inf at 0)."""
    return float(torch.logit(torch.tensor(float(threshold), dtype=torch.float64)))


def survivors(head: Tensor, mask: Tensor | None, threshold: float) -> Tensor | None:
    """The rows :math:`(B, N)` bool that a pruning head's logits ``head`` :math:`(B, N)` keep.

    A real row (``mask``, None: all) stays where ``sigmoid(head) >= threshold``; each item also
    keeps its :data:`PRUNE_MIN_KEEP` highest logits (all rows of a smaller item). None where fewer
    than :data:`PRUNE_MIN_DROP` of the real rows would go (the network then runs unpruned).
    """
    b, n = head.shape
    m = torch.ones(b, n, dtype=torch.bool, device=head.device) if mask is None else mask
    keep = m & (head >= prune_cut(threshold))
    real = m.sum(1)
    floor = real.clamp(max=PRUNE_MIN_KEEP)
    if bool((keep.sum(1) < floor).any()):
        ranked = torch.where(m, head, -torch.inf).argsort(dim=1, descending=True, stable=True)
        top = torch.arange(n, device=head.device)[None] < floor[:, None]
        keep = keep | torch.zeros_like(keep).scatter(1, ranked, top)
    if int(keep.sum()) > (1 - PRUNE_MIN_DROP) * int(real.sum()):
        return None
    return keep


def pruned_inputs(net: nn.Module, xs: Tensor, f: Tensor, mask: Tensor | None, head: Tensor) -> tuple | None:
    """What the later blocks of an :class:`~lmc_kornia.model.LMCNet` ``net`` run on after pruning
    by ``head`` :math:`(B, N)`: the survivors' ``xs`` :math:`(B, N', 4)`, features
    :math:`(B, d, N')`, mask, LC neighbours, smoother and ``(idx, packed)`` of
    :func:`~lmc_kornia.flat.pack_rows`; None where :func:`survivors` is."""
    keep = survivors(head, mask, net.conf["prune_threshold"])
    if keep is None:
        return None
    idx, packed = pack_rows(keep)
    xs2 = gather_rows(xs, idx, packed)
    f2 = f.gather(2, idx[:, None, :].expand(-1, f.shape[1], -1)) * packed[:, None, :].to(f.dtype)
    knn, smoother, mask2 = net._graph_parts(xs2, packed)
    return xs2, f2, mask2, knn, smoother, (idx, packed)
