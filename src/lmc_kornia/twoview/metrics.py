"""Metrics of training and evaluation alike: exact pose ``AUC@τ`` (SuperGlue's), OANet's histogram
``mAP@τ`` (mean of ``P(err < s)``, s = 5, 10, ..., τ) and the one per-pair F1 (:func:`prf`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from lmc_kornia.twoview.epipolar import pose_error_deg


def pose_auc(errors: Sequence[float] | np.ndarray, thresholds: Sequence[float] = (5, 10, 20)) -> list[float]:
    """Exact area under the recall-vs-error curve up to each τ (``thresholds``, degrees), over τ, of
    ``errors`` in degrees (``inf``: failures), as SuperGlue and glue-factory.

    Example:
        >>> [round(a, 3) for a in pose_auc([1.0, 3.0, float("inf")], thresholds=(5, 10))]
        [0.5, 0.583]
    """
    err = np.sort(np.asarray(errors, dtype=np.float64))
    if err.size == 0:
        return [0.0 for _ in thresholds]
    recall = np.arange(1, err.size + 1) / err.size
    err = np.concatenate([[0.0], err])
    recall = np.concatenate([[0.0], recall])
    out = []
    for t in thresholds:
        last = int(np.searchsorted(err, t, side="left"))
        x = np.concatenate([err[:last], [t]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        out.append(float(np.trapezoid(y, x) / t))
    return out


def pose_map(errors: Sequence[float] | np.ndarray, thresholds: Sequence[float] = (5, 10, 20)) -> list[float]:
    """OANet's mAP@τ: mean accuracy over the 5°-spaced thresholds up to τ."""
    err = np.asarray(errors, dtype=np.float64)
    if err.size == 0:
        return [0.0 for _ in thresholds]
    out = []
    for t in thresholds:
        steps = np.arange(5, t + 1e-9, 5)
        out.append(float(np.mean([(err < s).mean() for s in steps])))
    return out


class PoseAUC(Metric):
    """Accumulates pose errors; ``compute()`` gives ``{"auc@5": ..., "map@5": ..., ...}``.

    ``update(r_est (B,3,3), t_est (B,3), r_gt (B,3,3), t_gt (B,3), ok (B,) bool)``: failed
    estimates (``ok`` false) count as an infinite error.
    """

    full_state_update = False
    errors: list[Tensor]

    def __init__(self, thresholds: Sequence[float] = (5, 10, 20), **kwargs) -> None:
        super().__init__(**kwargs)
        self.thresholds = tuple(thresholds)
        self.add_state("errors", default=[], dist_reduce_fx="cat")

    def update(self, r_est: Tensor, t_est: Tensor, r_gt: Tensor, t_gt: Tensor, ok: Tensor) -> None:
        err = pose_error_deg(r_est.double(), t_est.double(), r_gt.double(), t_gt.double())
        self.errors.append(torch.where(ok, err, torch.full_like(err, float("inf"))))

    def compute(self) -> dict[str, Tensor]:
        # a list of per-batch tensors, or one tensor once synchronised across processes (DDP)
        errs = dim_zero_cat(self.errors).cpu().numpy() if self.update_count else np.zeros(0)
        out = {}
        for t, v in zip(self.thresholds, pose_auc(errs, self.thresholds), strict=True):
            out[f"auc@{t:g}"] = torch.tensor(v)
        for t, v in zip(self.thresholds, pose_map(errs, self.thresholds), strict=True):
            out[f"map@{t:g}"] = torch.tensor(v)
        return out


def prf(kept: np.ndarray, labels: np.ndarray) -> tuple[float, float, float]:
    """Precision, recall, F1 of ``kept`` :math:`(N,)` against ``labels`` in {+1, −1, 0} (0 ignored) or
    bool. Nothing kept: precision 0 unless there is nothing to keep; no inliers: recall 1."""
    labels = np.asarray(labels)
    if labels.dtype == bool:  # False is an outlier here, not an ignored 0
        labels = np.where(labels, 1, -1)
    scored = labels != 0
    k, pos = kept[scored], labels[scored] > 0
    tp = float((k & pos).sum())
    p = tp / float(k.sum()) if k.sum() else float(pos.sum() == 0)
    r = tp / float(pos.sum()) if pos.sum() else 1.0
    return p, r, (2 * p * r / (p + r) if p + r > 0 else 0.0)


def pair_prf(kept: Tensor, labels: Tensor, mask: Tensor | None = None) -> Tensor:
    """:func:`prf` of every pair of a batch and every threshold, in torch: :math:`(G, B, 3)`.

    ``kept`` :math:`(G, B, N)` at G thresholds, ``labels`` and ``mask`` :math:`(B, N)`.
    """
    if labels.dtype == torch.bool:  # False is an outlier here, not an ignored 0
        labels = labels.to(torch.int8) * 2 - 1
    scored = labels != 0 if mask is None else (labels != 0) & mask
    pos = (labels > 0) & scored
    k = kept & scored
    tp = (k & pos).sum(-1).to(torch.float64)
    n_kept = k.sum(-1).to(torch.float64)
    n_pos = pos.sum(-1).to(torch.float64).expand_as(tp)
    p = torch.where(n_kept > 0, tp / n_kept.clamp_min(1), (n_pos == 0).to(torch.float64))
    r = torch.where(n_pos > 0, tp / n_pos.clamp_min(1), torch.ones_like(tp))
    f = torch.where(p + r > 0, 2 * p * r / (p + r).clamp_min(1e-300), torch.zeros_like(p))
    return torch.stack([p, r, f], -1)


class PairF1(Metric):
    """Mean per-pair precision, recall and F1 at each threshold of a grid (the evaluation's convention).

    ``update(probs, labels, mask)`` :math:`(B, N)`, ``compute()``: ``{"precision", "recall", "f1"}``
    :math:`(G,)`, :func:`prf` averaged over pairs with real rows (kept: ``probs > t``).
    """

    full_state_update = False
    sums: Tensor
    pairs: Tensor

    def __init__(self, grid: Sequence[float] = (0.5,), **kwargs) -> None:
        super().__init__(**kwargs)
        self.grid = tuple(float(t) for t in grid)
        self.add_state(
            "sums", default=torch.zeros(len(self.grid), 3, dtype=torch.float64), dist_reduce_fx="sum"
        )
        self.add_state("pairs", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, probs: Tensor, labels: Tensor, mask: Tensor) -> None:
        real = mask.any(-1)
        if not bool(real.any()):
            return
        probs, labels, mask = probs[real], labels[real], mask[real]
        grid = torch.tensor(self.grid, dtype=probs.dtype, device=probs.device)
        kept = probs.unsqueeze(0) > grid[:, None, None]
        # out of place: states reset inside inference mode (validation) are inference tensors
        self.sums = self.sums + pair_prf(kept, labels, mask).sum(1).to(self.sums)
        self.pairs = self.pairs + real.sum().to(self.pairs)

    def compute(self) -> dict[str, Tensor]:
        mean = self.sums / self.pairs.clamp_min(1)
        return {"precision": mean[:, 0], "recall": mean[:, 1], "f1": mean[:, 2]}
