"""Data for LMCNet: synthetic two-view pairs (the embedded default) and padded batching."""

from lmc_kornia.data.collate import pad_collate
from lmc_kornia.data.synthetic import SyntheticConfig, SyntheticDataModule, sample_pair

__all__ = ["SyntheticConfig", "SyntheticDataModule", "pad_collate", "sample_pair"]
