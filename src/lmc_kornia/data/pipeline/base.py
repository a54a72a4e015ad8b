"""A LightningDataModule over named splits, shared by the file-backed datasets."""

from __future__ import annotations

import signal

import lightning as L
from torch.utils.data import DataLoader, Dataset

from lmc_kornia.data.pipeline.collate import pad_collate
from lmc_kornia.data.pipeline.stream import ResumableStream


def worker_ignores_sigterm(worker_id: int) -> None:
    """``worker_init_fn`` of every loader: DataLoader workers leave SIGTERM to the main process.

    A scheduler's pre-emption (SLURM's ``scancel``, ``kill -TERM -<pgid>``) signals every process
    of the job at once. Workers killed by it made the main process raise ``DataLoader worker ...
    is killed by signal: Terminated`` at whatever line it was on (between the optimizer step and
    the step counter, say) instead of finishing the batch, writing ``last.ckpt`` and exiting with
    status 143. Ignoring it, a worker still ends when the main process shuts the loader down or
    dies (PyTorch's workers watch their parent).
    """
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def check_ints(**values: tuple[object, int]) -> None:
    """Refuse data settings that are not ints at least their bound (``name=(value, low)``), by name."""
    for name, (value, low) in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise ValueError(f"data.{name} must be an int >= {low}, got {value!r}")


class SplitDataModule(ResumableStream, L.LightningDataModule):
    """Padded-batch loaders of ``dataset(split)`` for ``train``, ``val`` and ``test``.

    The training loader is an endless :class:`~lmc_kornia.data.pipeline.stream.StreamSampler` stream
    (a new permutation per pass, resumable from a checkpoint); validation and test loaders
    read their split once, in order.
    """

    def __init__(self, batch_size: int, num_workers: int, seed: int = 0) -> None:
        super().__init__()
        check_ints(batch_size=(batch_size, 1), num_workers=(num_workers, 0))
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed

    def dataset(self, split: str) -> Dataset:
        raise NotImplementedError

    def _loader(self, ds: Dataset, **kw: object) -> DataLoader:
        kw.setdefault("collate_fn", pad_collate)
        kw.setdefault("worker_init_fn", worker_ignores_sigterm)
        return DataLoader(
            ds,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            **kw,  # type: ignore[arg-type]
        )

    def train_dataloader(self) -> DataLoader:
        ds = self.dataset("train")
        return self._loader(ds, batch_sampler=self.stream(len(ds), self.batch_size, self.seed))  # type: ignore[arg-type]

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.dataset("val"), batch_size=self.batch_size, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.dataset("test"), batch_size=self.batch_size, shuffle=False)
