"""Endless, reproducible, resumable training streams: batch ``j`` (its items and every random choice
made loading them, from ``draw.rng()`` / ``draw.batch_rng()``) is a function of the seed and ``j``,
so a resumed run sees the batches an uninterrupted one would, whatever the workers.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from torch.utils.data import Dataset, Sampler


@dataclass(frozen=True)
class Draw:
    """One item of one training batch: dataset ``index``, global ``batch`` number, ``slot`` in it."""

    index: int
    batch: int
    slot: int
    seed: int

    def rng(self) -> np.random.Generator:
        """The random generator of this item (the same in every run with this seed)."""
        return np.random.default_rng([self.seed, self.batch, self.slot])

    def batch_rng(self) -> np.random.Generator:
        """A generator shared by the items of this batch (the same for every slot)."""
        return np.random.default_rng([self.seed, self.batch, 2**31])


def item_index(i: int | Draw) -> int:
    """The dataset index of an evaluation index or a training :class:`Draw`."""
    return i.index if isinstance(i, Draw) else int(i)


class StreamSampler(Sampler[list[Draw]]):
    """An endless batch sampler: batch ``j`` holds ``batch_size`` draws fixed by ``(seed, j)``.

    Args:
        size: items (None: a generator); batch_size; seed; start: the first batch (a resume).
        rank, world: this process makes the batches with ``j mod world == rank``.

    Every item once per pass, in a new permutation drawn from ``(seed, pass)`` each pass.
    """

    def __init__(
        self, size: int | None, batch_size: int, seed: int = 0, start: int = 0, rank: int = 0, world: int = 1
    ) -> None:
        if not 0 <= rank < world:
            raise ValueError(f"rank must be in [0, world), got {rank} of {world}")
        self.rank, self.world = rank, world
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if size is not None and size < 1:
            raise ValueError("the training set is empty: no pairs to draw from")
        if start < 0:
            raise ValueError(f"start must be >= 0, got {start}")
        self.size, self.batch_size, self.seed, self.start = size, batch_size, int(seed), int(start)

    @functools.lru_cache(maxsize=4)  # noqa: B019 (a few passes of one sampler)
    def _perm(self, epoch: int) -> np.ndarray:
        assert self.size is not None
        return np.random.default_rng([self.seed, epoch, 2**30]).permutation(self.size)

    def batch(self, j: int) -> list[Draw]:
        """The draws of batch ``j``."""
        out = []
        for k in range(self.batch_size):
            if self.size is None:
                index = 0
            else:
                s = j * self.batch_size + k
                index = int(self._perm(s // self.size)[s % self.size])
            out.append(Draw(index, j, k, self.seed))
        return out

    def __iter__(self) -> Iterator[list[Draw]]:
        # ``start`` counts this rank's batches (what its trainer has consumed)
        for j in itertools.count(self.start):
            yield self.batch(j * self.world + self.rank)


class ConcatPairs(Dataset):
    """Datasets one after the other, indexed by an int or a :class:`Draw` (unlike ``ConcatDataset``)."""

    def __init__(self, parts: Sequence[Any]) -> None:
        self.parts = list(parts)
        self.offsets = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, i: int | Draw) -> dict[str, Any]:
        idx = item_index(i)
        if not 0 <= idx < len(self):
            raise IndexError(f"index {idx} out of range for {len(self)} pairs")
        part = int(np.searchsorted(self.offsets, idx, side="right")) - 1
        local = idx - int(self.offsets[part])
        sub = Draw(local, i.batch, i.slot, i.seed) if isinstance(i, Draw) else local
        return self.parts[part][sub]


class ResumableStream:
    """Mixin for a ``LightningDataModule`` whose training loader is a :class:`StreamSampler`: its
    ``state_dict`` holds the batches consumed, and a restored one starts there."""

    _start_batch: int = 0
    trainer: Any

    def stream(self, size: int | None, batch_size: int, seed: int) -> StreamSampler:
        """This process's training stream (its rank's share under distributed training)."""
        trainer = getattr(self, "trainer", None)
        rank, world = (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)
        return StreamSampler(size, batch_size, seed, start=self._start_batch, rank=rank, world=world)

    def state_dict(self) -> dict[str, Any]:
        trainer = getattr(self, "trainer", None)
        consumed = self._start_batch
        if trainer is not None:
            # batches whose step has run (a skipped step consumed its batch too)
            consumed = int(trainer.fit_loop.epoch_loop.batch_progress.total.processed)
        return {"train_batches": consumed}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._start_batch = int(state_dict.get("train_batches", 0))
