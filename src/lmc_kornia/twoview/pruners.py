"""Correspondence pruners behind one interface (glue-factory's ``filter`` slot): LMCNet and baselines.

A pruner is called on a :data:`Record` (one pair) and returns the kept matches, a bool
:math:`(N,)`. It declares the record keys it ``needs`` (and ``uses`` when present), so a dataset
that cannot serve it is refused with a clear message before any work, and the robustness study
knows which pruners depend on descriptor cues it cannot make for random outliers.

- :class:`KeepAll` (``none``), :class:`Oracle` (the labels: an upper bound);
- :class:`RatioTest` (Lowe), :class:`MutualNN`: descriptor cues of the putatives;
- :class:`GMS` (OpenCV contrib's ``matchGMS``), :class:`AdaLAM` (kornia's ``AdalamFilter``);
- :class:`RansacOnly`: the robust estimator's inliers on all matches;
- :class:`LMF` (Laplacian Motion Fitting, Algorithm 1) and :class:`LMCNetPruner` (a weight).

``evaluate`` builds each from ``conf/pruner/<name>.yaml`` (``_target_`` and its settings).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import torch

from lmc_kornia.lmf import laplacian_motion_fitting
from lmc_kornia.model.side import SIDE_CHANNELS, pair_thresholds, prefer_learned
from lmc_kornia.refiner import LMCRefiner
from lmc_kornia.runtime import resolve_device
from lmc_kornia.twoview.estimators import PairPose
from lmc_kornia.twoview.geometry import centred_intrinsics, normalize_matches

log = logging.getLogger(__name__)

Record = dict[str, Any]
"""One pair as the pruners see it (NumPy arrays, float64): ``name``; ``xs`` (N, 4) normalised as
``norm`` (``"intrinsics"`` or ``"image"``); optional ``pixels`` (N, 4), ``K0``/``K1``,
``hw0``/``hw1``, ``labels`` (N,) in {+1, −1, 0}, ``R``/``t``, ``ratio``/``mutual`` (N,), LMCNet-F
``image_feats``/``geom_feats``, keypoint ``angle0/1``/``size0/1`` (N,), ``image0``/``image1`` paths."""

#: record keys made from the descriptors of the matches (unknown for random added outliers)
DESCRIPTOR_CUES = ("ratio", "mutual", "image_feats", "geom_feats", "angle0", "angle1", "size0", "size1")


class Pruner:
    """Base: ``needs`` are required record keys (any one of a tuple of alternatives), ``uses``
    optional ones."""

    name = "pruner"
    needs: Sequence[str | tuple[str, ...]] = ("xs",)
    uses: Sequence[str] = ()

    def missing(self, rec: Record) -> list[str]:
        """The needs the record does not meet (empty when it can be served)."""
        out = []
        for need in self.needs:
            alts = need if isinstance(need, tuple) else (need,)
            if not any(k in rec for k in alts):
                out.append(" or ".join(alts))
        return out

    def check(self, rec: Record, dataset: str = "") -> None:
        """Raise ``ValueError`` naming what ``rec`` lacks for this pruner."""
        missing = self.missing(rec)
        if missing:
            raise ValueError(
                f"pruner {self.name!r} needs {missing} of the putative matches, which dataset {dataset!r} "
                "does not provide (descriptor cues come with pairs_file=<pairs file> and its images)"
            )

    def __call__(self, rec: Record) -> np.ndarray:
        raise NotImplementedError


class KeepAll(Pruner):
    """Every putative (the input itself)."""

    name = "none"

    def __call__(self, rec: Record) -> np.ndarray:
        return np.ones(len(rec["xs"]), bool)


class Oracle(Pruner):
    """The labels (+1 kept): the upper bound of any pruner."""

    name = "oracle"
    needs = ("xs", "labels")

    def __call__(self, rec: Record) -> np.ndarray:
        return np.asarray(rec["labels"]) > 0


class RatioTest(Pruner):
    """Lowe's ratio test: best / second-best descriptor distance below ``threshold``."""

    name = "ratio"
    needs = ("xs", "ratio")

    def __init__(self, threshold: float = 0.8) -> None:
        self.threshold = threshold

    def __call__(self, rec: Record) -> np.ndarray:
        return np.asarray(rec["ratio"]) < self.threshold


class MutualNN(Pruner):
    """Mutual nearest neighbours."""

    name = "mutual"
    needs = ("xs", "mutual")

    def __call__(self, rec: Record) -> np.ndarray:
        return np.asarray(rec["mutual"], dtype=bool)


