"""Putative-match sets with per-match labels: the mismatch-removal benchmark format.

Read by ``python -m lmc_kornia.evaluate dataset=mismatch``.

Folders like ``rs_mismatch_sift``: ``mats/<id>.mat`` (MATLAB v5) holding ``X`` (N, 2) and ``Y`` (N, 2)
putative-match locations ``(x, y)`` in ``images/<id>_l.*`` and ``images/<id>_r.*``, and
``CorrectIndex`` the 1-based indices of the correct matches (the Retina ``_a``/``_b`` and the
DTU one-folder-per-scene layouts too, see :class:`MismatchPairs`). Coordinates are normalised by the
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

from lmc_kornia.data.pipeline.base import worker_ignores_sigterm
from lmc_kornia.data.pipeline.collate import pad_collate
from lmc_kornia.twoview.geometry import pixels_to_unit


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
    """The labelled putative sets of one benchmark folder, in any of its three layouts.

    - ``mats/<id>.mat`` (and ``<id>_1.5.mat``) with ``images/<id>_l.*``, ``images/<id>_r.*``
      (RS); ``variant`` picks ``"large"`` (``<id>.mat``), ``"small"`` (``<id>_1.5.mat``) or ``"all"``;
    - ``mats/<id>_<k>.mat`` with ``images/<id>_a.*``, ``images/<id>_b.*`` (Retina; every .mat);
    - one folder per scene holding one ``.mat`` and its two images, sorted by name (DTU).
    """

    def __init__(self, root: str | Path, variant: str = "large") -> None:
        self.root = Path(root)
        keep = {
            "large": lambda p: "_" not in p.stem,
            "small": lambda p: p.stem.endswith("_1.5"),
            "all": lambda p: True,
        }
        if variant not in keep:
            raise ValueError(f"variant must be one of {sorted(keep)}, got {variant!r}")
        if not self.root.is_dir():
            raise FileNotFoundError(f"mismatch benchmark folder not found: {self.root}")
        self.items: list[tuple[Path, Path, Path]] = []
        if (self.root / "mats").is_dir():
            for mat in sorted((self.root / "mats").glob("*.mat")):
                pid = mat.stem.split("_")[0]
                sides = next(
                    (
                        s
                        for s in (("l", "r"), ("a", "b"))
                        if sorted((self.root / "images").glob(f"{pid}_{s[0]}.*"))
                    ),
                    None,
                )
                if sides is None:
                    raise FileNotFoundError(
                        f"{self.root}/images: no image {pid}_l.* or {pid}_a.* for {mat.name}"
                    )
                if sides == ("l", "r") and not keep[variant](mat):
                    continue
                im0 = sorted((self.root / "images").glob(f"{pid}_{sides[0]}.*"))[0]
                found = sorted((self.root / "images").glob(f"{pid}_{sides[1]}.*"))
                if not found:
                    raise FileNotFoundError(f"{self.root}/images: no image {pid}_{sides[1]}.* for {mat.name}")
                self.items.append((mat, im0, found[0]))
        else:
            for scene in sorted(p for p in self.root.iterdir() if p.is_dir()):
                mats = sorted(scene.glob("*.mat"))
                imgs = sorted(
                    p for p in scene.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif")
                )
                if len(mats) == 1 and len(imgs) == 2:
                    self.items.append((mats[0], imgs[0], imgs[1]))
        if not self.items:
            raise FileNotFoundError(
                f"{self.root}: no labelled .mat sets (variant {variant!r}) with their two images"
            )
        self.mats = [m for m, _, _ in self.items]

    def __len__(self) -> int:
        return len(self.items)

    @staticmethod
    def _size(path: Path) -> np.ndarray:
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise FileNotFoundError(f"cannot read image {path}")
        return np.array(img.shape[:2], dtype=np.float64)

    def __getitem__(self, i: int) -> dict[str, Any]:
        path, im0, im1 = self.items[i]
        px, labels = read_mismatch_mat(path)
        hw0, hw1 = self._size(im0), self._size(im1)
        # MATLAB's 1-based pixel centres to 0-based before the [-1, 1] normalisation
        x0, x1 = pixels_to_unit(px[:, :2] - 1, hw0), pixels_to_unit(px[:, 2:] - 1, hw1)
        return {
            "xs": np.concatenate([x0, x1], 1).astype(np.float32),
            "labels": labels.astype(np.float32),
            "pixels": (px - 1).astype(np.float32),  # 0-based pixels, as every other source
            "hw0": hw0.astype(np.float32),
            "hw1": hw1.astype(np.float32),
            "name": f"{path.parent.name}_{path.stem}" if path.parent.name != "mats" else path.stem,
            "image0": str(im0),
            "image1": str(im1),
        }


class MismatchDataModule(L.LightningDataModule):
    """``evaluate dataset=mismatch``: one benchmark folder as the test set (``root``, ``variant``)."""

    normalization = "image"

    def __init__(self, root: str, variant: str = "large", batch_size: int = 8, num_workers: int = 0) -> None:
        super().__init__()
        if root is None:
            raise ValueError(
                "dataset=mismatch needs dataset.datamodule.root=<folder with mats/ + images/, or scenes>"
            )
        self.root, self.variant, self.batch_size, self.num_workers = root, variant, batch_size, num_workers

    def val_dataloader(self) -> DataLoader:
        return DataLoader(
            MismatchPairs(self.root, self.variant),
            batch_size=self.batch_size,
            num_workers=self.num_workers,
            collate_fn=pad_collate,
            worker_init_fn=worker_ignores_sigterm,
        )

    test_dataloader = val_dataloader
