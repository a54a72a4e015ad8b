"""YFCC100M and SUN3D from the OANet HDF5 dumps users already hold (``data=yfcc|sun3d``).

Files ``{name}-sift-2000-{train,val,test}.hdf5`` in ``root``; top-level groups ``xs ys Rs ts
ratios mutuals cx1s cy1s cx2s cy2s f1s f2s``, one float32 dataset per pair named ``"0"``,
``"1"``, ...: ``xs`` (1, n, 4) calibrated correspondences, ``ys`` (n, 1) (or (n, 2), first
column) the squared symmetric epipolar distance of each, ``Rs`` (3, 3), ``ts`` (3, 1).

Labels by a configurable rule: ``"oanet"`` (``ys < 1e-4``) or ``"reference"`` (the LMCNet
authors': mean point-to-epipolar-line distance, computed from xs, R, t, below 1e-2). The
virtual correspondences of the geometric loss are OANet's: a 20 x 20 grid over [-1, 1) in
normalised coordinates in both images, corrected onto the true epipolar geometry. Files are
opened lazily, once per DataLoader worker. The dumps hold no descriptors: they train the
coordinates-only model.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from torch.utils.data import Dataset

from lmc_kornia.data.datasets.sources import putative_record, single
from lmc_kornia.data.pipeline.base import SplitDataModule
from lmc_kornia.data.pipeline.cache import LazyFile
from lmc_kornia.data.pipeline.stream import Draw, item_index
from lmc_kornia.twoview.geometry import (
    epipolar_labels,
    essential_from_pose,
    normalized_virtual_grid,
    point_to_line_distance,
)
from lmc_kornia.twoview.io import read_gray

OANET_GROUPS = ("xs", "ys", "Rs", "ts")
LABEL_RULES = ("oanet", "reference")


class OANetPairs(LazyFile, Dataset):
    """Pairs of one OANet dump file, read lazily (the file is opened once per worker process).

    Args:
        path: the ``.hdf5`` file.
        label_rule: ``"oanet"`` or ``"reference"``; threshold: its threshold (default 1e-4 / 1e-2).
        max_points: optional cap on the correspondences per pair (random subset; None keeps all).

    Raises:
        FileNotFoundError / KeyError / ValueError: naming the file and the key.
    """

    def __init__(
        self,
        path: str | Path,
        label_rule: str = "oanet",
        threshold: float | None = None,
        max_points: int | None = None,
        seed: int = 0,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"OANet dump not found: {self.path}")
        if label_rule not in LABEL_RULES:
            raise ValueError(f"label_rule must be one of {LABEL_RULES}, got {label_rule!r}")
        self.label_rule = label_rule
        self.threshold = threshold if threshold is not None else (1e-4 if label_rule == "oanet" else 1e-2)
        self.max_points, self.seed = max_points, seed
        with h5py.File(self.path, "r") as f:
            for g in OANET_GROUPS:
                if g not in f:
                    raise KeyError(f"{self.path}: missing group {g!r} (an OANet dump has {OANET_GROUPS})")
            self.keys = sorted(f["xs"].keys(), key=lambda k: int(k) if k.isdigit() else k)
            for g in OANET_GROUPS[1:]:
                missing = set(self.keys) - set(f[g].keys())
                if missing:
                    raise KeyError(f"{self.path}: group {g!r} lacks pairs {sorted(missing)[:5]}")

    def __len__(self) -> int:
        return len(self.keys)

    def _open(self) -> h5py.File:
        return h5py.File(self.path, "r")  # an OANet dump, not a prepared cache

    def _read(self, group: str, key: str) -> np.ndarray:
        return np.asarray(self.file[group][key], dtype=np.float64)

    def __getitem__(self, i: int | Draw) -> dict[str, Any]:
        key = self.keys[item_index(i)]
        xs = self._read("xs", key)
        xs = xs.reshape(-1, xs.shape[-1])
        if xs.shape[-1] != 4:
            raise ValueError(f"{self.path}: xs/{key} must have shape (1, n, 4), got {xs.shape}")
        r = self._read("Rs", key)
        t = self._read("ts", key).reshape(-1)
        if r.shape != (3, 3) or t.shape != (3,):
            raise ValueError(
                f"{self.path}: Rs/{key} must be (3, 3) and ts/{key} (3, 1); got {r.shape}, {t.shape}"
            )
        t = t / max(np.linalg.norm(t), 1e-12)
        e = essential_from_pose(r, t)
        if self.label_rule == "oanet":
            ys = self._read("ys", key)
            if ys.size < len(xs):
                raise ValueError(f"{self.path}: ys/{key} must have n = {len(xs)} rows, got shape {ys.shape}")
            labels = np.where(ys.reshape(len(xs), -1)[:, 0] < self.threshold, 1.0, -1.0)
        else:
            labels = np.where(point_to_line_distance(xs, e) < self.threshold, 1.0, -1.0)
        if self.max_points is not None and len(xs) > self.max_points:
            # a training draw takes a new subset every time, an evaluation index a fixed one
            rng = i.rng() if isinstance(i, Draw) else np.random.default_rng([self.seed, i])
            sel = rng.choice(len(xs), self.max_points, replace=False)
            xs, labels = xs[sel], labels[sel]
        return {
            "xs": xs.astype(np.float32),
            "labels": labels.astype(np.float32),
            "R": r.astype(np.float32),
            "t": t.astype(np.float32),
            "virtual": normalized_virtual_grid(e).astype(np.float32),
        }


class OANetDataModule(SplitDataModule):
    """LightningDataModule over ``{name}-sift-2000-{train,val,test}.hdf5`` in ``root``.

    Args:
        root: folder of the dumps; name: ``"yfcc"`` or ``"sun3d"`` (the file prefix).
        batch_size, num_workers: DataLoader settings (batches padded with a mask).
        label_rule, threshold: see :class:`OANetPairs`; max_points: optional cap per pair.
        file_pattern: how the files are named (``{name}`` and ``{split}`` are filled in).
    """

    normalization = "intrinsics"

    def __init__(
        self,
        root: str,
        name: str = "yfcc",
        batch_size: int = 32,
        num_workers: int = 4,
        label_rule: str = "oanet",
        threshold: float | None = None,
        max_points: int | None = None,
        file_pattern: str = "{name}-sift-2000-{split}.hdf5",
        seed: int = 0,
    ) -> None:
        super().__init__(batch_size, num_workers, seed)
        if root is None:
            raise ValueError(
                f"data={name} needs data.root=<folder with {file_pattern.format(name=name, split='train')}>"
            )
        self.root, self.name, self.pattern = Path(root), name, file_pattern
        self.kw = {"label_rule": label_rule, "threshold": threshold, "max_points": max_points, "seed": seed}

    def dataset(self, split: str) -> OANetPairs:
        return OANetPairs(self.root / self.pattern.format(name=self.name, split=split), **self.kw)  # type: ignore[arg-type]


def _oanet_calibration(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``K`` (principal point relative to the image centre), ``R``, ``T`` of one calibration file."""
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    with h5py.File(path, "r") as f:
        for key in ("K", "R", "T"):
            if key not in f:
                raise KeyError(f"{path}: missing dataset {key!r} (expected K, R, T, imsize)")
        k, r, t = (np.asarray(f[key], np.float64) for key in ("K", "R", "T"))
        return k, r, t.reshape(3)


