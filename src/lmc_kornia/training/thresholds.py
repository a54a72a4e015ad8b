"""The inlier threshold of a trained model, chosen on the validation pairs.

:func:`tune_threshold` picks the threshold on ``sigmoid(logit)`` with the best mean per-pair F1
(:class:`~lmc_kornia.twoview.metrics.PairF1`: the evaluation's convention), the value a
shipped weight records and :class:`~lmc_kornia.LMCRefiner` uses by default.
"""

from __future__ import annotations

from typing import Any

import torch

from lmc_kornia.model.side import inlier_probabilities
from lmc_kornia.training.module import THRESHOLD_GRID, LMCLightningModule
from lmc_kornia.twoview.metrics import PairF1


def tune_threshold(
    module: LMCLightningModule, loader: Any, grid: Any = THRESHOLD_GRID
) -> tuple[float, dict[str, float]]:
    """The inlier threshold on ``sigmoid(logit)`` with the best mean per-pair F1 on ``loader``
    (the validation pairs: model selection, never the test pairs). Returns it and F1 per threshold.

    F1 as :func:`lmc_kornia.twoview.metrics.prf` (the evaluation's convention, through
    :class:`~lmc_kornia.twoview.metrics.PairF1`): unlabelled matches are ignored, and a pair without
    inliers scores 1 when nothing is kept.
    """
    module.eval()
    metric = PairF1(grid)
    device = next(module.parameters()).device
    with torch.no_grad():
        for batch in loader:
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            probs = inlier_probabilities(module(batch))
            metric.update(probs.cpu(), batch["labels"].cpu(), batch["mask"].cpu())
    f1 = metric.compute()["f1"].tolist()
    mean = {str(float(t)): float(v) for t, v in zip(metric.grid, f1, strict=True)}
    best = max(metric.grid, key=lambda t: mean[str(t)])
    return best, mean
