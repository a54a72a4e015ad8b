"""Robust relative-pose estimators behind one interface (glue-factory's ``solver`` slot).

An estimator is called on calibrated matches ``x0``, ``x1`` :math:`(n, 2)` and returns
``{"success", "R", "t", "inliers"}`` (``X_1 = R X_0 + t``, unit ``t``; None when it failed):
:class:`OpenCVEstimator` (``findEssentialMat``, ``recoverPose`` on every candidate E) and
:class:`PoselibEstimator`. :func:`preset_threshold` gives the reference's ``sun3d`` and ``yfcc``
thresholds; ``evaluate`` builds an estimator from ``conf/estimator/<name>.yaml``.
"""

from __future__ import annotations

import logging
from typing import Any, Protocol

import cv2
import numpy as np

from lmc_kornia.twoview.geometry import normalize_matches

log = logging.getLogger(__name__)

PRESETS = {"yfcc": (None, 0.99999), "sun3d": (1e-3, 0.99)}


def failed(n: int) -> dict[str, Any]:
    """The result of an estimate that found no pose for ``n`` matches."""
    return {"success": False, "R": None, "t": None, "inliers": np.zeros(n, bool)}


class Estimator(Protocol):
    """``(x0, x1, threshold=None, confidence=None) -> {"success", "R", "t", "inliers"}`` (see the
    module docstring; None: the estimator's own setting). A seeded estimator (a ``seed``
    attribute) also takes ``seed=`` per call: :class:`PairPose` ``repeats``."""

    def __call__(
        self, x0: np.ndarray, x1: np.ndarray, threshold: float | None = None, confidence: float | None = None
    ) -> dict[str, Any]: ...


