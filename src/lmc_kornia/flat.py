"""kornia's flat match lists (``(NC, ...)`` with ``batch_indexes``) ↔ padded batches ``(B, N, ...)``
with a mask, padding only the items that have matches."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor


@dataclass(frozen=True)
class FlatLayout:
    """Where each flat row goes in the padded batch.

    Attributes:
        ids: :math:`(B,)` the item ids that have matches, ascending (``B`` items in the batch).
        item: :math:`(NC,)` each row's position in ``ids``.
        pos: :math:`(NC,)` each row's slot within its item, in the rows' order.
        mask: :math:`(B, N)` bool, true for real rows; ``N`` the largest item's count.
        n_ids: one more than the largest id (the ``B`` a caller's per-item tensors have).
    """

    ids: Tensor
    item: Tensor
    pos: Tensor
    mask: Tensor
    n_ids: int

    @classmethod
    def of(cls, batch_indexes: Tensor) -> FlatLayout:
        """The layout of non-negative integer ids :math:`(NC,)`, ``NC >= 1``."""
        ids, item = torch.unique(batch_indexes, sorted=True, return_inverse=True)
        counts = torch.bincount(item)
        order = torch.argsort(item, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        pos = torch.empty_like(item)
        pos[order] = torch.arange(len(item), device=item.device) - starts[item[order]]
        mask = torch.zeros(len(ids), int(counts.max()), dtype=torch.bool, device=item.device)
        mask[item, pos] = True
        return cls(ids, item, pos, mask, int(batch_indexes.max()) + 1)

    def pad(self, x: Tensor) -> Tensor:
        """Rows :math:`(NC, ...)` → :math:`(B, N, ...)`, zeros on padding."""
        out = x.new_zeros(tuple(self.mask.shape) + tuple(x.shape[1:]))
        out[self.item, self.pos] = x
        return out

    def unpad(self, x: Tensor) -> Tensor:
        """:math:`(B, N, ...)` → the rows :math:`(NC, ...)` in the flat order."""
        return x[self.item, self.pos]

    def pad_rows(self, data: Mapping[str, Any], keys: Sequence[str]) -> dict[str, Tensor]:
        """:meth:`pad` of each of ``keys`` given in ``data`` (per-match rows :math:`(NC, ...)`);
        ValueError naming a key whose value is not a tensor of ``NC`` rows."""
        nc, out = len(self.item), {}
        for key in keys:
            if data.get(key) is None:
                continue
            v = data[key]
            if not isinstance(v, Tensor) or v.shape[0] != nc:
                shape = tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__
                raise ValueError(f"{key} must have {nc} rows (NC), one per match, got {shape}")
            out[key] = self.pad(v)
        return out

    def per_id(self, x: Tensor) -> Tensor:
        """Values :math:`(B,)` of the items with matches → ``(n_ids,)``, zeros for the rest."""
        out = x.new_zeros(self.n_ids)
        out[self.ids.to(x.device)] = x
        return out

    def per_item(self, data: Mapping[str, Any], keys: Sequence[str]) -> dict[str, Any]:
        """``data[key]`` for the items that have matches (rows ``ids`` of a per-item tensor; one row
        or a non-tensor kept); ValueError for a row count neither 1 nor ``n_ids``."""
        b, out = self.n_ids, {}
        for key in keys:
            v = data.get(key)
            rows = v.shape[0] if isinstance(v, Tensor) and v.dim() == (3 if key[0] == "K" else 2) else None
            if rows is not None and rows not in (1, b):
                empty = sorted(set(range(b)) - set(self.ids.tolist()))
                gap = f" (items {empty[:10]} have no matches)" if empty else ""
                raise ValueError(
                    f"{key} has {rows} rows but batch_indexes run 0..{b - 1}{gap}: give one row per item "
                    f"(B = {b}) or a single one for all"
                )
            out[key] = v[self.ids.to(v.device)] if rows == b and rows > 1 else v
        return out


def pack_rows(keep: Tensor) -> tuple[Tensor, Tensor]:
    """The rows ``keep`` :math:`(B, N)` marks, packed to the front of each item.

    Returns ``idx`` :math:`(B, N')` (padding slots point at row 0) and its mask :math:`(B, N')`.
    """
    counts = keep.sum(1)
    order = torch.argsort((~keep).to(torch.uint8), dim=1, stable=True)
    n = int(counts.max()) if keep.numel() else 0
    packed = torch.arange(n, device=keep.device) < counts[:, None]
    return torch.where(packed, order[:, :n], 0), packed


def flat_matches(data: Mapping[str, Any]) -> tuple[Tensor, Tensor, Tensor]:
    """``keypoints0``, ``keypoints1`` :math:`(NC, 2)` and ``batch_indexes`` :math:`(NC,)` (long,
    zeros when absent) of a kornia matcher's dict, checked.

    Raises ValueError naming the key: missing, ``K2``/``hw2`` spellings, or wrong shapes.
    """
    for key in ("keypoints0", "keypoints1"):
        if key not in data:
            raise ValueError(f"LMCRefiner input needs {key!r} (NC, 2); got keys {sorted(data)}")
    slot = sorted(k for k in ("K2", "hw2", "responses2") if k in data)
    if slot:
        raise ValueError(
            f"LMCRefiner's dict names the images 0 and 1 (K0/K1, hw0/hw1, as keypoints0/1); got {slot}, "
            "the spelling of kornia's matcher slot (LMCMatcher: K1/K2, hw1/hw2, K1 the first image)"
        )
    k0, k1 = data["keypoints0"], data["keypoints1"]
    for key, k in (("keypoints0", k0), ("keypoints1", k1)):
        if not isinstance(k, Tensor) or k.dim() != 2 or k.shape[-1] != 2:
            shape = tuple(k.shape) if isinstance(k, Tensor) else type(k).__name__
            hint = (
                ": batched (B, N, 2) features with matches0/matches (LightGlue, glue-factory) become "
                "this dict with lmc_kornia.adapters.from_lightglue(feats0, feats1, matches01)"
                if isinstance(k, Tensor) and k.dim() == 3
                else ""
            )
            raise ValueError(f"{key} must have shape (NC, 2), got {shape}{hint}")
    if k0.shape != k1.shape:
        raise ValueError(f"keypoints0 and keypoints1 differ in shape: {tuple(k0.shape)} vs {tuple(k1.shape)}")
    nc = k0.shape[0]
    bidx = data.get("batch_indexes")
    if bidx is not None and (
        not isinstance(bidx, Tensor) or bidx.is_floating_point() or bidx.dtype == torch.bool
    ):
        kind = bidx.dtype if isinstance(bidx, Tensor) else type(bidx).__name__
        raise ValueError(f"batch_indexes must be an integer tensor (NC,), got {kind}")
    bidx = torch.zeros(nc, dtype=torch.long, device=k0.device) if bidx is None else bidx.long()
    if bidx.shape != (nc,):
        raise ValueError(f"batch_indexes must have shape (NC,) = ({nc},), got {tuple(bidx.shape)}")
    return k0, k1, bidx


def gather_rows(t: Tensor | None, idx: Tensor, packed: Tensor) -> Tensor | None:
    """``t`` :math:`(B, N, C)` at the packed rows ``idx`` of :func:`pack_rows`, :math:`(B, N', C)`
    (0 on padding); None stays None."""
    if t is None:
        return None
    return t.gather(1, idx[..., None].expand(-1, -1, t.shape[-1])) * packed[..., None]


def scatter_rows(out: Tensor, idx: Tensor, packed: Tensor, values: Tensor) -> Tensor:
    """``out`` :math:`(B, N)` with the packed rows' ``values`` :math:`(B, N')` put back in place."""
    rows = torch.arange(len(idx), device=idx.device)[:, None].expand_as(idx)
    return out.index_put((rows[packed], idx[packed]), values[packed].to(out.dtype))