class GMS(Pruner):
    """OpenCV contrib's grid-based motion statistics (``cv2.xfeatures2d.matchGMS``) on the pixels."""

    name = "gms"
    needs = ("xs", "pixels", "hw0", "hw1")

    def __init__(self) -> None:
        if not hasattr(cv2, "xfeatures2d") or not hasattr(cv2.xfeatures2d, "matchGMS"):
            raise ValueError("pruner 'gms' needs OpenCV contrib (pip install opencv-contrib-python-headless)")

    def __call__(self, rec: Record) -> np.ndarray:
        px = rec["pixels"]
        n = len(px)
        hw0, hw1 = rec["hw0"], rec["hw1"]
        kp0 = [cv2.KeyPoint(float(x), float(y), 1.0) for x, y in px[:, :2]]
        kp1 = [cv2.KeyPoint(float(x), float(y), 1.0) for x, y in px[:, 2:]]
        dm = [cv2.DMatch(i, i, 0.0) for i in range(n)]
        good = cv2.xfeatures2d.matchGMS(
            (int(hw0[1]), int(hw0[0])),
            (int(hw1[1]), int(hw1[0])),
            kp0,
            kp1,
            dm,
            withRotation=True,
            withScale=True,
        )
        kept = np.zeros(n, bool)
        kept[[g.queryIdx for g in good]] = True
        return kept


class AdaLAM(Pruner):
    """kornia's AdaLAM on the putatives (each is the NN of one image-0 keypoint).

    Keypoint orientations and scales are used when the record has them, squared Lowe ratios as
    seed scores when it has them (else every match is a seed candidate, ranked at random, seeded),
    the mutual flags when it has them. ``config``: overrides of kornia's default AdaLAM config.
    """

    name = "adalam"
    uses = ("pixels", "hw0", "hw1", "ratio", "mutual", "angle0", "angle1", "size0", "size1")

    def __init__(self, config: dict[str, Any] | None = None, device: Any = "cpu") -> None:
        self.config = dict(config or {})
        self.device = resolve_device(device)

    @staticmethod
    def _pixels(rec: Record) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if "pixels" in rec:
            hw0, hw1 = rec.get("hw0"), rec.get("hw1")
            px = rec["pixels"]
            if hw0 is None or hw1 is None:
                hw0 = hw1 = np.maximum(px.max(0)[[1, 0]], px.max(0)[[3, 2]]) + 1
            return px, np.asarray(hw0), np.asarray(hw1)
        xs = rec["xs"]  # normalised only: a 1000 px frame around them
        lo, hi = xs.min(0), xs.max(0)
        span = max(float((hi - lo).max()), 1e-9)
        frame = np.array([1000.0, 1000.0])
        return (xs - np.r_[lo[:2], lo[:2]]) / span * 1000.0, frame, frame

    def __call__(self, rec: Record) -> np.ndarray:
        from kornia.feature.adalam import AdalamFilter, get_adalam_default_config

        n = len(rec["xs"])
        if n < 2:
            return np.zeros(n, bool)
        px, hw0, hw1 = self._pixels(rec)
        conf: dict[str, Any] = dict(get_adalam_default_config())
        conf["device"] = self.device
        has_ori = all(k in rec for k in ("angle0", "angle1", "size0", "size1"))
        if not has_ori:
            conf["orientation_difference_threshold"] = None
            conf["scale_rate_threshold"] = None
        conf.update(self.config)
        # AdaLAM ranks by squared Lowe ratios (lower is better; seeds need < 0.8²)
        if "ratio" in rec:
            score = np.asarray(rec["ratio"], dtype=np.float64) ** 2
        else:
            score = 0.25 + 0.3 * np.random.default_rng(0).random(n)
        mutual = rec.get("mutual")
        kw: dict[str, Any] = {}
        if has_ori:
            kw = {
                k: torch.from_numpy(rec[v]).float()
                for k, v in (("o1", "angle0"), ("o2", "angle1"), ("s1", "size0"), ("s2", "size1"))
            }
        out = AdalamFilter(
            conf
        ).filter_matches(  # type: ignore[arg-type]
            torch.from_numpy(px[:, :2]).float(),
            torch.from_numpy(px[:, 2:]).float(),
            torch.arange(n),  # each putative i is its own source keypoint, matched to destination i
            torch.from_numpy(score).float(),
            mnn=torch.from_numpy(np.asarray(mutual, dtype=bool)) if mutual is not None else None,
            im1shape=tuple(int(v) for v in hw0),
            im2shape=tuple(int(v) for v in hw1),
            **kw,
        )
        kept = np.zeros(n, bool)
        idx = out[0] if isinstance(out, tuple) else out
        kept[idx[:, 0].cpu().numpy()] = True
        return kept


class RansacOnly(Pruner):
    """The robust estimator's inliers on all matches: an essential matrix where the record is
    calibrated, else a fundamental matrix on pixels (OpenCV RANSAC, ``f_threshold_px``)."""

    name = "ransac_only"
    uses = ("pixels", "K0", "K1", "hw0", "hw1")

    def __init__(self, pose: PairPose, f_threshold_px: float = 3.0) -> None:
        self.pose, self.f_threshold_px = pose, f_threshold_px

    def __call__(self, rec: Record) -> np.ndarray:
        n = len(rec["xs"])
        res = self.pose(rec)
        if res is not None:
            return res["inliers"]
        px = rec.get("pixels")
        if px is None or n < 8:
            return np.zeros(n, bool)
        _, inl = cv2.findFundamentalMat(px[:, :2], px[:, 2:], cv2.FM_RANSAC, self.f_threshold_px, 0.999)
        return inl.ravel() > 0 if inl is not None else np.zeros(n, bool)


