"""Putative matches between two images' local features: kornia's descriptor matchers and LightGlue.

The putatives are, as the reference, the plain nearest neighbour of every image-0 keypoint
(``matcher="nn"``), or its mutual (``"mnn"``), Lowe-ratio (``"snn"``, ``ratio``) or both
(``"smnn"``: hloc's ``NN-ratio`` with its mutual check) subsets; each putative carries its Lowe
ratio (best / second-best descriptor distance) and whether it is a mutual nearest neighbour,
which the ``ratio``, ``mutual`` and ``adalam`` pruners read.
``"lightglue"``: kornia's ``LightGlue`` (DISK variant, the authors' local weights through
:func:`lmc_kornia.adapters.disk_lightglue`) on DISK features, with its confidence as
``match_scores`` (the ratio and mutual flag of each of its matches from the descriptors too).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from kornia.feature import match_mnn, match_nn
from torch import Tensor

from lmc_kornia.adapters import lightglue_features, lightglue_for_disk
from lmc_kornia.model.features import features_for_matches
from lmc_kornia.model.side import descriptor_cues
from lmc_kornia.twoview.features import detect

MATCHERS = ("nn", "mnn", "snn", "smnn", "lightglue")
_LIGHTGLUE: dict[tuple[str | None, float], Any] = {}


def _lightglue(weights_dir: str | None, filter_threshold: float) -> Any:
    """kornia's DISK-LightGlue with local weights (cached per folder and threshold)."""
    key = (weights_dir, float(filter_threshold))
    if key not in _LIGHTGLUE:
        _LIGHTGLUE[key] = lightglue_for_disk(weights_dir, filter_threshold)
    return _LIGHTGLUE[key]


def lightglue_matches(
    attr0: dict[str, Tensor],
    attr1: dict[str, Tensor],
    hw0: Any,
    hw1: Any,
    filter_threshold: float = 0.1,
    weights_dir: str | None = None,
) -> dict[str, np.ndarray]:
    """LightGlue's matches of two DISK attribute dicts (images ``(H, W)`` ``hw0``, ``hw1``).

    Returns:
        ``idx`` (n, 2), ``match_scores`` (n,) LightGlue's confidences, ``ratio`` (n,) and
        ``mutual`` (n,) bool of each match from the descriptors, ``dist`` (n,) descriptor distance.
    """
    if not 0.0 <= float(filter_threshold) <= 1.0:
        raise ValueError(f"LightGlue's filter_threshold must be in [0, 1], got {filter_threshold}")
    d0, d1 = attr0["desc"].float(), attr1["desc"].float()
    if len(d0) < 1 or len(d1) < 2:
        return {
            "idx": np.zeros((0, 2), np.int64),
            "match_scores": np.zeros(0),
            "ratio": np.zeros(0),
            "mutual": np.zeros(0, bool),
            "dist": np.zeros(0),
        }
    feats = [
        lightglue_features(attr["xy"].float(), d, *(float(v) for v in np.asarray(hw).reshape(2)))
        for attr, d, hw in ((attr0, d0, hw0), (attr1, d1, hw1))
    ]
    with torch.inference_mode():
        out = _lightglue(weights_dir, filter_threshold)({"image0": feats[0], "image1": feats[1]})
    idx = out["matches"][0].long()
    scores = out["scores"][0].float().clamp(0.0, 1.0)
    ratio, mutual = descriptor_cues(d0, d1, idx)
    dist = torch.linalg.vector_norm(d0[idx[:, 0]] - d1[idx[:, 1]], dim=-1)
    return {
        "idx": idx.numpy().astype(np.int64),
        "match_scores": scores.numpy().astype(np.float64),
        "ratio": ratio.numpy().astype(np.float64),
        "mutual": mutual.numpy() > 0,
        "dist": dist.numpy().astype(np.float64),
    }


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
    if matcher == "lightglue":
        raise ValueError("matcher 'lightglue' needs the image sizes: call lightglue_matches")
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
    elif matcher == "smnn":
        keep = out["mutual"] & (out["ratio"] < ratio)
    else:
        return out
    return {k: v[keep] for k, v in out.items()}


def putatives(
    attr0: dict[str, Tensor], attr1: dict[str, Tensor], matches: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """Pixels and LMCNet-F features of matches: ``pixels`` (n, 4), ``image_feats`` (n, 134),
    ``geom_feats`` (n, 2) and the per-match ``ratio``/``mutual`` (and LightGlue's
    ``match_scores``) of :func:`match_attributes` / :func:`lightglue_matches`."""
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
    out = {
        "pixels": pixels.numpy(),
        "image_feats": img_f.numpy(),
        "geom_feats": geo_f.numpy(),
        "ratio": matches["ratio"],
        "mutual": matches["mutual"].astype(np.float32),
    }
    if "match_scores" in matches:
        out["match_scores"] = matches["match_scores"]
    return out


def match_features(
    attr0: dict[str, Tensor], attr1: dict[str, Tensor], hw0: Any, hw1: Any, conf: dict[str, Any]
) -> dict[str, np.ndarray]:
    """The putatives ``conf`` asks for (``matcher``, default ``nn``; ``ratio``; for LightGlue
    ``filter_threshold``, ``lightglue_weights``): :func:`match_attributes` or, for
    ``"lightglue"``, :func:`lightglue_matches` (which needs the image sizes ``hw0``, ``hw1``)."""
    matcher = conf.get("matcher", "nn")
    if matcher != "lightglue":
        return match_attributes(attr0, attr1, matcher, conf.get("ratio", 0.8))
    if hw0 is None or hw1 is None:
        raise ValueError("matcher 'lightglue' needs the image sizes hw0, hw1")
    return lightglue_matches(
        attr0, attr1, hw0, hw1, conf.get("filter_threshold", 0.1), conf.get("lightglue_weights")
    )


def detect_and_match(img0: np.ndarray, img1: np.ndarray, conf: dict[str, Any]) -> dict[str, np.ndarray]:
    """:func:`detect` both images, :func:`match_features`, :func:`putatives` (``conf`` holds
    ``detector``, ``num_features``, ``contrast_threshold``, ``weights``, ``matcher``, ``ratio``,
    and for LightGlue ``filter_threshold``, ``lightglue_weights``)."""
    kw = {
        "detector": conf.get("detector", "opencv_sift"),
        "num_features": conf.get("num_features", 2000),
        "contrast_threshold": conf.get("contrast_threshold", 1e-5),
        "weights": conf.get("weights"),
    }
    a0, a1 = detect(img0, **kw), detect(img1, **kw)
    return putatives(a0, a1, match_features(a0, a1, img0.shape[:2], img1.shape[:2], conf))
