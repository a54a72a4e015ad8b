"""Training losses of LMCNet (Section 3.5, after OANet): the class-balanced BCE, the geometric loss
(weighted 8-point E scored on virtual matches) and a distillation loss (not in the paper).
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F
from torch import Tensor

from lmc_kornia.twoview.epipolar import symmetric_epipolar_distance, weighted_eight_point

log = logging.getLogger(__name__)


def balanced_bce(logits: Tensor, labels: Tensor, mask: Tensor | None = None) -> Tensor:
    """Class-balanced binary cross-entropy of the reference.

    Args:
        logits: :math:`(B, N)`.
        labels: :math:`(B, N)`: bool (true = inlier) or numbers in ``{+1, −1, 0}`` (0 ignored).
        mask: :math:`(B, N)` real rows (padding is ignored).

    Returns:
        0-d: ``0.5·L_pos + 0.5·L_neg`` averaged over the items with labelled matches (0 if none).

    Example:
        >>> labels = torch.tensor([[True, False, False, False]])
        >>> float(balanced_bce(torch.tensor([[9.0, -9.0, -9.0, -9.0]]), labels)) < 1e-3
        True
        >>> round(float(balanced_bce(torch.zeros(1, 4), labels)), 4)  # log 2: chance
        0.6931
    """
    lab = labels.to(logits.dtype) * 2 - 1 if labels.dtype == torch.bool else labels.to(logits.dtype)
    if mask is not None:
        lab = lab * mask.to(lab.dtype)
    pos = (lab > 0).to(logits.dtype)
    neg = (lab < 0).to(logits.dtype)
    loss_pos = -F.logsigmoid(logits)
    loss_neg = -F.logsigmoid(-logits)
    lp = (loss_pos * pos).sum(1) / pos.sum(1).clamp_min(1.0)
    ln = (loss_neg * neg).sum(1) / neg.sum(1).clamp_min(1.0)
    labelled = ((pos + neg).sum(1) > 0).to(logits.dtype)
    return ((0.5 * lp + 0.5 * ln) * labelled).sum() / labelled.sum().clamp_min(1.0)


def geometric_loss_from_weights(
    xs: Tensor, weights: Tensor, virtual: Tensor, clamp: float = 0.1, mask: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """:func:`geometric_loss` for given weights: ``(loss, ok)``, ``ok`` :math:`(B,)` non-degenerate."""
    w = weights if mask is None else weights * mask.to(weights.dtype)
    e, ok = weighted_eight_point(xs[..., :2], xs[..., 2:], w)
    d = symmetric_epipolar_distance(virtual[..., :2], virtual[..., 2:], e).clamp_max(clamp)
    per_item = d.mean(1)
    if not bool(ok.all()):
        log.warning(
            "geometric loss: %d of %d items have a degenerate 8-point system", int((~ok).sum()), len(ok)
        )
    loss = (per_item * ok.to(per_item.dtype)).sum() / ok.sum().clamp_min(1).to(per_item.dtype)
    return loss, ok


def geometric_loss(
    logits: Tensor, xs: Tensor, virtual: Tensor, clamp: float = 0.1, mask: Tensor | None = None
) -> Tensor:
    """The paper's geometric loss: epipolar error of virtual matches under the weighted 8-point E.

    Args:
        logits: :math:`(B, N)` inlier logits; weights are ``relu(tanh(logits))``.
        xs: :math:`(B, N, 4)` correspondences in normalised camera coordinates.
        virtual: :math:`(B, V, 4)` ground-truth virtual correspondences.
        clamp: upper clamp of each squared distance (0.1).
        mask: :math:`(B, N)` real rows.

    Returns:
        0-d loss; finite for degenerate input (those items are skipped with a logged warning).
    """
    return geometric_loss_from_weights(xs, torch.relu(torch.tanh(logits)), virtual, clamp, mask)[0]


def distillation_loss(logits: Tensor, teacher_logits: Tensor, mask: Tensor | None = None) -> Tensor:
    """Binary cross-entropy of the student's logits against the teacher's ``σ(logit)``.

    Args:
        logits, teacher_logits: :math:`(B, N)`; the teacher's carry no gradient.
        mask: :math:`(B, N)` real rows.

    Returns:
        0-d: the mean over real rows of ``BCE(σ(logits), σ(teacher_logits))`` (0 if none).

    Example:
        >>> t = torch.tensor([[3.0, -2.0]])
        >>> bool(distillation_loss(t, t) < distillation_loss(torch.zeros(1, 2), t))
        True
    """
    target = torch.sigmoid(teacher_logits.detach().to(logits.dtype))
    per_row = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    if mask is None:
        return per_row.mean()
    w = mask.to(per_row.dtype)
    return (per_row * w).sum() / w.sum().clamp_min(1.0)
