"""Prepare-time image changes that make posed captures look like internet photos (#25, item 2).

Zoom/crop, tones and JPEG change the keypoints, so they act on the image before detection, and
``K`` with it: a crop at ``(x0, y0)`` of ``w x h`` resized to ``w' x h'`` (pixel centres at
integers, as OpenCV) is ``K' = A K``, ``A = [[sx, 0, (1/2 - x0) sx - 1/2], [0, sy, ...], [0, 0, 1]]``,
``sx = w'/w``; labels computed under ``K'`` stay exact. Written here: kornia's augmentations draw
random batches of tensors; this is one change per image, seeded by its name (resumable caches).
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

_MIN_SIDE = 32


def _range(name: str, value: Any, lo: float, hi: float) -> tuple[float, float]:
    pair = tuple(float(v) for v in value)
    if len(pair) != 2 or not lo <= pair[0] <= pair[1] <= hi:
        raise ValueError(f"augment.{name} must be [lo, hi], lo <= hi, within [{lo}, {hi}]; got {list(value)}")
    return pair  # type: ignore[return-value]


@dataclass(frozen=True)
class ImageLooks:
    """With probability ``prob``: a log-uniform ``zoom`` (:func:`zoom_image`), :func:`tone`, then
    JPEG at a quality in ``jpeg_quality`` (``[100, 100]``: none); a grayscale detector sees colour
    changes only as tones."""

    prob: float = 0.5
    zoom: tuple[float, float] = (0.6, 2.0)
    gamma: tuple[float, float] = (0.6, 1.6)
    contrast: tuple[float, float] = (0.7, 1.3)
    brightness: tuple[float, float] = (-25.0, 25.0)
    jpeg_quality: tuple[float, float] = (25.0, 95.0)
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.prob <= 1:
            raise ValueError(f"augment.prob must be in [0, 1], got {self.prob!r}")
        checks = {
            "zoom": (0.25, 4.0),
            "gamma": (0.2, 5.0),
            "contrast": (0.1, 3.0),
            "brightness": (-128.0, 128.0),
            "jpeg_quality": (1.0, 100.0),
        }
        for name, (lo, hi) in checks.items():
            object.__setattr__(self, name, _range(name, getattr(self, name), lo, hi))

    def draw(self, key: str) -> dict[str, Any] | None:
        """The change of the image named ``key`` (None: left as it is); the same for the same key."""
        rng = np.random.default_rng([int(self.seed), zlib.crc32(key.encode())])
        if rng.random() >= self.prob:
            return None
        lz = np.log(self.zoom)
        lg = np.log(self.gamma)
        return {
            "zoom": float(np.exp(rng.uniform(*lz))),
            "at": [float(v) for v in rng.random(2)],
            "gamma": float(np.exp(rng.uniform(*lg))),
            "contrast": float(rng.uniform(*self.contrast)),
            "brightness": float(rng.uniform(*self.brightness)),
            "jpeg_quality": int(round(rng.uniform(*self.jpeg_quality))),
        }

    def apply(self, img: np.ndarray, K: np.ndarray, key: str) -> tuple[np.ndarray, np.ndarray, str]:
        """``(image', K' = A K, what was done as JSON or "")`` of a grayscale ``uint8`` ``(H, W)``."""
        if img.ndim != 2 or img.dtype != np.uint8:
            raise ValueError(f"augment expects a grayscale uint8 (H, W) image, got {img.dtype} {img.shape}")
        p = self.draw(key)
        if p is None:
            return img, K, ""
        out, A, crop = zoom_image(img, p["zoom"], p["at"])
        p["crop"] = crop
        out = tone(out, p["gamma"], p["contrast"], p["brightness"])
        if p["jpeg_quality"] < 100:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, p["jpeg_quality"]])
            if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
                raise RuntimeError(f"JPEG encoding failed for {key}")
            out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        return out, A @ K, json.dumps(p)


def zoom_image(
    img: np.ndarray, zoom: float, at: tuple[float, float] | list[float]
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """``(image', A (3, 3), [x0, y0, w, h])``: ``zoom > 1`` crops ``1/zoom`` of each side at the
    relative position ``at`` in [0, 1]^2 and enlarges it to ``(H, W)``; ``zoom <= 1`` shrinks the
    whole image by ``zoom``. ``A`` maps the pixels of ``img`` to those of ``image'``."""
    H, W = img.shape[:2]
    if zoom > 1:
        w, h = min(max(round(W / zoom), _MIN_SIDE), W), min(max(round(H / zoom), _MIN_SIDE), H)
        x0, y0 = int(at[0] * (W - w)), int(at[1] * (H - h))
        size, interp = (W, H), cv2.INTER_LINEAR
    else:
        w, h, x0, y0 = W, H, 0, 0
        size, interp = (max(round(W * zoom), _MIN_SIDE), max(round(H * zoom), _MIN_SIDE)), cv2.INTER_AREA
    out = cv2.resize(img[y0 : y0 + h, x0 : x0 + w], size, interpolation=interp)
    sx, sy = size[0] / w, size[1] / h
    A = np.array([[sx, 0.0, (0.5 - x0) * sx - 0.5], [0.0, sy, (0.5 - y0) * sy - 0.5], [0.0, 0.0, 1.0]])
    return out, A, [x0, y0, w, h]


def tone(img: np.ndarray, gamma: float, contrast: float, brightness: float) -> np.ndarray:
    """``contrast (255 (v/255)^gamma - 128) + 128 + brightness``, clipped to ``uint8``."""
    v = 255.0 * (np.arange(256) / 255.0) ** gamma
    lut = np.clip(contrast * (v - 128.0) + 128.0 + brightness, 0, 255).round().astype(np.uint8)
    return cv2.LUT(img, lut)
