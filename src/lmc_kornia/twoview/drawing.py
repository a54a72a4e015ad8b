"""Figures of matches: kept matches by their labels, or every match coloured by its inlier probability."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lmc_kornia.files import atomic_path


def _side_by_side(i0: np.ndarray, i1: np.ndarray) -> np.ndarray:
    h = max(i0.shape[0], i1.shape[0])
    canvas = np.zeros((h, i0.shape[1] + i1.shape[1], *i0.shape[2:]), np.uint8)
    canvas[: i0.shape[0], : i0.shape[1]] = i0
    canvas[: i1.shape[0], i0.shape[1] :] = i1
    return canvas


def draw_matches(rec: dict[str, Any], kept: np.ndarray, path: str | Path, max_lines: int = 400) -> bool:
    """Both images side by side with the kept matches: label > 0 green, < 0 red, 0/none yellow.

    ``rec`` needs ``image0``, ``image1`` and ``pixels`` (N, 4); returns False (nothing written)
    without them.
    """
    if "image0" not in rec or "pixels" not in rec:
        return False
    i0, i1 = cv2.imread(rec["image0"]), cv2.imread(rec["image1"])
    if i0 is None or i1 is None:
        return False
    canvas = _side_by_side(i0, i1)
    idx = np.flatnonzero(kept)
    if len(idx) > max_lines:
        idx = np.random.default_rng(0).choice(idx, max_lines, replace=False)
    labels = rec.get("labels", np.zeros(len(kept)))
    thick = max(1, round(canvas.shape[0] / 600))
    for i in idx:
        x0, y0, x1, y1 = rec["pixels"][i]
        color = (0, 200, 0) if labels[i] > 0 else (0, 0, 230) if labels[i] < 0 else (0, 220, 220)
        cv2.line(canvas, (int(x0), int(y0)), (int(x1 + i0.shape[1]), int(y1)), color, thick, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), canvas):
            raise OSError(f"could not write {path}")
    return True


def draw_probabilities(
    img0: np.ndarray,
    img1: np.ndarray,
    pixels: np.ndarray,
    probs: np.ndarray,
    path: str | Path,
    title: str = "",
    max_lines: int | None = None,
) -> Path:
    """Both grayscale images with every match coloured by its inlier probability (red 0 → green 1).

    Args:
        img0, img1: ``uint8`` images (H, W); pixels: (N, 4) ``(x0, y0, x1, y1)``; probs: (N,).
        path: the image file to write (its suffix picks the format); title: above the images.
        max_lines: draw a random (seeded) subset of at most this many matches (None: all),
            so that a figure of thousands of matches stays readable.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    canvas = _side_by_side(img0, img1)
    fig, ax = plt.subplots(figsize=(12, 12 * canvas.shape[0] / canvas.shape[1]))
    ax.imshow(canvas, cmap="gray")
    colours = plt.get_cmap("RdYlGn")(probs)
    shown = np.arange(len(probs))
    if max_lines is not None and len(shown) > max_lines:
        shown = np.sort(np.random.default_rng(0).choice(len(shown), max_lines, replace=False))
    for i in shown[np.argsort(probs[shown])]:  # the confident ones drawn last, on top
        x0, y0, x1, y1 = pixels[i]
        ax.plot([x0, x1 + img0.shape[1]], [y0, y1], color=colours[i], lw=0.6, alpha=0.3 + 0.7 * probs[i])
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path
