"""Small NumPy two-view helpers shared by the dataset readers and the preparation CLI."""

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