class LMF(Pruner):
    """Laplacian Motion Fitting (Algorithm 1): the motion residual below ``threshold``
    (:mod:`lmc_kornia.lmf`)."""

    name = "lmf"

    def __init__(self, k_e: int = 128, eta: float = 10.0, threshold: float = 0.025) -> None:
        self.kw = {"k_e": k_e, "eta": eta, "threshold": threshold}

    def __call__(self, rec: Record) -> np.ndarray:
        xs = torch.from_numpy(np.asarray(rec["xs"])).float()[None]
        return laplacian_motion_fitting(xs, **self.kw)["inliers"][0].numpy()


class LMCNetPruner(Pruner):
    """An :class:`~lmc_kornia.LMCRefiner` (a weight name or path) on a record's coordinates.

    The coordinates are normalised as the checkpoint expects where the record allows; a K^{-1}
    model on pairs without intrinsics gets a plausible K (focal ``pseudo_focal`` x the long side;
    None: warn and feed the record's coordinates as they are). ``threshold``: None for the
    checkpoint's; ``prefilter``, ``turn_search``: :class:`~lmc_kornia.LMCRefiner`'s.
    """

    name = "lmcnet"

    def __init__(
        self,
        checkpoint: str,
        threshold: float | None = None,
        pseudo_focal: float | None = 1.0,
        device: Any = "cpu",
        prefilter: str = "auto",
        turn_search: bool = False,
    ) -> None:
        if not checkpoint:
            raise ValueError(
                "pruner 'lmcnet' needs checkpoint=<name or path> (e.g. pose-v2 or a run's lmc_refiner.pt)"
            )
        if threshold is not None and not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(
                f"lmcnet_threshold is on the inlier probability and must be in [0, 1], got {threshold}"
            )
        self.device = resolve_device(device)
        self.refiner = LMCRefiner.from_pretrained(checkpoint, prefilter=prefilter, turn_search=turn_search)
        self.refiner = self.refiner.eval().to(self.device)
        self.pseudo_focal = pseudo_focal
        if threshold is not None:  # one threshold for every pair
            self.refiner.threshold, self.refiner.threshold_ratio_tested = float(threshold), None
        self.warned = False
        if self.refiner.net.conf.get("image_feats_dim"):
            self.name = "lmcnet (LMCNet-F)"
            self.needs = ("xs", "image_feats", "geom_feats")
        side = self.refiner.net.conf.get("side_info") or []
        if side:  # the side information the weight reads (records carry ratio and mutual)
            self.needs = (*self.needs, *(k for k in side if k != "match_scores"))

    def inputs(self, rec: Record) -> np.ndarray:
        """The record's matches in the checkpoint's coordinates (N, 4)."""
        want = self.refiner.normalization
        if rec["norm"] == want:
            return rec["xs"]
        px = rec.get("pixels")
        if want == "intrinsics" and px is not None and "K0" in rec:
            return normalize_matches(px, rec["K0"], rec["K1"])
        if want == "image" and px is not None and "hw0" in rec:
            return normalize_matches(px, hw0=rec["hw0"], hw1=rec["hw1"])
        if want == "intrinsics" and px is not None and "hw0" in rec and self.pseudo_focal:
            if not self.warned:
                log.info("no intrinsics: lmcnet uses K with focal %.2f x the long side", self.pseudo_focal)
                self.warned = True
            k0, k1 = (centred_intrinsics(rec[k], self.pseudo_focal) for k in ("hw0", "hw1"))
            return normalize_matches(px, k0, k1)
        if not self.warned:
            log.warning(
                "the checkpoint expects %r coordinates but the data gives %r; lmcnet results will be poor",
                want,
                rec["norm"],
            )
            self.warned = True
        return rec["xs"]

    def __call__(self, rec: Record) -> np.ndarray:
        dev = self.device
        xs = torch.from_numpy(self.inputs(rec)).float()[None].to(dev)
        if xs.shape[1] == 0:
            return np.zeros(0, bool)
        feats: dict[str, torch.Tensor] = {}
        if self.refiner.net.conf.get("image_feats_dim"):
            feats = {k: torch.from_numpy(rec[k]).float()[None].to(dev) for k in ("image_feats", "geom_feats")}
        side = self.refiner.net.conf.get("side_info") or []
        present = dict.fromkeys((k for k in SIDE_CHANNELS if k in rec), torch.ones(1, dtype=torch.bool))
        carried = prefer_learned(side, present)
        given = {
            k: torch.from_numpy(np.asarray(rec[k], dtype=np.float32))[None].to(dev)
            for k, c in carried.items()
            if bool(c[0])
        }
        # the refiner's own path after normalisation: side information, the pre-filter, the backend
        with torch.no_grad():
            logits = self.refiner.score_normalized(xs, **feats, **given)
        ref, probs = self.refiner, self.refiner.probabilities(logits)
        every = torch.ones_like(probs, dtype=torch.bool)
        thr = pair_thresholds(ref.threshold, ref.threshold_ratio_tested, every, given, probs.dtype)
        return (probs > thr[:, None])[0].cpu().numpy()
