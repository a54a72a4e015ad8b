"""DAVIS 2016 video segmentation as dynamic-scene pairs: ``prepare source=davis``.

``root`` holds ``JPEGImages/<res>/<seq>/*.jpg`` and the binary foreground masks
``Annotations/<res>/<seq>/*.png`` (``res`` 480p, or the first resolution folder found). A pair is
two frames ``gap`` apart; a match is labelled by the paper's dynamic-scene rule with the
foreground as the moving object: both ends on the foreground +1, foreground to background −1,
background to background 0 (ignored). Coordinates are normalised by the image size.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from lmc_kornia.data.datasets.sources import putative_record, single
from lmc_kornia.data.datasets.warps import owner_at
from lmc_kornia.twoview.io import read_gray


def davis_labels(pixels: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> np.ndarray:
    """Labels (n,) of pixel matches (n, 4) from the two frames' foreground masks (uint8, > 127 is
    foreground)."""
    if len(pixels) == 0:
        return np.zeros(0)
    a = owner_at(pixels[:, :2], (mask0 > 127)[None]) == 0
    b = owner_at(pixels[:, 2:], (mask1 > 127)[None]) == 0
    return np.where(a & b, 1.0, np.where(a | b, -1.0, 0.0))


class DavisSource:
    """``prepare source=davis`` (see the module docstring).

    Args:
        root: the DAVIS folder; sequences: only these (None: all); gap: frames apart (>= 1).
    """

    name = "davis"
    normalization = "image"

    def __init__(self, root: str, sequences: list[str] | None = None, gap: int = 1) -> None:
        if root is None:
            raise ValueError("source=davis needs root=<DAVIS folder with JPEGImages/ and Annotations/>")
        if int(gap) < 1:
            raise ValueError(f"gap must be >= 1 (frames between the two images of a pair), got {gap}")
        self.root, self.sequences, self.gap = Path(root), (list(sequences) if sequences else None), int(gap)

    def settings(self) -> dict[str, Any]:
        return {"gap": self.gap}

    def jobs(self) -> Iterator[dict[str, Any]]:
        root = self.root
        if not (root / "JPEGImages").is_dir() or not (root / "Annotations").is_dir():
            raise FileNotFoundError(f"DAVIS root must hold JPEGImages/ and Annotations/: {root}")
        res = (
            "480p"
            if (root / "JPEGImages" / "480p").is_dir()
            else sorted(p.name for p in (root / "JPEGImages").iterdir())[0]
        )
        for seq_dir in sorted(p for p in (root / "JPEGImages" / res).iterdir() if p.is_dir()):
            if self.sequences and seq_dir.name not in set(self.sequences):
                continue
            frames = sorted(seq_dir.glob("*.jpg"))
            for f0, f1 in zip(frames, frames[self.gap :], strict=False):
                m0 = root / "Annotations" / res / seq_dir.name / f"{f0.stem}.png"
                m1 = root / "Annotations" / res / seq_dir.name / f"{f1.stem}.png"
                for m in (m0, m1):
                    if not m.is_file():
                        raise FileNotFoundError(f"DAVIS mask not found: {m}")
                yield {
                    "names": [f"{seq_dir.name}_{f0.stem}_{f1.stem}"],
                    "img0": str(f0),
                    "img1": str(f1),
                    "mask0": str(m0),
                    "mask1": str(m1),
                }

    def compute(self, job: dict[str, Any], features: dict[str, Any]) -> list:
        data = putative_record(read_gray(job["img0"]), read_gray(job["img1"]), features)
        data["labels"] = davis_labels(
            data["pixels"].astype(np.float64), read_gray(job["mask0"]), read_gray(job["mask1"])
        )
        data.update(image0=job["img0"], image1=job["img1"])
        return single(job["names"][0], data)
