"""Coordinate normalisations LMCNet models are trained with.

- ``"intrinsics"``: ``K^{-1} [u, v, 1]`` (normalised camera coordinates): the relative-pose
  setting (YFCC100M, SUN3D) the paper trains on.
- ``"image"``: pixel coordinates mapped to ``[-1, 1]`` by the image size ``(H, W)``:
  the dynamic-scene setting (DETRAC), where no intrinsics are known.

A model only works on the normalisation it was trained with; its checkpoint records it.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
from torch import Tensor

NORMALIZATIONS = ("intrinsics", "image")


def normalize_with_intrinsics(points: Tensor, K: Tensor, name: str = "K") -> Tensor:
    """``K^{-1} [u, v, 1]``: points :math:`(B, N, 2)` pixels, K :math:`(B, 3, 3)` → :math:`(B, N, 2)`.

    Raises:
        ValueError: naming ``name``: a wrong shape, NaN or Inf entries, or a singular matrix.
    """
    if K.shape[-2:] != (3, 3) or K.dim() != 3 or K.shape[0] != points.shape[0]:
        raise ValueError(f"{name} must have shape (B, 3, 3) with B = {points.shape[0]}, got {tuple(K.shape)}")
    if not bool(torch.isfinite(K).all()):
        raise ValueError(f"{name} has NaN or Inf entries: {K.tolist()}")
    det = torch.linalg.det(K.double())
    if bool((det.abs() < 1e-12).any()):
        raise ValueError(f"{name} is singular (det {det.tolist()}): not an intrinsic matrix")
    kinv = torch.linalg.inv(K.to(points.dtype))
    return points @ kinv[:, :2, :2].transpose(1, 2) + kinv[:, None, :2, 2]


def normalize_with_image_size(points: Tensor, hw: Tensor) -> Tensor:
    """Pixels to ``[-1, 1]``: ``2u/(W−1) − 1``, ``2v/(H−1) − 1``; hw :math:`(B, 2)` as ``(H, W)``."""
    if hw.dim() != 2 or hw.shape != (points.shape[0], 2):
        raise ValueError(f"hw must have shape (B, 2) = (H, W) per image, got {tuple(hw.shape)}")
    if bool((hw < 2).any()):
        raise ValueError(f"image sizes (H, W) must be >= 2 pixels, got {hw.tolist()}")
    h = hw[:, 0].to(points.dtype)
    w = hw[:, 1].to(points.dtype)
    scale = torch.stack([2.0 / (w - 1), 2.0 / (h - 1)], -1)[:, None]
    return points * scale - 1.0


def _as_hw(hw: Any, b: int, name: str, device: torch.device) -> Tensor:
    t = torch.as_tensor(hw, dtype=torch.float64, device=device)
    if t.shape in ((2,), (1, 2)):
        t = t.expand(b, 2)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} has NaN or Inf image sizes: {t.tolist()}")
    if t.shape != (b, 2):
        raise ValueError(f"{name} must be (H, W) or (B, 2) image sizes as (H, W), got shape {tuple(t.shape)}")
    return t


def normalize_pixels(
    kpts0: Tensor,
    kpts1: Tensor,
    K0: Any = None,
    K1: Any = None,
    hw0: Any = None,
    hw1: Any = None,
    expected: str = "intrinsics",
    warn: bool = False,
) -> tuple[Tensor, Tensor, str]:
    """Both images' pixels :math:`(B, N, 2)` normalised in float64 and the kind used.

    ``K0``/``K1`` :math:`(B, 3, 3)` or :math:`(3, 3)` give ``"intrinsics"``, else ``hw0``/``hw1``
    (``(H, W)`` or :math:`(B, 2)`) give ``"image"``. ``warn``: a warning where that kind is not
    ``expected`` (a weight fed the other normalisation).

    Raises:
        ValueError: only one of ``K0``/``K1``, neither intrinsics nor image sizes (the message
            names ``expected``, the weight's kind), or a bad matrix or size.
    """
    b = kpts0.shape[0]
    if (K0 is None) != (K1 is None):
        raise ValueError("give both K0 and K1 or neither")
    if K0 is not None and K1 is not None:
        kind = "intrinsics"
        K0 = torch.as_tensor(K0, dtype=torch.float64, device=kpts0.device)
        K1 = torch.as_tensor(K1, dtype=torch.float64, device=kpts0.device)
        K0 = K0.expand(b, 3, 3) if K0.shape in ((3, 3), (1, 3, 3)) else K0
        K1 = K1.expand(b, 3, 3) if K1.shape in ((3, 3), (1, 3, 3)) else K1
        n0 = normalize_with_intrinsics(kpts0.double(), K0, "K0")
        n1 = normalize_with_intrinsics(kpts1.double(), K1, "K1")
    elif hw0 is not None and hw1 is not None:
        kind = "image"
        n0 = normalize_with_image_size(kpts0.double(), _as_hw(hw0, b, "hw0", kpts0.device))
        n1 = normalize_with_image_size(kpts1.double(), _as_hw(hw1, b, "hw1", kpts0.device))
    else:
        raise ValueError(
            "LMCRefiner needs intrinsics K0/K1 (B, 3, 3) or image sizes hw0/hw1 as (H, W) "
            f"to normalise pixel coordinates; this model expects {expected!r}"
        )
    if warn and kind != expected:
        warnings.warn(
            f"this LMCRefiner was trained with {expected!r} normalisation but got "
            f"{'K0/K1' if kind == 'intrinsics' else 'hw0/hw1'} ({kind!r}); results may be poor",
            stacklevel=4,
        )
    return n0, n1, kind