class OpenCVEstimator:
    """OpenCV's essential-matrix RANSAC (or USAC_MAGSAC) and ``recoverPose`` on every candidate.

    Args:
        method: ``"ransac"`` or ``"usac_magsac"``.
        threshold: inlier threshold in normalised coordinates (a call may override it);
        confidence, max_iters: of the RANSAC loop.
        seed: OpenCV's RANSAC samples with a generator of its own, seeded alike on every call (an
            estimate is a function of its input); a seed ``s > 0`` hands it the matches in the
            order of permutation ``s`` instead, a different draw of the same estimator (0 or
            None: as given; a call may override it). :class:`PairPose` ``repeats`` averages over
            such draws.

    Example:
        >>> est = OpenCVEstimator("ransac", threshold=1e-3)
        >>> x0 = np.random.default_rng(0).uniform(-0.5, 0.5, (100, 2))
        >>> est(x0, x0 + [0.05, 0.0])["inliers"].shape
        (100,)
    """

    METHODS = {"ransac": cv2.RANSAC, "usac_magsac": cv2.USAC_MAGSAC}

    def __init__(
        self,
        method: str = "ransac",
        threshold: float = 1e-3,
        confidence: float = 0.99,
        max_iters: int = 10000,
        seed: int | None = 0,
    ) -> None:
        if method not in self.METHODS:
            raise ValueError(f"estimator.method must be one of {list(self.METHODS)}, got {method!r}")
        self.method, self.threshold, self.confidence = method, threshold, confidence
        self.max_iters, self.seed = max_iters, seed

    def __call__(
        self,
        x0: np.ndarray,
        x1: np.ndarray,
        threshold: float | None = None,
        confidence: float | None = None,
        seed: int | None = None,
    ) -> dict[str, Any]:
        n = len(x0)
        if n < 5:
            return failed(n)
        x0, x1 = np.ascontiguousarray(x0, np.float64), np.ascontiguousarray(x1, np.float64)
        thr = self.threshold if threshold is None else threshold
        prob = self.confidence if confidence is None else confidence
        seed = self.seed if seed is None else seed
        order = np.random.default_rng(seed).permutation(n) if seed else None
        if order is not None:
            x0, x1 = x0[order], x1[order]
        try:
            E, inl = cv2.findEssentialMat(
                x0, x1, np.eye(3), method=self.METHODS[self.method], prob=prob,
                threshold=thr, maxIters=self.max_iters,
            )  # fmt: skip
        except cv2.error as err:  # OpenCV's 5-point solver asserts on degenerate samples
            log.debug("findEssentialMat failed (%s): counted as a failed estimate", str(err).splitlines()[-1])
            return failed(n)
        if E is None or inl is None or E.shape[0] % 3:
            return failed(n)
        best: tuple[int, np.ndarray, np.ndarray] | None = None
        for k in range(E.shape[0] // 3):  # every candidate, scored by its cheirality-consistent inliers
            good, R, t, _ = cv2.recoverPose(E[3 * k : 3 * k + 3], x0, x1, np.eye(3), mask=inl.copy())
            if best is None or good > best[0]:
                best = (int(good), R, t.ravel())
        assert best is not None
        inliers = inl.ravel() > 0
        if order is not None:
            inliers = inliers[np.argsort(order)]  # back in the caller's order
        return {"success": True, "R": best[1], "t": best[2], "inliers": inliers}


class PoselibEstimator:
    """poselib's relative-pose RANSAC (LO-RANSAC with bundle refinement) on calibrated matches.

    Args: as :class:`OpenCVEstimator` (the threshold is poselib's ``max_epipolar_error``).

    Raises:
        ImportError: poselib is not installed (``pip install poselib``).
    """

    def __init__(self, threshold: float = 1e-3, confidence: float = 0.99, max_iters: int = 10000) -> None:
        try:
            import poselib
        except ImportError as err:
            raise ImportError(
                "the poselib estimator needs the poselib package (pip install poselib)"
            ) from err
        self._poselib = poselib
        self.threshold, self.confidence, self.max_iters = threshold, confidence, max_iters

    def __call__(
        self, x0: np.ndarray, x1: np.ndarray, threshold: float | None = None, confidence: float | None = None
    ) -> dict[str, Any]:
        n = len(x0)
        if n < 5:
            return failed(n)
        cam = {"model": "PINHOLE", "width": 2, "height": 2, "params": [1.0, 1.0, 0.0, 0.0]}
        opts = {
            "max_epipolar_error": self.threshold if threshold is None else threshold,
            "success_prob": self.confidence if confidence is None else confidence,
            "max_iterations": self.max_iters,
        }
        pose, info = self._poselib.estimate_relative_pose(x0, x1, cam, cam, opts, {})
        inl = np.asarray(info.get("inliers", []), dtype=bool)
        if inl.sum() < 5:
            return failed(n)
        return {
            "success": True,
            "R": np.array(pose.R, np.float64),
            "t": np.array(pose.t, np.float64).ravel(),
            "inliers": inl,
        }


def preset_threshold(
    preset: str,
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
    hw0: np.ndarray | None = None,
    hw1: np.ndarray | None = None,
    yfcc_threshold_px: float = 1.0,
) -> tuple[float, float]:
    """The inlier threshold in normalised coordinates and the confidence of a preset for one pair.

    ``yfcc``: ``yfcc_threshold_px`` pixels once the pair is rescaled to a 1600 px long side (needs
    K and the image sizes; 1e-3 without them); ``sun3d``: 1e-3.
    """
    if preset not in PRESETS:
        raise ValueError(f"estimator preset must be one of {sorted(PRESETS)}, got {preset!r}")
    thr, conf = PRESETS[preset]
    if thr is None:
        if K0 is not None and K1 is not None and hw0 is not None and hw1 is not None:
            f = 0.25 * (K0[0, 0] + K0[1, 1] + K1[0, 0] + K1[1, 1])
            scale = 1600.0 / max(float(np.max(hw0)), float(np.max(hw1)))
            thr = yfcc_threshold_px / (f * scale)
        else:
            thr = 1e-3
    return thr, conf


def calibrated(rec: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """A record's matches in calibrated coordinates ``(x0, x1)``, or None when no intrinsics are known."""
    if rec["norm"] == "intrinsics":
        return rec["xs"][:, :2], rec["xs"][:, 2:]
    if "pixels" in rec and "K0" in rec:
        x = normalize_matches(rec["pixels"], rec["K0"], rec["K1"])
        return x[:, :2], x[:, 2:]
    return None


class PairPose:
    """The relative pose of a record's (kept) matches: an estimator with a threshold preset.

    Args:
        estimator: an :data:`Estimator`; preset: ``"sun3d"`` or ``"yfcc"``; threshold,
            confidence: override the preset's (None: the preset's); yfcc_threshold_px: see
            :func:`preset_threshold`.
        repeats: estimates per pair, with the seeds ``seed, seed + 1, ...`` of an estimator that
            has a ``seed`` (:meth:`seeds`): a pose AUC averaged over them is less noisy.
    """

    def __init__(
        self,
        estimator: Estimator,
        preset: str = "sun3d",
        threshold: float | None = None,
        confidence: float | None = None,
        yfcc_threshold_px: float = 1.0,
        repeats: int = 1,
    ) -> None:
        if preset not in PRESETS:
            raise ValueError(f"estimator preset must be one of {sorted(PRESETS)}, got {preset!r}")
        if int(repeats) < 1:
            raise ValueError(f"estimator.repeats must be >= 1, got {repeats}")
        if int(repeats) > 1 and getattr(estimator, "seed", None) is None:
            raise ValueError(
                f"estimator.repeats={repeats} needs an estimator with a seed (estimator=ransac|usac_magsac "
                f"with estimator.seed set); {type(estimator).__name__} has none"
            )
        self.estimator, self.preset, self.repeats = estimator, preset, int(repeats)
        self.threshold, self.confidence, self.yfcc_threshold_px = threshold, confidence, yfcc_threshold_px

    def seeds(self) -> list[int | None]:
        """The estimator seed of each repeat (``[None]``: one estimate with the estimator as it is)."""
        if self.repeats == 1:
            return [None]
        base = int(self.estimator.seed)  # type: ignore[attr-defined]
        return list(range(base, base + self.repeats))

    def __call__(
        self, rec: dict[str, Any], kept: np.ndarray | None = None, seed: int | None = None
    ) -> dict[str, Any] | None:
        """The estimate (``seed``: that draw of a seeded estimator), or None for a record without
        intrinsics."""
        cal = calibrated(rec)
        if cal is None:
            return None
        thr, conf = preset_threshold(
            self.preset, rec.get("K0"), rec.get("K1"), rec.get("hw0"), rec.get("hw1"), self.yfcc_threshold_px
        )
        thr = thr if self.threshold is None else float(self.threshold)
        conf = conf if self.confidence is None else float(self.confidence)
        x0, x1 = cal
        if kept is not None:
            x0, x1 = x0[kept], x1[kept]
        draw = {} if seed is None else {"seed": seed}
        return self.estimator(x0, x1, threshold=thr, confidence=conf, **draw)
