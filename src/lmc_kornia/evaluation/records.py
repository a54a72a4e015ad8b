"""The pairs an evaluation scores, as :data:`~lmc_kornia.twoview.pruners.Record` dicts (NumPy, float64).

- :func:`pairs_file_records`: a SuperGlue-style pairs file and its images: local features and
  putative matches (cached by :class:`~lmc_kornia.evaluation.stage_cache.StageCache`), labels from
  the true epipolar geometry, the descriptor cues (ratio, mutual, orientations, scales, LMCNet-F
  features);
- :func:`dataset_records`: any dataset of ours (prepared caches, OANet dumps, the mismatch
  benchmark, synthetic pairs) read in order.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from lmc_kornia.evaluation.stage_cache import StageCache
from lmc_kornia.twoview.geometry import epipolar_labels, normalize_matches
from lmc_kornia.twoview.io import read_pairs_file
from lmc_kornia.twoview.matching import putatives
from lmc_kornia.twoview.pruners import Record

#: keys copied from a dataset item into its record (as float64 arrays, strings as they are)
_ITEM_KEYS = (
    "labels",
    "pixels",
    "R",
    "t",
    "K0",
    "K1",
    "image_feats",
    "geom_feats",
    "ratio",
    "match_scores",
    "image0",
    "image1",
)


def pairs_file_records(
    pairs_file: str | Path,
    image_dir: str | Path | None,
    cache: StageCache,
    label_threshold_px: float = 5.0,
    max_pairs: int | None = None,
    progress: bool = False,
    shard: tuple[int, int] | None = None,
) -> list[Record]:
    """The records of a pairs file (see the module docstring); each has its line's ``index``.

    Args:
        shard: ``(i, n)``: only every n-th pair from the i-th of the first ``max_pairs``
            (``evaluate shard=i/n``; no features are computed for the others).

    Raises:
        FileNotFoundError: a missing image (naming the pair and the file).
    """
    entries = list(enumerate(read_pairs_file(pairs_file, image_dir)[:max_pairs]))
    if shard is not None:
        entries = entries[shard[0] :: shard[1]]
    records = []
    for index, e in tqdm(entries, desc="features + matches", disable=not progress):
        for p in (e.image0, e.image1):
            if not p.is_file():
                raise FileNotFoundError(f"image not found: {p} (pair {e.name} of {pairs_file})")
        a0, hw0, key0 = cache.attributes(e.image0)
        a1, hw1, key1 = cache.attributes(e.image1)
        m = cache.matches(key0, key1, a0, a1, hw0, hw1)
        put = putatives(a0, a1, m)
        px = put["pixels"].astype(np.float64)
        idx = torch.from_numpy(m["idx"])
        records.append(
            {
                "name": e.name,
                "index": index,
                "xs": normalize_matches(px, e.K0, e.K1),
                "norm": "intrinsics",
                "pixels": px,
                "K0": e.K0,
                "K1": e.K1,
                "hw0": hw0,
                "hw1": hw1,
                "R": e.R,
                "t": e.t,
                "labels": epipolar_labels(px, e.K0, e.K1, e.R, e.t, label_threshold_px),
                "ratio": put["ratio"],
                "mutual": put["mutual"] > 0,
                "image_feats": put["image_feats"],
                "geom_feats": put["geom_feats"],
                "angle0": a0["angle"][idx[:, 0]].numpy(),
                "angle1": a1["angle"][idx[:, 1]].numpy(),
                "size0": a0["size"][idx[:, 0]].numpy(),
                "size1": a1["size"][idx[:, 1]].numpy(),
                "image0": str(e.image0),
                "image1": str(e.image1),
                **({"match_scores": put["match_scores"]} if "match_scores" in put else {}),
            }
        )
    return records


def dataset_records(
    dataset: Any,
    normalization: str,
    name: str = "pairs",
    max_pairs: int | None = None,
    progress: bool = False,
    shard: tuple[int, int] | None = None,
) -> list[Record]:
    """The first ``max_pairs`` items of a dataset of ours as records (coordinates ``normalization``),
    each with its item's ``index``; ``shard=(i, n)``: only every n-th item from the i-th."""
    n = len(dataset) if not max_pairs else min(len(dataset), max_pairs)
    indices = range(n) if shard is None else range(shard[0], n, shard[1])
    records = []
    for i in tqdm(indices, desc="pairs", disable=not progress):
        item = dataset[i]
        rec: Record = {
            "name": str(item.get("name", f"{name}_{i:04d}")),
            "index": i,
            "norm": normalization,
        }
        rec["xs"] = np.asarray(item["xs"], dtype=np.float64)
        for key in _ITEM_KEYS:
            if key in item and item[key] is not None:
                rec[key] = (
                    item[key] if isinstance(item[key], str) else np.asarray(item[key], dtype=np.float64)
                )
        if "mutual" in item:
            rec["mutual"] = np.asarray(item["mutual"]) > 0
        if "hw" in item:
            rec["hw0"] = rec["hw1"] = np.asarray(item["hw"], dtype=np.float64)
        for key in ("hw0", "hw1"):
            if key in item:
                rec[key] = np.asarray(item[key], dtype=np.float64)
        records.append(rec)
    return records
