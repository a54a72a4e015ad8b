"""Data for LMCNet: synthetic pairs (the default), OANet dumps, prepared caches, padded batching.

Two subpackages: :mod:`~lmc_kornia.data.datasets` (one module per format, with its reader, its
labels and its ``prepare`` source) and :mod:`~lmc_kornia.data.pipeline` (the ``Source``
protocol, prepare's jobs and caches, the DataModules' machinery, batching).

The names below load on first use (PEP 562), so that a reader of one format (``data.colmap``,
``data.cache``, :func:`lmc_kornia.hloc.read_cameras`) does not import Lightning, which the
DataModules need.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> the module of this package that defines it
_EXPORTS = {
    "MismatchDataModule": "datasets.mismatch",
    "MismatchPairs": "datasets.mismatch",
    "OANetDataModule": "datasets.oanet",
    "OANetPairs": "datasets.oanet",
    "PreparedDataModule": "pipeline.prepared",
    "PreparedPairs": "pipeline.prepared",
    "SyntheticConfig": "datasets.synthetic",
    "SyntheticDataModule": "datasets.synthetic_module",
    "pad_collate": "pipeline.collate",
    "sample_pair": "datasets.synthetic",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'lmc_kornia.data' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"lmc_kornia.data.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
