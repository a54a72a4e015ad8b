"""Real putative matches with exact labels from known warps of real photographs.

One photograph, a known warp, then SIFT + nearest-neighbour matching as on a user's images, and
each putative labelled from the warp: :func:`static_warp_pair` (a homography and a photometric
change; classification loss only) and :func:`dynamic_warp_pair` (moving patches from another
photograph over a near-static background; DETRAC's label rule, made exact). No library labels
detector-and-matcher output this way, hence this module.
"""

from __future__ import annotations

import glob
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lmc_kornia.data.datasets.sources import putative_record, single
from lmc_kornia.twoview.geometry import centred_intrinsics
from lmc_kornia.twoview.io import read_gray

MAX_SIDE = 640


def load_photo(path: str, max_side: int = MAX_SIDE) -> np.ndarray:
    """A grayscale ``uint8`` photograph, resized so its long side is at most ``max_side``."""
    img = read_gray(path)
    s = max_side / max(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return img


def random_homography(rng: np.random.Generator, hw: tuple[int, int], strength: float = 1.0) -> np.ndarray:
    """A random 3x3 homography mapping image-0 pixels into image 1 (of the same size).

    Rotation up to ``30° * strength``, scale in ``[1 - 0.3 s, 1 + 0.3 s]``, a shift up to
    ``0.1 s`` of the size and a perspective corner jitter up to ``0.15 s`` of the size.
    """
    h, w = hw
    c = np.array([w / 2, h / 2])
    ang = np.deg2rad(rng.uniform(-30, 30) * strength)
    sc = rng.uniform(1 - 0.3 * strength, 1 + 0.3 * strength)
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    moved = (corners - c) @ rot.T * sc + c
    moved += rng.uniform(-0.1, 0.1, size=2) * strength * np.array([w, h])
    moved += rng.uniform(-0.15, 0.15, size=(4, 2)) * strength * np.array([w, h])
    return cv2.getPerspectiveTransform(corners.astype(np.float32), moved.astype(np.float32)).astype(
        np.float64
    )


def photometric(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Random gamma, contrast, brightness, Gaussian blur and pixel noise on a ``uint8`` image."""
    x: np.ndarray = img.astype(np.float32) / 255.0
    x = np.power(x, rng.uniform(0.7, 1.4)).astype(np.float32)
    x = (x - 0.5) * rng.uniform(0.7, 1.3) + 0.5 + rng.uniform(-0.15, 0.15)
    if rng.random() < 0.5:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.5))
    x = x + rng.normal(scale=rng.uniform(0.0, 0.03), size=x.shape).astype(np.float32)
    return (np.clip(x, 0, 1) * 255).astype(np.uint8)


def apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map ``(n, 2)`` points by a homography (points at infinity go far away, never NaN)."""
    p = np.c_[pts, np.ones(len(pts))] @ h.T
    z = np.where(np.abs(p[:, 2:]) < 1e-9, 1e-9, p[:, 2:])
    return p[:, :2] / z


def static_warp_pair(
    rng: np.random.Generator, img: np.ndarray, strength: float = 1.0
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Two views of one photograph related by a random homography.

    Returns:
        ``img0``, ``img1`` (uint8, the size of ``img``) and ``{"H": (3, 3)}`` mapping image-0
        pixels to image-1 pixels.
    """
    h, w = img.shape[:2]
    hom = random_homography(rng, (h, w), strength)
    img1 = cv2.warpPerspective(img, hom, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
    return photometric(rng, img), photometric(rng, img1), {"H": hom}


def static_labels(pixels: np.ndarray, hom: np.ndarray, threshold_px: float) -> np.ndarray:
    """+1 where ``‖H x0 − x1‖ < threshold_px`` else −1, for ``pixels`` (n, 4)."""
    if len(pixels) == 0:
        return np.zeros(0)
    err = np.linalg.norm(apply_h(hom, pixels[:, :2]) - pixels[:, 2:], axis=1)
    return np.where(err < threshold_px, 1.0, -1.0)


def dynamic_warp_pair(
    rng: np.random.Generator, img: np.ndarray, other: np.ndarray, objects: tuple[int, int] = (1, 4)
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """A static-camera pair with independently moving objects cut from ``other``.

    Returns:
        ``img0``, ``img1`` and ``{"H": background homography, "boxes0": (k, 4) object boxes in
        image 0 as x0, y0, x1, y1, "motions": (k, 3, 3) object homographies image 0 → 1,
        "masks0"/"masks1": (k, H, W) bool object supports (later objects on top)}``.
    """
    h, w = img.shape[:2]
    hom = random_homography(rng, (h, w), 0.08)
    bg0 = img
    bg1 = cv2.warpPerspective(img, hom, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    other = cv2.resize(other, (w, h), interpolation=cv2.INTER_AREA)
    img0, img1 = bg0.copy(), bg1.copy()
    k = int(rng.integers(objects[0], objects[1] + 1))
    boxes, motions, masks0, masks1 = [], [], [], []
    for _ in range(k):
        bw, bh = int(rng.uniform(0.12, 0.35) * w), int(rng.uniform(0.12, 0.35) * h)
        sx, sy = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
        x0, y0 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
        patch = other[sy : sy + bh, sx : sx + bw]
        img0[y0 : y0 + bh, x0 : x0 + bw] = patch
        m0 = np.zeros((h, w), bool)
        m0[y0 : y0 + bh, x0 : x0 + bw] = True
        # the object's own motion: about its centre, a rotation, scale and a translation
        c = np.array([x0 + bw / 2, y0 + bh / 2])
        ang = np.deg2rad(rng.uniform(-10, 10))
        s = rng.uniform(0.85, 1.15)
        d = rng.uniform(0.05, 0.2) * max(h, w) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
        a2 = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        mot = np.eye(3)
        mot[:2, :2] = a2
        mot[:2, 2] = c + d - a2 @ c
        canvas = np.zeros((h, w), np.uint8)
        canvas[y0 : y0 + bh, x0 : x0 + bw] = patch
        warped = cv2.warpPerspective(canvas, mot, (w, h), flags=cv2.INTER_LINEAR)
        m1 = cv2.warpPerspective(m0.astype(np.uint8), mot, (w, h), flags=cv2.INTER_NEAREST).astype(bool)
        img1[m1] = warped[m1]
        boxes.append((x0, y0, x0 + bw, y0 + bh))
        motions.append(mot)
        masks0.append(m0)
        masks1.append(m1)
    info = {
        "H": hom,
        "boxes0": np.array(boxes, dtype=np.float64),
        "motions": np.array(motions),
        "masks0": np.array(masks0),
        "masks1": np.array(masks1),
    }
    return photometric(rng, img0), photometric(rng, img1), info


def owner_at(pts: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """Index of the top-most of the ``(k, H, W)`` bool masks under each point ``(n, 2)``
    (pixel rounded, clipped to the image; −1: none)."""
    k, h, w = masks.shape
    xi = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
    own = np.full(len(pts), -1)
    for j in range(k):  # later objects are pasted on top
        own[masks[j, yi, xi]] = j
    return own


def dynamic_labels(pixels: np.ndarray, info: dict[str, Any], threshold_px: float) -> np.ndarray:
    """Labels in {+1, −1, 0} of matches ``pixels`` (n, 4) of a :func:`dynamic_warp_pair`."""
    if len(pixels) == 0:
        return np.zeros(0)
    p0, p1 = pixels[:, :2], pixels[:, 2:]
    o0, o1 = owner_at(p0, info["masks0"]), owner_at(p1, info["masks1"])
    labels = np.where((o0 < 0) & (o1 < 0), 0.0, -1.0)
    for j, mot in enumerate(info["motions"]):
        sel = (o0 == j) & (o1 == j)
        if sel.any():
            ok = np.linalg.norm(apply_h(mot, p0[sel]) - p1[sel], axis=1) < threshold_px
            labels[np.flatnonzero(sel)[ok]] = 1.0
    return labels


def intrinsics_for(rng: np.random.Generator, hw: tuple[int, int]) -> np.ndarray:
    """A plausible pinhole ``K`` (focal 0.7-1.3 x the long side, principal point at the centre)."""
    return centred_intrinsics(hw, rng.uniform(0.7, 1.3))


class WarpsSource:
    """``prepare source=warps``: ``pairs_per_image`` warped pairs of every photograph.

    Args:
        images: glob patterns of the photographs.
        pairs_per_image: pairs made from each.
        mode: ``"static"`` (:func:`static_warp_pair`, K stored) or ``"dynamic"``
            (:func:`dynamic_warp_pair`, moving patches of another photograph).
        strength: of the static homographies; threshold_px: label threshold.
        seed: of every pair's warp (pair k of photograph i: its own seed).
    """

    normalization: str

    def __init__(
        self,
        images: list[str],
        pairs_per_image: int = 10,
        mode: str = "static",
        strength: float = 1.0,
        threshold_px: float = 3.0,
        seed: int = 0,
    ) -> None:
        if mode not in ("static", "dynamic"):
            raise ValueError(f"warp mode must be 'static' or 'dynamic', got {mode!r}")
        if not images:
            raise ValueError("source=warps needs images=[<glob>, ...] (photographs to warp)")
        if int(pairs_per_image) < 1:
            raise ValueError(f"pairs_per_image must be >= 1, got {pairs_per_image}")
        self.patterns, self.pairs_per_image, self.mode = [str(p) for p in images], int(pairs_per_image), mode
        self.strength, self.threshold_px, self.seed = float(strength), float(threshold_px), int(seed)
        self.name = f"warps_{mode}"
        self.normalization = "intrinsics" if mode == "static" else "image"

    def settings(self) -> dict[str, Any]:
        return {"strength": self.strength, "threshold_px": self.threshold_px, "seed": self.seed}

    def jobs(self) -> Iterator[dict[str, Any]]:
        paths: list[str] = []
        for pattern in self.patterns:
            hits = sorted(glob.glob(pattern, recursive=True))
            if not hits:
                raise FileNotFoundError(f"images: pattern {pattern!r} matches no file")
            paths += hits
        for i, path in enumerate(paths):
            for k in range(self.pairs_per_image):
                seed = self.seed * 1_000_003 + i * 1009 + k
                other = paths[
                    (i + 1 + int(np.random.default_rng(seed).integers(max(len(paths) - 1, 1)))) % len(paths)
                ]
                stem = Path(path).parent.name + "_" + Path(path).stem
                yield {"names": [f"{stem}_{k:03d}"], "img0": path, "other": other, "seed": seed}

    def compute(self, job: dict[str, Any], features: dict[str, Any]) -> list:
        rng = np.random.default_rng(job["seed"])
        img = load_photo(job["img0"])
        if self.mode == "static":
            img0, img1, info = static_warp_pair(rng, img, self.strength)
        else:
            img0, img1, info = dynamic_warp_pair(rng, img, load_photo(job["other"]))
        K = intrinsics_for(rng, img.shape[:2])
        data = putative_record(img0, img1, features)
        px = data["pixels"].astype(np.float64)
        if self.mode == "static":
            data["labels"] = static_labels(px, info["H"], self.threshold_px)
            data.update(K0=K, K1=K)
        else:
            data["labels"] = dynamic_labels(px, info, self.threshold_px)
        data["image0"] = job["img0"]
        return single(job["names"][0], data)
