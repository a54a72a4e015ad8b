"""Training LMCNet: checkpoints that resume without losing steps, a checkpoint's refiner."""

from lmc_kornia.training.checkpoints import BestCheckpoint, LastCheckpoint, refiner_from_checkpoint

__all__ = ["BestCheckpoint", "LastCheckpoint", "refiner_from_checkpoint"]
