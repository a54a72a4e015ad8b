"""Data for LMCNet: synthetic two-view pairs (the default), OANet dumps, padded batching."""

from lmc_kornia.data.collate import pad_collate
from lmc_kornia.data.oanet import OANetDataModule, OANetPairs
from lmc_kornia.data.synthetic import SyntheticConfig, SyntheticDataModule, sample_pair

__all__ = [
    "OANetDataModule",
    "OANetPairs",
    "SyntheticConfig",
    "SyntheticDataModule",
    "pad_collate",
    "sample_pair",
]
