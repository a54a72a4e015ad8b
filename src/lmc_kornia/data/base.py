"""A LightningDataModule over named splits, shared by the file-backed datasets."""

from __future__ import annotations

import lightning as L
from torch.utils.data import DataLoader, Dataset

from lmc_kornia.data.collate import pad_collate


class SplitDataModule(L.LightningDataModule):
    """Padded-batch loaders of ``dataset(split)`` for ``train`` (shuffled), ``val`` and ``test``."""

    def __init__(self, batch_size: int, num_workers: int) -> None:
        super().__init__()
        self.batch_size, self.num_workers = batch_size, num_workers

    def dataset(self, split: str) -> Dataset:
        raise NotImplementedError

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        return DataLoader(
            self.dataset(split),
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            collate_fn=pad_collate,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False)
