"""LMCMatcher: descriptor matching followed by LMCNet, in kornia's matcher slot.

Called as kornia's ``GeometryAwareDescriptorMatcher``, ``matcher(desc1, desc2, lafs1, lafs2,
hw1=..., hw2=...) -> (scores (M, 1), idxs (M, 2))``: kornia's ``DescriptorMatcher`` makes the
putatives, an :class:`~lmc_kornia.LMCRefiner` scores them (with K, or a pseudo-focal K from the
image size; the side information and LMCNet-F features computed from the descriptors and LAFs).
"""

from __future__ import annotations

import copy
import os
from typing import Any

import torch
from kornia.feature import (
    DescriptorMatcher,
    get_laf_center,
    match_mnn,
    match_nn,
    match_smnn,
    match_snn,
)
from torch import Tensor, nn

from lmc_kornia.checks import CHECKS
from lmc_kornia.model.features import SIFT_STATS, features_for_matches, kornia_sift_attributes
from lmc_kornia.model.side import descriptor_cues
from lmc_kornia.refiner import LMCRefiner

#: kornia's DescriptorMatcher modes on a distance matrix computed once: ``(desc1, desc2, th, dm)``
_MATCH = {
    "nn": lambda d1, d2, th, dm: match_nn(d1, d2, dm=dm),
    "mnn": lambda d1, d2, th, dm: match_mnn(d1, d2, dm=dm),
    "snn": lambda d1, d2, th, dm: match_snn(d1, d2, th, dm=dm),
    "smnn": lambda d1, d2, th, dm: match_smnn(d1, d2, th, dm=dm),
}


def _pseudo_k(hw: Any, focal_ratio: float, device: torch.device, name: str = "hw") -> Tensor:
    size = torch.as_tensor(hw, dtype=torch.float64).reshape(-1)
    if size.numel() != 2 or not bool(torch.isfinite(size).all()) or not bool((size > 0).all()):
        raise ValueError(f"{name} must be an image size (H, W) > 0, got {tuple(size.tolist())}")
    h, w = (float(v) for v in size)
    f = focal_ratio * max(h, w)
    return torch.tensor(
        [[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]], dtype=torch.float64, device=device
    )


