"""Putative matches between two images' local features: kornia's descriptor matchers.

The putatives are, as the reference, the plain nearest neighbour of every image-0 keypoint
(``matcher="nn"``), or its mutual (``"mnn"``) or Lowe-ratio (``"snn"``, ``ratio``) subsets; each
putative carries its Lowe ratio (best / second-best descriptor distance) and whether it is a
mutual nearest neighbour, which the ``ratio``, ``mutual`` and ``adalam`` pruners read.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from kornia.feature import match_mnn, match_nn
from torch import Tensor

from lmc_kornia.model.features import features_for_matches
from lmc_kornia.twoview.features import detect

MATCHERS = ("nn", "mnn", "snn")


def match_attributes(
    attr0: dict[str, Tensor], attr1: dict[str, Tensor], matcher: str = "nn", ratio: float = 0.8
) -> dict[str, np.ndarray]:
    """Putative matches between two attribute dicts (see the module docstring).

    Returns:
        ``idx`` (n, 2) int64 keypoint indices, ``ratio`` (n,) Lowe ratio, ``mutual`` (n,) bool,
        ``dist`` (n,) descriptor distance; empty arrays when either image has under two keypoints.
    """
    if matcher not in MATCHERS:
        raise ValueError(f"unknown matcher {matcher!r}; known: {list(MATCHERS)}")
    d0, d1 = attr0["desc"].float(), attr1["desc"].float()
    if len(d0) < 1 or len(d1) < 2:
        return {
            "idx": np.zeros((0, 2), np.int64),
            "ratio": np.zeros(0),
            "mutual": np.zeros(0, bool),
            "dist": np.zeros(0),
        }
    # one distance matrix for the three matchers (what kornia computes for float32 on its own)
    dm = torch.cdist(d0, d1)
    _, idx = match_nn(d0, d1, dm)
    # the Lowe ratio from exact distances: the matrix's GEMM (‖a‖² + ‖b‖² − 2ab) rounds
    # differently from run to run (MKL's kernels depend on the buffers' alignment), which moved
    # stored ratios by up to 4e-4 between two preparations of the same pair, and by 3e-5 still
    # when only the distances of its two nearest were exact (a near-tie for the second place
    # went either way). The matrix only proposes four candidates; the best two of their exact
    # distances give the ratio
    cand = dm.topk(min(4, len(d1)), dim=1, largest=False).indices
    exact = torch.linalg.vector_norm(d0[:, None] - d1[cand], dim=-1)
    first, second = exact.topk(2, dim=1, largest=False).values.unbind(1)
    r = torch.where(second > 0, first / second.clamp_min(torch.finfo(second.dtype).tiny), 1.0).numpy()
    dist = exact[idx[:, 0], :1]  # to the matched keypoint (the matrix's nearest, cand[:, 0])
    _, mnn_idx = match_mnn(d0, d1, dm)
    mutual = np.zeros(len(d0), bool)
    mutual[mnn_idx[:, 0].numpy()] = True
    i0 = idx[:, 0].numpy()
    out = {
        "idx": idx.numpy().astype(np.int64),
        "ratio": r[i0],
        "mutual": mutual[i0],
        "dist": dist[:, 0].numpy(),
    }
    if matcher == "mnn":
        keep = out["mutual"]
    elif matcher == "snn":
        keep = out["ratio"] < ratio
    else:
        return out
    return {k: v[keep] for k, v in out.items()}


def putatives(
    attr0: dict[str, Tensor], attr1: dict[str, Tensor], matches: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """Pixels and LMCNet-F features of matches: ``pixels`` (n, 4), ``image_feats`` (n, 134),
    ``geom_feats`` (n, 2) and the per-match ``ratio``/``mutual`` of :func:`match_attributes`."""
    idx = torch.from_numpy(matches["idx"])
    if len(idx) == 0:
        return {
            "pixels": np.zeros((0, 4)),
            "image_feats": np.zeros((0, 134)),
            "geom_feats": np.zeros((0, 2)),
            "ratio": np.zeros(0),
            "mutual": np.zeros(0),
        }
    i0, i1 = idx[:, 0], idx[:, 1]
    img_f, geo_f = features_for_matches(attr0, attr1, i0, i1)
    pixels = torch.cat([attr0["xy"][i0], attr1["xy"][i1]], 1)
    return {
        "pixels": pixels.numpy(),
        "image_feats": img_f.numpy(),
        "geom_feats": geo_f.numpy(),
        "ratio": matches["ratio"],
        "mutual": matches["mutual"].astype(np.float32),
    }


def detect_and_match(img0: np.ndarray, img1: np.ndarray, conf: dict[str, Any]) -> dict[str, np.ndarray]:
    """:func:`detect` both images, :func:`match_attributes`, :func:`putatives` (``conf`` holds
    ``detector``, ``num_features``, ``contrast_threshold``, ``matcher``, ``ratio``)."""
    kw = {
        "detector": conf.get("detector", "opencv_sift"),
        "num_features": conf.get("num_features", 2000),
        "contrast_threshold": conf.get("contrast_threshold", 1e-5),
        "weights": conf.get("weights"),
    }
    a0, a1 = detect(img0, **kw), detect(img1, **kw)
    m = match_attributes(a0, a1, conf.get("matcher", "nn"), conf.get("ratio", 0.8))
    return putatives(a0, a1, m)
