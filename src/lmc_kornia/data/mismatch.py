"""Putative-match sets with per-match labels: the mismatch-removal benchmark format (``data=mismatch``).

Folders like ``rs_mismatch_sift``: ``mats/<id>.mat`` (MATLAB v5) holding ``X`` (N, 2) and ``Y`` (N, 2)
putative-match locations ``(x, y)`` in ``images/<id>_l.*`` and ``images/<id>_r.*``, and
``CorrectIndex`` the 1-based indices of the correct matches. Coordinates are normalised by the
image size (no intrinsics are given), so models trained with ``"image"`` normalisation apply.
``variant``: ``"large"`` (``<id>.mat``), ``"small"`` (``<id>_1.5.mat``, the cleaner sets) or ``"all"``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import lightning as L
import numpy as np
import scipy.io as sio
from torch.utils.data import DataLoader, Dataset

from lmc_kornia.data.collate import pad_collate
from lmc_kornia.data.geometry import pixels_to_unit


def read_mismatch_mat(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(pixels (N, 4), labels (N,) in {+1, −1})`` of one ``.mat`` file.

    Raises:
        KeyError / ValueError: naming the file and the key.
    """
    path = Path(path)
    m = sio.loadmat(str(path))
    for key in ("X", "Y", "CorrectIndex"):
        if key not in m:
            raise KeyError(f"{path}: missing {key!r} (expected X, Y, CorrectIndex)")
    x, y = np.asarray(m["X"], dtype=np.float64), np.asarray(m["Y"], dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2 or x.shape != y.shape:
        raise ValueError(f"{path}: X and Y must both be (N, 2), got {x.shape} and {y.shape}")
    idx = np.asarray(m["CorrectIndex"]).astype(np.int64).ravel() - 1
    if idx.size and (idx.min() < 0 or idx.max() >= len(x)):
        raise ValueError(f"{path}: CorrectIndex must be 1-based indices into the {len(x)} matches")
    labels = -np.ones(len(x))
    labels[idx] = 1.0
    return np.concatenate([x, y], 1), labels


class MismatchPairs(Dataset):
    """The labelled putative sets of one benchmark folder."""

    def __init__(self, root: str | Path, variant: str = "large") -> None:
        self.root = Path(root)
        if not (self.root / "mats").is_dir():
            raise FileNotFoundError(f"{self.root}: no 'mats' folder of .mat files")
        mats = sorted((self.root / "mats").glob("*.mat"))
        keep = {
            "large": lambda p: "_" not in p.stem,
            "small": lambda p: p.stem.endswith("_1.5"),
            "all": lambda p: True,
        }
        if variant not in keep:
            raise ValueError(f"variant must be one of {sorted(keep)}, got {variant!r}")
        self.mats = [p for p in mats if keep[variant](p)]
        if not self.mats:
            raise FileNotFoundError(f"{self.root}/mats: no .mat files for variant {variant!r}")

    def __len__(self) -> int:
        return len(self.mats)

    def _hw(self, pid: str, side: str) -> np.ndarray:
        found = sorted((self.root / "images").glob(f"{pid}_{side}.*"))
        if not found:
            raise FileNotFoundError(f"{self.root}/images: no image {pid}_{side}.* for {pid}")
        img = cv2.imread(str(found[0]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise FileNotFoundError(f"cannot read image {found[0]}")
        return np.array(img.shape[:2], dtype=np.float64)

    def __getitem__(self, i: int) -> dict[str, Any]:
        path = self.mats[i]
        pid = path.stem.split("_")[0]
        px, labels = read_mismatch_mat(path)
        hw0, hw1 = self._hw(pid, "l"), self._hw(pid, "r")
        # MATLAB's 1-based pixel centres to 0-based before the [-1, 1] normalisation
        x0, x1 = pixels_to_unit(px[:, :2] - 1, hw0), pixels_to_unit(px[:, 2:] - 1, hw1)
        return {
            "xs": np.concatenate([x0, x1], 1).astype(np.float32),
            "labels": labels.astype(np.float32),
            "pixels": px.astype(np.float32),
            "hw": hw0.astype(np.float32),
        }


class MismatchDataModule(L.LightningDataModule):
    """``data=mismatch``: one benchmark folder as the validation/test set (``root``, ``variant``)."""

    normalization = "image"

    def __init__(self, root: str, variant: str = "large", batch_size: int = 8, num_workers: int = 0) -> None:
        super().__init__()
        if root is None:
            raise ValueError("data=mismatch needs data.root=<benchmark folder with mats/ and images/>")
        self.root, self.variant, self.batch_size, self.num_workers = root, variant, batch_size, num_workers

    def val_dataloader(self) -> DataLoader:
        return DataLoader(
            MismatchPairs(self.root, self.variant),
            batch_size=self.batch_size,
            num_workers=self.num_workers,
            collate_fn=pad_collate,
        )

    test_dataloader = val_dataloader