class LMCMatcher(nn.Module):
    """Descriptor matching + LMCNet with the call of kornia's ``LightGlueMatcher``.

    Args:
        pretrained: a weight name (default ``"pose-v3"``, which reads the ratio and mutual flag
            computed here) or path, or an :class:`LMCRefiner`.
        match_mode: kornia ``DescriptorMatcher`` mode (``"nn"``, ``"snn"``, ``"mnn"``, ``"smnn"``).
        th: its ratio threshold (``snn``/``smnn``).
        threshold: inlier threshold on the probability, one for every pair (None: the weight's own).
        pseudo_focal: K from the image size for ``K^{-1}`` weights without intrinsics.
        backend: :meth:`LMCRefiner.set_backend`'s (``"torch"`` or ``"onnxruntime"``) for a named
            weight; a given refiner keeps its own.
        turn_search: :class:`LMCRefiner`'s (image 2 turned back by 0/90/180/270°, the most
            confident turn kept); None: a given refiner's own setting, else off.

    Example:
        >>> matcher = LMCMatcher(LMCRefiner(channels=8, clusters=4, num_blocks=1, k_e=4))
        >>> d1, d2 = torch.rand(100, 128), torch.rand(120, 128)
        >>> lafs1 = torch.cat([torch.eye(2).repeat(1, 100, 1, 1), torch.rand(1, 100, 2, 1) * 400], -1)
        >>> lafs2 = torch.cat([torch.eye(2).repeat(1, 120, 1, 1), torch.rand(1, 120, 2, 1) * 400], -1)
        >>> scores, idxs = matcher(d1, d2, lafs1, lafs2, hw1=(480, 640), hw2=(480, 640))
        >>> scores.shape[1], idxs.shape[1]
        (1, 2)
    """

    def __init__(
        self,
        pretrained: str | os.PathLike | LMCRefiner = "pose-v3",
        match_mode: str = "nn",
        th: float = 0.8,
        threshold: float | None = None,
        pseudo_focal: float = 1.0,
        backend: str = "torch",
        turn_search: bool | None = None,
    ) -> None:
        super().__init__()
        if threshold is not None and not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"threshold is on the inlier probability and must be in [0, 1], got {threshold}")
        if isinstance(pretrained, LMCRefiner):
            # a shallow copy with its own threshold: the caller's refiner is left as it is
            refiner = copy.copy(pretrained)
            refiner._modules = dict(pretrained._modules)
        else:
            refiner = LMCRefiner.from_pretrained(pretrained, backend=backend)
        self.refiner = refiner
        if threshold is not None:  # one threshold for every pair
            self.refiner.threshold, self.refiner.threshold_ratio_tested = float(threshold), None
        if turn_search is not None:
            self.refiner.turn_search = bool(turn_search)
        self.matcher = DescriptorMatcher(match_mode, th)
        self.pseudo_focal = pseudo_focal
        self.eval()

    def forward(
        self,
        desc1: Tensor,
        desc2: Tensor,
        lafs1: Tensor,
        lafs2: Tensor,
        *,
        hw1: Any = None,
        hw2: Any = None,
        K1: Tensor | None = None,
        K2: Tensor | None = None,
        responses1: Tensor | None = None,
        responses2: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Match and prune.

        Args:
            desc1, desc2: descriptors :math:`(B1, D)`, :math:`(B2, D)`.
            lafs1, lafs2: LAFs :math:`(1, B1, 2, 3)`, :math:`(1, B2, 2, 3)` in pixels.
            hw1, hw2: image sizes ``(H, W)`` (kornia's order), keyword-only.
            K1, K2: :math:`(3, 3)` intrinsics (relative-pose weights), keyword-only.

        Naming: kornia's matcher slot counts images from 1 (``desc1``, ``hw1`` is the first
        image); :class:`~lmc_kornia.LMCRefiner`'s dict counts from 0 (``K0``, ``hw0`` is the first
        image), as kornia's matchers' outputs (``keypoints0``). ``K1`` is the first image here and
        the second there: the refiner refuses a dict holding this slot's ``K2``/``hw2``.
            responses1, responses2: :math:`(B1,)`, :math:`(B2,)` detector responses (LMCNet-F).

        Returns:
            ``scores`` :math:`(M, 1)` inlier probabilities of the kept matches and ``idxs``
            :math:`(M, 2)` their indices into ``desc1``/``desc2`` (kornia's convention).
        """
        for name, desc in (("desc1", desc1), ("desc2", desc2)):
            if not isinstance(desc, Tensor) or desc.dim() != 2 or not desc.is_floating_point():
                shape = tuple(desc.shape) if isinstance(desc, Tensor) else type(desc).__name__
                raise ValueError(f"{name} must be a floating-point (N, D) tensor, got {shape}")
            if CHECKS and not bool(torch.isfinite(desc).all()):
                raise ValueError(f"{name} holds NaN or Inf values")
        if desc1.shape[1] != desc2.shape[1]:
            raise ValueError(f"desc1 and desc2 differ in dimension: {desc1.shape[1]} vs {desc2.shape[1]}")
        for name, laf, desc in (("lafs1", lafs1, desc1), ("lafs2", lafs2, desc2)):
            if not isinstance(laf, Tensor):
                raise ValueError(f"{name} must be a (1, N, 2, 3) tensor, got {type(laf).__name__}")
            if CHECKS and not bool(torch.isfinite(laf).all()):
                raise ValueError(f"{name} holds NaN or Inf values")
            if (
                laf.dim() != 4
                or laf.shape[0] != 1
                or laf.shape[2:] != (2, 3)
                or laf.shape[1] != desc.shape[0]
            ):
                n = desc.shape[0]
                raise ValueError(
                    f"{name} must be (1, N, 2, 3) with N = {n} descriptors, got {tuple(laf.shape)}"
                )
        side = self.refiner.net.conf.get("side_info") or []
        dm = None
        if "ratio" in side or "mutual" in side:  # one distance matrix for the matching and the cues
            dm = torch.cdist(desc1.float(), desc2.float())
            _, idxs = _MATCH[self.matcher.match_mode](desc1, desc2, self.matcher.th, dm)
        else:
            _, idxs = self.matcher(desc1, desc2)
        dev = desc1.device
        if len(idxs) == 0:
            return torch.zeros(0, 1, device=dev), torch.zeros(0, 2, dtype=torch.long, device=dev)
        i0, i1 = idxs[:, 0], idxs[:, 1]
        data: dict[str, Any] = {
            "keypoints0": get_laf_center(lafs1)[0, i0],
            "keypoints1": get_laf_center(lafs2)[0, i1],
        }
        if self.refiner.normalization == "intrinsics":
            if (K1 is None) != (K2 is None):
                raise ValueError("give both K1 and K2 or neither")
            if K1 is None:
                if hw1 is None or hw2 is None:
                    raise ValueError(
                        "a relative-pose weight needs K1/K2, or hw1/hw2 (H, W) for a plausible K"
                    )
                K1 = _pseudo_k(hw1, self.pseudo_focal, dev, "hw1")
                K2 = _pseudo_k(hw2, self.pseudo_focal, dev, "hw2")
            data.update(K0=K1, K1=K2)
        else:
            if hw1 is None or hw2 is None:
                raise ValueError("an image-normalised weight needs hw1/hw2 as (H, W)")
            data.update(hw0=hw1, hw1=hw2)
        if self.refiner.net.conf.get("image_feats_dim"):
            attrs = []
            for laf, desc, resp in ((lafs1, desc1, responses1), (lafs2, desc2, responses2)):
                if resp is None:
                    resp = torch.full((desc.shape[0],), SIFT_STATS["response"][0], device=dev)
                attrs.append(kornia_sift_attributes(laf, resp[None], desc[None]))
            data["image_feats"], data["geom_feats"] = features_for_matches(attrs[0], attrs[1], i0, i1)
        if dm is not None:  # the weight reads the descriptors' evidence
            ratio, mutual = descriptor_cues(desc1, desc2, idxs, dm)
            data.update({k: v for k, v in (("ratio", ratio), ("mutual", mutual)) if k in side})
        out = self.refiner(data)
        keep = out["inliers"]
        return out["inlier_probs"][keep, None], idxs[keep]
