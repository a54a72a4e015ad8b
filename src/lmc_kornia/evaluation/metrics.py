"""The evaluation's metrics by their documented name: pose errors and AUC/mAP, P/R/F1 (torchmetrics).

They live where training and evaluation both reach them, :mod:`lmc_kornia.twoview.metrics` and
:mod:`lmc_kornia.twoview.epipolar`; this module names them for the evaluation's readers.
"""

from lmc_kornia.twoview.epipolar import (
    pose_error_deg,
    pose_from_weights,
    rotation_error_deg,
    translation_error_deg,
)
from lmc_kornia.twoview.metrics import PairF1, PoseAUC, pair_prf, pose_auc, pose_map, prf

__all__ = [
    "PairF1",
    "PoseAUC",
    "pair_prf",
    "pose_auc",
    "pose_error_deg",
    "pose_from_weights",
    "pose_map",
    "prf",
    "rotation_error_deg",
    "translation_error_deg",
]
