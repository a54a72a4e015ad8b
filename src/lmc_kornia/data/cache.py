"""The HDF5 cache written by ``python -m lmc_kornia.prepare`` and read by ``data=detrac|pairs``.

Layout (``SCHEMA_VERSION`` in the root attribute ``schema_version``; ``source`` is
``"detrac"`` or ``"pairs"``): one group per pair under ``/pairs/<name>`` with

- ``pixels`` (n, 4) float32: matched keypoints ``(x0, y0, x1, y1)`` in pixels;
- ``labels`` (n,) float32 in {+1, −1, 0};
- ``image_feats`` (n, 134), ``geom_feats`` (n, 2): LMCNet-F inputs (see :mod:`lmc_kornia.features`);
- ``hw0``, ``hw1`` (2,) image sizes ``(H, W)``;
- for ``pairs`` only: ``K0``, ``K1`` (3, 3), ``R`` (3, 3), ``t`` (3,).

A pair is written under a temporary name and renamed when complete, so an interrupted run
leaves no half-written pair; a later run skips the pairs already there.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np
from torch.utils.data import Dataset

from lmc_kornia.data.base import SplitDataModule
from lmc_kornia.data.geometry import essential_from_pose, pixels_to_camera, pixels_to_unit
from lmc_kornia.data.oanet import normalized_virtual_grid

SCHEMA_VERSION = 1
REQUIRED = {"pixels": 2, "labels": 1, "image_feats": 2, "geom_feats": 2, "hw0": 1, "hw1": 1}
_TMP = ".partial"


def open_cache(path: str | Path, source: str) -> h5py.File:
    """Open (or create) a cache for appending; checks its schema and source, drops partial pairs."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        # check read-only first: a cache of another schema or source is never touched
        with h5py.File(path, "r") as existing:
            check_schema(existing, path)
            if existing.attrs.get("source") != source:
                raise ValueError(
                    f"{path}: cache holds source {existing.attrs.get('source')!r}, not {source!r}; "
                    "use another output file"
                )
    f = h5py.File(path, "a")
    if "schema_version" not in f.attrs:
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["source"] = source
    grp = f.require_group("pairs")
    for name in [n for n in grp if n.endswith(_TMP)]:
        del grp[name]
    return f


def check_schema(f: h5py.File, path: Path) -> None:
    version = int(f.attrs.get("schema_version", -1))
    if version != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: cache schema_version {version}, this lmc_kornia reads {SCHEMA_VERSION}; "
            "prepare it again into a new file"
        )


def write_pair(f: h5py.File, name: str, data: dict[str, np.ndarray]) -> None:
    """Write one pair atomically (temporary group, then rename) and flush."""
    grp = f["pairs"]
    tmp = grp.create_group(name + _TMP)
    for key, value in data.items():
        arr = np.asarray(value, dtype=np.float32)
        chunks = (min(len(arr), 1024),) + arr.shape[1:] if arr.ndim >= 1 and len(arr) > 0 else None
        tmp.create_dataset(key, data=arr, chunks=chunks if arr.ndim >= 2 else None)
    grp.move(name + _TMP, name)
    f.flush()


class PreparedPairs(Dataset):
    """Pairs of a prepared cache (opened lazily, once per worker).

    Args:
        path: the cache; features: also return LMCNet-F ``image_feats``/``geom_feats``.

    Raises:
        FileNotFoundError, ValueError, KeyError: naming the file (and the key).
    """

    def __init__(self, path: str | Path, features: bool = False) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(
                f"prepared cache not found: {self.path} (run python -m lmc_kornia.prepare)"
            )
        with h5py.File(self.path, "r") as f:
            check_schema(f, self.path)
            if "pairs" not in f:
                raise KeyError(f"{self.path}: missing group 'pairs'")
            self.source = str(f.attrs["source"])
            self.names = sorted(n for n in f["pairs"] if not n.endswith(_TMP))
            for name in self.names:
                g = f["pairs"][name]
                for key, ndim in REQUIRED.items():
                    if key not in g:
                        raise KeyError(f"{self.path}: pair {name!r} lacks dataset {key!r}")
                    if g[key].ndim != ndim:
                        raise ValueError(
                            f"{self.path}: pairs/{name}/{key} has {g[key].ndim} dims, expected {ndim}"
                        )
                if g["pixels"].shape[1:] != (4,):
                    raise ValueError(
                        f"{self.path}: pairs/{name}/pixels must be (n, 4), got {g['pixels'].shape}"
                    )
        self.features = features
        self._file: h5py.File | None = None

    def __len__(self) -> int:
        return len(self.names)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_file"] = None
        return state

    def __getitem__(self, i: int) -> dict[str, Any]:
        if self._file is None:
            self._file = h5py.File(self.path, "r")
        g = self._file["pairs"][self.names[i]]
        px = np.asarray(g["pixels"], dtype=np.float64)
        item: dict[str, Any] = {"labels": np.asarray(g["labels"], dtype=np.float32), "pixels": px}
        if "K0" in g:
            k0, k1 = np.asarray(g["K0"], dtype=np.float64), np.asarray(g["K1"], dtype=np.float64)
            x0, x1 = pixels_to_camera(px[:, :2], k0), pixels_to_camera(px[:, 2:], k1)
            r, t = np.asarray(g["R"]), np.asarray(g["t"]).reshape(3)
            virtual = normalized_virtual_grid(essential_from_pose(r, t))
            item.update(R=r.astype(np.float32), t=t.astype(np.float32), virtual=virtual.astype(np.float32))
        else:
            x0 = pixels_to_unit(px[:, :2], np.asarray(g["hw0"]))
            x1 = pixels_to_unit(px[:, 2:], np.asarray(g["hw1"]))
        item["xs"] = np.concatenate([x0, x1], 1).astype(np.float32)
        if self.features:
            item["image_feats"] = np.asarray(g["image_feats"], dtype=np.float32)
            item["geom_feats"] = np.asarray(g["geom_feats"], dtype=np.float32)
        return item


class PreparedDataModule(SplitDataModule):
    """``data=detrac|pairs``: train/val/test caches written by ``python -m lmc_kornia.prepare``.

    Args:
        train, val, test: cache paths (``val`` defaults to ``test``; None entries are skipped).
        features: feed LMCNet-F features; batch_size, num_workers: DataLoader settings.
    """

    def __init__(
        self,
        train: str | None = None,
        val: str | None = None,
        test: str | None = None,
        features: bool = False,
        batch_size: int = 16,
        num_workers: int = 2,
    ) -> None:
        super().__init__(batch_size, num_workers)
        if train is None and val is None and test is None:
            raise ValueError("data=detrac|pairs needs data.train / data.val / data.test cache paths")
        self.paths = {"train": train, "val": val or test, "test": test or val}
        self.features = features
        first = Path(next(p for p in self.paths.values() if p))
        if not first.is_file():
            raise FileNotFoundError(f"prepared cache not found: {first} (run python -m lmc_kornia.prepare)")
        with h5py.File(first, "r") as f:  # the source attribute only: the datasets validate the pairs
            check_schema(f, first)
            source = f.attrs.get("source")
        #: coordinates: image-size normalisation for DETRAC caches, K^{-1} for pairs caches
        self.normalization = "image" if source == "detrac" else "intrinsics"

    def dataset(self, split: str) -> PreparedPairs:
        path = self.paths[split]
        if path is None:
            raise ValueError(f"no {split} cache given (data.{split}=...)")
        return PreparedPairs(path, self.features)
