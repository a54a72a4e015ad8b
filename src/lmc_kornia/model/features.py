"""LMCNet-F input features from SIFT keypoints and descriptors, in the reference's layout.

``image_feats`` (134): six standardised scalars (responses, descriptor norms, sizes) and
``d_b/‖d_b‖ − d_a/‖d_a‖``; ``geom_feats`` (2): the orientation difference and the standardised log
scale ratio. The statistics are the authors' for raw OpenCV SIFT; :func:`kornia_sift_attributes`
rescales kornia's L2-normalised descriptors to them (an approximation).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

#: (mean, std) of the reference's standardisation.
SIFT_STATS = {
    "desc_norm": (512.0016479492188, 0.5519750714302063),
    "log_size_ratio": (0.0056634703651070595, 0.6931794285774231),
    "response": (0.030322134494781494, 1.5606329441070557),
    "size": (3.7023561000823975, 3.3257734775543213),
}
IMAGE_FEATS_DIM = 134
GEOM_FEATS_DIM = 2


def _std(x: Tensor, key: str) -> Tensor:
    mean, std = SIFT_STATS[key]
    return ((x - mean) / std).clamp(-5.0, 5.0)


def wrap_angle(rad: Tensor) -> Tensor:
    """Angles in radians wrapped to ``(-pi, pi]`` (any shape)."""
    rad = torch.remainder(rad + math.pi, 2 * math.pi) - math.pi
    return torch.where(rad <= -math.pi, rad + 2 * math.pi, rad)


def sift_correspondence_features(
    resp0: Tensor,
    resp1: Tensor,
    size0: Tensor,
    size1: Tensor,
    angle0_deg: Tensor,
    angle1_deg: Tensor,
    desc0: Tensor,
    desc1: Tensor,
) -> tuple[Tensor, Tensor]:
    """Build LMCNet-F features for matched keypoints (all inputs already paired by match).

    Args:
        resp0, resp1: :math:`(N,)` SIFT responses; size0, size1: :math:`(N,)` keypoint sizes
            (OpenCV ``KeyPoint.size``); angle0_deg, angle1_deg: :math:`(N,)` orientations in
            degrees (OpenCV ``KeyPoint.angle``); desc0, desc1: :math:`(N, 128)` raw descriptors.

    Returns:
        ``image_feats`` :math:`(N, 134)` and ``geom_feats`` :math:`(N, 2)`, float32.
    """
    n = desc0.shape[0]
    for name, t in (("desc0", desc0), ("desc1", desc1)):
        if t.dim() != 2 or t.shape != (n, 128):
            raise ValueError(f"{name} must have shape (N, 128) = ({n}, 128), got {tuple(t.shape)}")
    for name, t in (
        ("resp0", resp0),
        ("resp1", resp1),
        ("size0", size0),
        ("size1", size1),
        ("angle0_deg", angle0_deg),
        ("angle1_deg", angle1_deg),
    ):
        if t.shape != (n,):
            raise ValueError(f"{name} must have shape (N,) = ({n},), got {tuple(t.shape)}")
    d0, d1 = desc0.float(), desc1.float()
    n0 = d0.norm(dim=1)
    n1 = d1.norm(dim=1)
    diff = d1 / n1.clamp_min(1e-12)[:, None] - d0 / n0.clamp_min(1e-12)[:, None]
    scalars = torch.stack(
        [
            _std(resp0.float(), "response"),
            _std(resp1.float(), "response"),
            _std(n0, "desc_norm"),
            _std(n1, "desc_norm"),
            _std(size0.float(), "size"),
            _std(size1.float(), "size"),
        ],
        1,
    )
    dang = wrap_angle(torch.deg2rad(angle0_deg.double() - angle1_deg.double()))
    log_ratio = torch.log(size1.float() + 1e-3) - torch.log(size0.float() + 1e-3)
    geom = torch.stack([dang.float(), _std(log_ratio, "log_size_ratio")], 1)
    return torch.cat([scalars, diff], 1), geom


def opencv_sift_attributes(keypoints: list, descriptors: np.ndarray) -> dict[str, Tensor]:
    """Per-keypoint attributes from ``cv2.SIFT.detectAndCompute`` output.

    Returns:
        dict ``xy`` :math:`(M, 2)`, ``response``, ``size``, ``angle`` :math:`(M,)` and
        ``desc`` :math:`(M, 128)`, ready to index by match and pass to
        :func:`sift_correspondence_features`.
    """
    return {
        "xy": torch.tensor([k.pt for k in keypoints], dtype=torch.float32).reshape(-1, 2),
        "response": torch.tensor([k.response for k in keypoints], dtype=torch.float32),
        "size": torch.tensor([k.size for k in keypoints], dtype=torch.float32),
        "angle": torch.tensor([k.angle for k in keypoints], dtype=torch.float32),
        "desc": torch.from_numpy(np.asarray(descriptors, dtype=np.float32)).reshape(-1, 128),
    }


def kornia_sift_attributes(lafs: Tensor, responses: Tensor, descs: Tensor) -> dict[str, Tensor]:
    """Attributes from kornia ``SIFTFeature`` output of one image (batch index 0).

    Args:
        lafs: :math:`(1, M, 2, 3)`; responses: :math:`(1, M)`; descs: :math:`(1, M, 128)`.

    The LAF scale (kornia: half the region side) is mapped to OpenCV's diameter-like size
    by a factor 2, the LAF orientation to OpenCV's angle (kornia's turns the other way: an image
    turned by ``np.rot90`` changes OpenCV's angles by -90° and kornia's by +90°), and the
    unit-norm descriptors are rescaled to OpenCV's mean norm (512); see the module docstring
    for why these are approximations.
    """
    from kornia.feature import get_laf_center, get_laf_orientation, get_laf_scale

    return {
        "xy": get_laf_center(lafs)[0],
        "response": responses[0].float(),
        "size": 2.0 * get_laf_scale(lafs)[0, :, 0, 0],
        "angle": torch.remainder(-get_laf_orientation(lafs)[0, :, 0], 360.0),
        "desc": descs[0].float()
        * SIFT_STATS["desc_norm"][0]
        / descs[0].float().norm(dim=1, keepdim=True).clamp_min(1e-12),
    }


def features_for_matches(
    attr0: dict[str, Tensor], attr1: dict[str, Tensor], idx0: Tensor, idx1: Tensor
) -> tuple[Tensor, Tensor]:
    """``sift_correspondence_features`` of matches ``(idx0[i], idx1[i])`` of two attribute dicts."""
    a, b = {k: v[idx0] for k, v in attr0.items()}, {k: v[idx1] for k, v in attr1.items()}
    return sift_correspondence_features(
        a["response"], b["response"], a["size"], b["size"], a["angle"], b["angle"], a["desc"], b["desc"]
    )
