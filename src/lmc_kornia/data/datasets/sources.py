"""What every image-pair source of ``prepare`` shares: the putatives of two images.

A source (the :class:`~lmc_kornia.data.pipeline.build.Source` protocol) lives in the module of
its dataset, with its reader and its labels (``PairsFileSource``, ``DetracSource``,
``DavisSource``, ``WarpsSource``, ``OANetRawSource``, ``ScenesSource``, ``ColmapSource`` in
:mod:`lmc_kornia.data.datasets`); ``conf/source/<name>.yaml`` builds each from the command line.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lmc_kornia.twoview.matching import detect_and_match


def putative_record(img0: np.ndarray, img1: np.ndarray, features: dict[str, Any]) -> dict[str, np.ndarray]:
    """SIFT (or the configured detector) + plain nearest-neighbour putatives of two grayscale
    images, as the reference: ``pixels`` (n, 4), LMCNet-F ``image_feats``/``geom_feats``, the
    per-match ``ratio``/``mutual`` and the image sizes ``hw0``/``hw1``."""
    out = detect_and_match(img0, img1, {**features, "matcher": "nn"})
    return {**out, "hw0": np.array(img0.shape[:2]), "hw1": np.array(img1.shape[:2])}


def single(name: str, data: dict[str, Any]) -> list[tuple[str, dict[str, Any], None]]:
    """The outcome list of a job that always keeps its one pair."""
    return [(name, data, None)]
