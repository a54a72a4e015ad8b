"""Small NumPy two-view helpers shared by the dataset readers, the preparation CLI and evaluation."""

from __future__ import annotations

import numpy as np


def skew(t: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[t]ₓ`` (3, 3) of a 3-vector."""
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``E = [t/‖t‖]ₓ R`` (3, 3) for ``X₁ = R X₀ + t``, so that ``x₁ᵀ E x₀ = 0``."""
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return skew(t / max(float(np.linalg.norm(t)), 1e-12)) @ np.asarray(R, dtype=np.float64)


def pixels_to_camera(pixels: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``K^{-1} [u, v, 1]``: pixels (n, 2) → normalised camera coordinates (n, 2)."""
    return (np.c_[pixels, np.ones(len(pixels))] @ np.linalg.inv(K).T)[:, :2]


def pixels_to_unit(pixels: np.ndarray, hw: np.ndarray | tuple[float, float]) -> np.ndarray:
    """Pixels (n, 2) to ``[-1, 1]`` by the image size ``hw = (H, W)``: ``2u/(W−1) − 1``, ``2v/(H−1) − 1``.

    The NumPy twin of :func:`lmc_kornia.normalization.normalize_with_image_size`.
    """
    h, w = float(hw[0]), float(hw[1])
    return pixels * np.array([2.0 / (w - 1), 2.0 / (h - 1)]) - 1.0


def centred_intrinsics(hw: np.ndarray | tuple[float, float], focal_ratio: float) -> np.ndarray:
    """A pinhole ``K`` (3, 3) with focal ``focal_ratio`` x the long side of ``hw = (H, W)`` and
    the principal point at the image centre."""
    h, w = float(hw[0]), float(hw[1])
    f = focal_ratio * max(h, w)
    return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])


def normalize_matches(
    pixels: np.ndarray,
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
    hw0: np.ndarray | None = None,
    hw1: np.ndarray | None = None,
) -> np.ndarray:
    """Matches in pixels (n, 4) to the network's coordinates (n, 4): ``K^{-1}`` when ``K0``/``K1``
    are given (the relative-pose setting), else ``[-1, 1]`` by the image sizes ``hw0``/``hw1``."""
    if K0 is not None and K1 is not None:
        return np.c_[pixels_to_camera(pixels[:, :2], K0), pixels_to_camera(pixels[:, 2:], K1)]
    if hw0 is None or hw1 is None:
        raise ValueError("normalize_matches needs K0 and K1, or hw0 and hw1")
    return np.c_[pixels_to_unit(pixels[:, :2], hw0), pixels_to_unit(pixels[:, 2:], hw1)]


def point_to_line_distance(xs: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Mean distance of each correspondence ``(n, 4)`` to its two epipolar lines under ``E``."""
    h0 = np.c_[xs[:, :2], np.ones(len(xs))]
    h1 = np.c_[xs[:, 2:], np.ones(len(xs))]
    l1 = h0 @ E.T
    l0 = h1 @ E
    alg = np.abs((h1 * l1).sum(1))
    d1 = alg / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = alg / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return 0.5 * (d0 + d1)


def epipolar_labels(
    pixels: np.ndarray, K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray, threshold_px: float
) -> np.ndarray:
    """Labels (n,) of pixel matches (n, 4) under a known pose: +1 when the mean
    point-to-epipolar-line distance (in pixels, ``F = K1^{-T} [t]ₓ R K0^{-1}``) is below
    ``threshold_px``, else −1."""
    if len(pixels) == 0:
        return np.zeros(0)
    f = np.linalg.inv(K1).T @ essential_from_pose(R, t) @ np.linalg.inv(K0)
    return np.where(point_to_line_distance(pixels, f) < threshold_px, 1.0, -1.0)
