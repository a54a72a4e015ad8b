"""The synthetic pairs as datasets: a fixed validation set, an endless training stream, the DataModule."""

from __future__ import annotations

from dataclasses import asdict, replace
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from lmc_kornia.data.datasets.synthetic import SyntheticConfig, sample_pair
from lmc_kornia.data.pipeline.base import check_ints, worker_ignores_sigterm
from lmc_kornia.data.pipeline.collate import pad_collate
from lmc_kornia.data.pipeline.stream import Draw, ResumableStream, item_index


class SyntheticPairs(Dataset):
    """A fixed set of ``size`` pairs drawn from seeds ``seed, seed + 1, ...`` (the validation set)."""

    def __init__(self, size: int, seed: int, cfg: SyntheticConfig) -> None:
        self.size, self.seed, self.cfg = size, seed, cfg

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int | Draw) -> dict[str, Any]:
        return sample_pair(np.random.default_rng([self.seed, item_index(i)]), self.cfg)


class SyntheticStream(Dataset):
    """The training pairs: one fresh pair per :class:`~lmc_kornia.data.pipeline.stream.Draw` of a stream.

    With ``same_n`` every pair of a batch has the same number of matches (drawn per batch from
    ``cfg.n_range``), so a batch needs no padding: the network's unmasked path is about twice as
    fast in training as its masked one.
    """

    def __init__(self, cfg: SyntheticConfig, same_n: bool = True) -> None:
        self.cfg, self.same_n = cfg, same_n

    def __getitem__(self, draw: Draw) -> dict[str, Any]:
        cfg = self.cfg
        if self.same_n:
            n = int(draw.batch_rng().integers(cfg.n_range[0], cfg.n_range[1] + 1))
            cfg = replace(cfg, n_range=(n, n))
        return sample_pair(draw.rng(), cfg)


class SyntheticDataModule(ResumableStream, L.LightningDataModule):
    """LightningDataModule of synthetic pairs: an endless training stream, a fixed validation set.

    Args:
        batch_size: pairs per batch (padded to the largest N with a mask).
        num_workers: DataLoader workers.
        val_size: number of validation (and test) pairs.
        seed: seed of the validation set (the training stream uses ``seed + 1``; it is resumable:
            see :mod:`lmc_kornia.data.pipeline.stream`).
        eig: optional eigenpair settings to compute eigenpairs in the workers
            (see :func:`lmc_kornia.data.pad_collate`); None computes them on the device.
        same_n: the pairs of a training batch share one number of matches (no padding).
        train_virtual: the training pairs come with virtual correspondences (validation and
            test pairs always do, when ``virtual`` is on). ``python -m lmc_kornia.train`` turns
            it off when the geometric loss cannot start within ``trainer.max_steps`` (as in the
            quick profile: 400 steps, the loss from step 20,000): the batches are otherwise the
            same, and made several times faster.
        **generator: fields of :class:`SyntheticConfig` (``mode``, ``n_range``, ...).
    """

    def __init__(
        self,
        batch_size: int = 8,
        num_workers: int = 0,
        val_size: int = 64,
        seed: int = 0,
        eig: dict[str, Any] | None = None,
        same_n: bool = True,
        train_virtual: bool = True,
        **generator: Any,
    ) -> None:
        super().__init__()
        check_ints(batch_size=(batch_size, 1), num_workers=(num_workers, 0), val_size=(val_size, 1))
        self.same_n, self.train_virtual = same_n, train_virtual
        known = set(asdict(SyntheticConfig()))
        unknown = set(generator) - known
        if unknown:
            raise ValueError(f"unknown synthetic data options {sorted(unknown)}; known: {sorted(known)}")
        gen: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list | tuple) else v for k, v in generator.items()
        }
        self.cfg = replace(SyntheticConfig(), **gen)
        self.batch_size, self.num_workers, self.val_size, self.seed = batch_size, num_workers, val_size, seed
        self.eig = dict(eig) if eig else None
        if self.cfg.features and self.cfg.mode != "static":
            raise ValueError("features=true is only simulated for mode='static'")
        #: the coordinate normalisation of these pairs (recorded in the model checkpoint)
        self.normalization = "intrinsics" if self.cfg.mode == "static" else "image"

    def _collate(self, items: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        return pad_collate(items, self.eig)

    def _loader(self, ds: Dataset, **kw: Any) -> DataLoader:
        if "batch_sampler" not in kw:
            kw["batch_size"] = self.batch_size
        return DataLoader(
            ds,
            num_workers=self.num_workers,
            collate_fn=self._collate,
            persistent_workers=self.num_workers > 0,
            worker_init_fn=worker_ignores_sigterm,
            **kw,
        )

    def train_dataloader(self) -> DataLoader:
        stream = self.stream(None, self.batch_size, self.seed + 1)
        cfg = replace(self.cfg, virtual=self.cfg.virtual and self.train_virtual)
        return self._loader(SyntheticStream(cfg, self.same_n), batch_sampler=stream)

    def val_dataloader(self) -> DataLoader:
        return self._loader(SyntheticPairs(self.val_size, self.seed, self.cfg))

    def test_dataloader(self) -> DataLoader:
        return self._loader(SyntheticPairs(self.val_size, self.seed + 10_000, self.cfg))