class OANetRawSource:
    """``prepare source=oanet_raw``: the raw OANet releases (``root=raw_data/yfcc100m`` or sun3d).

    ``root/<seq>/<split>/{images,calibration,visibility}.txt``. Pairs: the test list
    ``root/pairs/<seq>-te-<n>-pairs.pkl`` (index pairs) for ``split=test`` when present, else every
    pair whose visibility (``visibility.txt`` lists one text file per image: its row of the
    co-visibility matrix) exceeds ``vis_threshold``, at most ``pairs_per_sequence`` per sequence (a
    seeded random subset). Relative pose from the world-to-camera ``R``, ``T``:
    ``R_01 = R_1 R_0^T``, ``t_01 = T_1 − R_01 T_0``. Written like a pairs file (K, R, t, labels).
    """

    name = "oanet_raw"
    normalization = "intrinsics"

    def __init__(
        self,
        root: str,
        split: str = "test",
        sequences: list[str] | None = None,
        vis_threshold: float = 50,
        pairs_per_sequence: int | None = 1000,
        seed: int = 0,
        label_threshold_px: float = 5.0,
    ) -> None:
        if root is None:
            raise ValueError("source=oanet_raw needs root=<raw_data/yfcc100m or raw_data/sun3d_...>")
        self.root, self.split = Path(root), split
        self.sequences = list(sequences) if sequences else None
        self.vis_threshold, self.pairs_per_sequence, self.seed = vis_threshold, pairs_per_sequence, seed
        self.label_threshold_px = float(label_threshold_px)

    def settings(self) -> dict[str, Any]:
        return {
            "split": self.split,
            "vis_threshold": self.vis_threshold,
            "pairs_per_sequence": self.pairs_per_sequence,
            "seed": self.seed,
            "label_threshold_px": self.label_threshold_px,
        }

    def jobs(self) -> Iterator[dict[str, Any]]:
        import pickle

        root = self.root
        if not root.is_dir():
            raise FileNotFoundError(f"raw OANet root not found: {root}")
        seqs = self.sequences or sorted(
            p.name for p in root.iterdir() if (p / self.split / "images.txt").is_file()
        )
        if not seqs:
            raise FileNotFoundError(f"{root}: no <seq>/{self.split}/images.txt")
        for seq in seqs:
            d = root / seq / self.split
            lists = {}
            for name in ("images", "calibration", "visibility"):
                path = d / f"{name}.txt"
                if not path.is_file():
                    raise FileNotFoundError(f"raw OANet sequence {seq}: missing {path}")
                lists[name] = [line.strip() for line in path.read_text().splitlines() if line.strip()]
            n = len(lists["images"])
            if len(lists["calibration"]) != n or len(lists["visibility"]) != n:
                raise ValueError(
                    f"{d}: images.txt ({n}), calibration.txt ({len(lists['calibration'])}) and "
                    f"visibility.txt ({len(lists['visibility'])}) must list one entry per image"
                )
            test_list = sorted((root / "pairs").glob(f"{seq}-te-*-pairs.pkl")) if self.split == "test" else []
            if test_list:
                with open(test_list[0], "rb") as fh:
                    pairs = [(int(i), int(j)) for i, j in pickle.load(fh)]
            else:
                vis = np.stack([np.loadtxt(d / v, ndmin=1) for v in lists["visibility"]])
                if vis.shape != (n, n):
                    raise ValueError(f"{d}: visibility rows form a {vis.shape} matrix, expected ({n}, {n})")
                ii, jj = np.nonzero(np.triu(vis > self.vis_threshold, 1))
                pairs = list(zip(ii.tolist(), jj.tolist(), strict=True))
                if self.pairs_per_sequence and len(pairs) > self.pairs_per_sequence:
                    rng = np.random.default_rng(self.seed)
                    pick = rng.choice(len(pairs), self.pairs_per_sequence, replace=False)
                    pairs = [pairs[k] for k in sorted(pick)]
            for i, j in pairs:
                yield {
                    "names": [f"{seq}_{i:05d}_{j:05d}"],
                    "img0": str(d / lists["images"][i]),
                    "img1": str(d / lists["images"][j]),
                    "calib0": str(d / lists["calibration"][i]),
                    "calib1": str(d / lists["calibration"][j]),
                }

    def compute(self, job: dict[str, Any], features: dict[str, Any]) -> list:
        img0, img1 = read_gray(job["img0"]), read_gray(job["img1"])
        k0, r0, t0 = _oanet_calibration(Path(job["calib0"]))
        k1, r1, t1 = _oanet_calibration(Path(job["calib1"]))
        for k, img in ((k0, img0), (k1, img1)):  # principal points relative to the image centre -> pixels
            k[0, 2] += (img.shape[1] - 1) * 0.5
            k[1, 2] += (img.shape[0] - 1) * 0.5
        r = r1 @ r0.T
        t = t1 - r @ t0
        data = putative_record(img0, img1, features)
        data["labels"] = epipolar_labels(
            data["pixels"].astype(np.float64), k0, k1, r, t, self.label_threshold_px
        )
        data.update(K0=k0, K1=k1, R=r, t=t, image0=job["img0"], image1=job["img1"])
        return single(job["names"][0], data)
