"""Turn search: score a pair with image 1 turned back by 0, 90, 180 and 270 degrees.

A photo whose EXIF orientation was not applied is turned in-plane by a multiple of 90°. LMCNet's
weights are trained on upright pairs and lose such pairs (docs/training.md, "In-plane turns"),
while a rotation-invariant matcher (SIFT) still finds their matches. Turn search runs the network
on image 1's coordinates turned by each multiple of 90° about the origin of the network's
coordinates (the optical axis for ``K^{-1}`` weights, the image centre for image-normalised ones,
where a 90° turn of an image with its size swapped is exactly this rotation of its ``[-1, 1]``
coordinates), and keeps, per pair, the turn whose most confident matches are most confident: the
mean of the top :data:`TOP_K` logits. A turn other than 0 must beat the upright one by
:data:`UPRIGHT_MARGIN`. No library chooses among candidate frames by a network's own confidence,
so this is written here; the constants were selected on the validation scenes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from lmc_kornia.model.features import wrap_angle

#: the candidate turns of image 1, degrees
TURNS_DEG = (0, 90, 180, 270)
#: the confidence of a turn: the mean of this many largest logits (fewer where a pair has fewer)
TOP_K = 20
#: a turn other than 0 is kept only where its confidence beats the upright one by this (logits)
UPRIGHT_MARGIN = 0.5


def turn_matrix(deg: int) -> Tensor:
    """The exact :math:`(2, 2)` rotation ``[[cos, -sin], [sin, cos]]`` of a multiple of 90°.

    Raises:
        ValueError: an angle that is not a multiple of 90.
    """
    if int(deg) != deg or int(deg) % 90:
        raise ValueError(f"a turn is a multiple of 90 degrees, got {deg}")
    c, s = (round(math.cos(math.radians(deg))), round(math.sin(math.radians(deg))))
    return torch.tensor([[c, -s], [s, c]], dtype=torch.float64)


def turn_image1(xs: Tensor, deg: int) -> Tensor:
    """Correspondences :math:`(B, N, 4)` with image 1's point ``x1`` replaced by ``R(deg) x1``."""
    rot = turn_matrix(deg).to(xs)
    return torch.cat([xs[..., :2], xs[..., 2:4] @ rot.T, xs[..., 4:]], -1)


def turn_geom_feats(geom_feats: Tensor, deg: int) -> Tensor:
    """LMCNet-F's geometry features :math:`(B, N, 2)` (orientation difference in radians, log
    scale ratio) for image 1 turned by ``R(deg)``: its keypoints' orientations (OpenCV's
    ``KeyPoint.angle``) grow by ``deg``, so the difference ``angle0 - angle1`` falls by ``deg``,
    wrapped to ``(-pi, pi]``."""
    dang = wrap_angle(geom_feats[..., 0] - math.radians(deg))
    return torch.stack([dang, geom_feats[..., 1]], -1)


def turn_confidence(logits: Tensor, mask: Tensor, top_k: int = TOP_K) -> Tensor:
    """The mean of the ``top_k`` largest logits of each item's real rows: :math:`(B, N)` → :math:`(B,)`
    (``-inf`` for an item with no rows)."""
    k = min(top_k, logits.shape[1])
    if k == 0:
        return logits.new_full(logits.shape[:1], float("-inf"))
    top = torch.where(mask, logits, float("-inf")).topk(k, dim=1).values
    real = torch.isfinite(top)
    count = real.sum(1)
    mean = torch.where(real, top, 0.0).sum(1) / count.clamp_min(1)
    return torch.where(count > 0, mean, float("-inf"))


def pick_turns(confidence: Tensor, margin: float = UPRIGHT_MARGIN) -> Tensor:
    """Index into :data:`TURNS_DEG` per item from confidences :math:`(T, B)` (row 0 upright):
    the most confident turn where it beats the upright one by more than ``margin``, else 0."""
    best = confidence.argmax(0)
    gain = confidence.gather(0, best[None])[0] - confidence[0]
    return torch.where(gain > margin, best, torch.zeros_like(best))


def search_turns(
    score: Callable[..., Tensor],
    xs: Tensor,
    mask: Tensor | None,
    image_feats: Tensor | None = None,
    geom_feats: Tensor | None = None,
    **cues: Tensor | None,
) -> tuple[Tensor, Tensor]:
    """Turn search around an upright scorer ``score(xs, mask, image_feats, geom_feats, **cues)``.

    All four turns run as one batch of :math:`4B` items, sharing their graph: a turn of image 1
    about the origin is an isometry of the 4-D correspondences, so it changes neither the kNN
    graph (up to ties among neighbours) nor the Laplacian's eigenpairs (:func:`shared_eigenpairs`).
    Returns the logits :math:`(B, N)` of each item's kept turn and ``turn1`` :math:`(B,)`: the
    angle (degrees, 0/90/180/270, in ``R(θ)``'s sense: with y down, 90 is clockwise on screen) by
    which image 1 looks turned against image 0; its scores are those of ``R(-turn1) x1``.
    """
    b, n = xs.shape[:2]
    t = len(TURNS_DEG)
    m = torch.ones(b, n, dtype=torch.bool, device=xs.device) if mask is None else mask
    xs_all = torch.cat([turn_image1(xs, deg) for deg in TURNS_DEG])
    geom_all = None if geom_feats is None else torch.cat([turn_geom_feats(geom_feats, d) for d in TURNS_DEG])
    rep = {k: None if v is None else v.repeat(t, *([1] * (v.dim() - 1))) for k, v in cues.items()}
    feats = None if image_feats is None else image_feats.repeat(t, 1, 1)
    masks = None if mask is None else m.repeat(t, 1)
    logits = score(xs_all, masks, feats, geom_all, shared=t, **rep).reshape(t, b, n)
    pick = pick_turns(torch.stack([turn_confidence(lg, m) for lg in logits]))
    kept = logits.gather(0, pick[None, :, None].expand(1, b, n))[0]
    applied = torch.tensor(TURNS_DEG, device=xs.device)[pick]
    return kept, (-applied) % 360


def shared_eigenpairs(net: Any, xs: Tensor, mask: Tensor | None, shared: int) -> dict[str, Tensor]:
    """``eigvals``/``eigvecs`` for a batch :math:`(B, N, 4)` of ``shared`` turned copies of its
    first ``B / shared`` items: solved for those and repeated (``{}`` for one copy, or a
    ``spectral="solve"`` network, which has none)."""
    if shared <= 1 or net.conf["spectral"] != "eig":
        return {}
    b = xs.shape[0] // shared
    vals, vecs = net.graph_inputs(xs[:b], None if mask is None else mask[:b])
    return {"eigvals": vals.repeat(shared, 1), "eigvecs": vecs.repeat(shared, 1, 1)}
