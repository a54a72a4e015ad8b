"""Reading prepared caches (:mod:`lmc_kornia.data.pipeline.cache`): ``data=pairs|detrac|scenes``.

:class:`PreparedPairs` reads the pairs of one cache, normalised as the cache says; for training
draws it can take the inputs of an :class:`~lmc_kornia.data.pipeline.mix.InlierMix` regime and a random
subset of the matches. :class:`PreparedDataModule` builds the train/val/test loaders from caches.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import DataLoader, Dataset

from lmc_kornia.data.pipeline.augment import InPlaneRoll
from lmc_kornia.data.pipeline.base import SplitDataModule
from lmc_kornia.data.pipeline.cache import LazyFile, cache_normalization, read_cache
from lmc_kornia.data.pipeline.collate import pad_collate
from lmc_kornia.data.pipeline.mix import InlierMix
from lmc_kornia.data.pipeline.stream import ConcatPairs, Draw, item_index
from lmc_kornia.twoview.geometry import essential_from_pose, normalize_matches, normalized_virtual_grid

#: per-match arrays, cut together when a sample keeps a subset of the matches
ROW_KEYS = ("labels", "pixels", "xs", "image_feats", "geom_feats", "ratio", "mutual", "match_scores")
REQUIRED = {"pixels": 2, "labels": 1, "image_feats": 2, "geom_feats": 2, "hw0": 1, "hw1": 1}


class PreparedPairs(LazyFile, Dataset):
    """Pairs of a prepared cache (opened lazily, once per worker).

    Args:
        path: the cache; features: also return LMCNet-F ``image_feats``/``geom_feats``.
        max_rows: training draws with more matches keep a random subset of this many (smaller
            graphs, faster steps; cached eigenpairs are then dropped); ``(lo, hi)``: a cap drawn
            per batch in that range (the pairs of a batch then have similar sizes, little padding).
        mix: an :class:`~lmc_kornia.data.pipeline.mix.InlierMix`: each training draw keeps the inputs of
            a random regime (raw putatives, ratio test, mutual, clean); evaluation indices take
            a fixed regime per pair (drawn from ``mix_seed`` and the index), so that model
            selection sees every regime too.
        roll: an :class:`~lmc_kornia.data.pipeline.augment.InPlaneRoll` applied to training draws
            (``K^{-1}`` caches only; evaluation indices are never rolled).

    Raises:
        FileNotFoundError, ValueError, KeyError: naming the file (and the pair and key).
    """

    def __init__(
        self,
        path: str | Path,
        features: bool = False,
        max_rows: int | tuple[int, int] | None = None,
        mix: InlierMix | None = None,
        mix_seed: int = 0,
        roll: InPlaneRoll | None = None,
    ) -> None:
        self.path = Path(path)
        self.roll = roll
        self.max_rows = _rows_range(max_rows)
        self.mix, self.mix_seed = mix, mix_seed
        with read_cache(self.path) as f:
            if "pairs" not in f:
                raise KeyError(f"{self.path}: missing group 'pairs'")
            self.source = str(f.attrs["source"])
            self.normalization = cache_normalization(f)
            self.names = sorted(n for n in f["pairs"] if not n.endswith(".partial"))
            if not self.names:
                raise ValueError(
                    f"{self.path}: the cache holds no pairs (a prepare that rejected every pair, or was "
                    "stopped before the first)"
                )
            for name in self.names:
                g = f["pairs"][name]
                for key, ndim in REQUIRED.items():
                    if key not in g:
                        raise KeyError(f"{self.path}: pair {name!r} lacks dataset {key!r}")
                    if g[key].ndim != ndim:
                        raise ValueError(
                            f"{self.path}: pairs/{name}/{key} has {g[key].ndim} dims, expected {ndim}"
                        )
                if g["pixels"].shape[1:] != (4,):
                    raise ValueError(
                        f"{self.path}: pairs/{name}/pixels must be (n, 4), got {g['pixels'].shape}"
                    )
        if roll is not None and self.normalization != "intrinsics":
            raise ValueError(
                f"{self.path}: data.roll turns K^-1 coordinates; this cache is "
                f"{self.normalization!r}-normalised"
            )
        self.features = features

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int | Draw) -> dict[str, Any]:
        name = self.names[item_index(i)]
        g = self.file["pairs"][name]
        px = np.asarray(g["pixels"], dtype=np.float64)
        item: dict[str, Any] = {
            "labels": np.asarray(g["labels"], dtype=np.float32),
            "pixels": px,
            "name": name,
            "hw0": np.asarray(g["hw0"], dtype=np.float64),
            "hw1": np.asarray(g["hw1"], dtype=np.float64),
        }
        if "K0" in g:
            item.update(K0=np.asarray(g["K0"], dtype=np.float64), K1=np.asarray(g["K1"], dtype=np.float64))
        if "R" in g:
            r, t = np.asarray(g["R"]), np.asarray(g["t"]).reshape(3)
            virtual = normalized_virtual_grid(essential_from_pose(r, t))
            item.update(R=r.astype(np.float32), t=t.astype(np.float32), virtual=virtual.astype(np.float32))
        k0, k1 = (item.get("K0"), item.get("K1")) if self.normalization == "intrinsics" else (None, None)
        item["xs"] = normalize_matches(px, k0, k1, item["hw0"], item["hw1"]).astype(np.float32)
        if self.features:
            item["image_feats"] = np.asarray(g["image_feats"], dtype=np.float32)
            item["geom_feats"] = np.asarray(g["geom_feats"], dtype=np.float32)
        for key in ("ratio", "mutual", "match_scores"):  # per-match side information, when cached
            if key in g:
                item[key] = np.asarray(g[key], dtype=np.float32)
        for key in ("image0", "image1", "scene", "look0", "look1"):  # look: how prepare changed the image
            if key in g.attrs:
                item[key] = str(g.attrs[key])
        keep = self._rows(i, item)
        if keep is not None:
            for key in ROW_KEYS:
                if key in item:
                    item[key] = item[key][keep]
        elif "eigvals" in g:
            item["eigvals"] = np.asarray(g["eigvals"], dtype=np.float32)
            item["eigvecs"] = np.asarray(g["eigvecs"], dtype=np.float32)
        if self.roll is not None and isinstance(i, Draw):
            self.roll.apply(item, np.random.default_rng([i.seed, i.batch, i.slot, 1]))
        return item

    def _rows(self, i: int | Draw, item: dict[str, Any]) -> np.ndarray | None:
        """The matches this read keeps, in order, or None for all of them as stored."""
        n = len(item["labels"])
        keep = None
        if self.mix is not None:
            rng = i.rng() if isinstance(i, Draw) else np.random.default_rng([self.mix_seed, i])
            keep, item["regime"] = self.mix.select(
                rng, item["labels"], item.get("ratio"), item.get("mutual"), item.get("match_scores")
            )
        if not isinstance(i, Draw) or self.max_rows is None:
            return keep
        lo, hi = self.max_rows
        cap = lo if lo == hi else int(i.batch_rng().integers(lo, hi + 1))
        base = np.arange(n) if keep is None else keep
        if len(base) > cap:
            keep = np.sort(i.rng().choice(base, cap, replace=False))
        return keep


def _rows_range(max_rows: Any) -> tuple[int, int] | None:
    """``max_rows`` as a ``(lo, hi)`` range (an int is ``(n, n)``)."""
    if max_rows is None:
        return None
    lo, hi = (
        (int(max_rows), int(max_rows)) if isinstance(max_rows, int | float) else (int(v) for v in max_rows)
    )
    if not 1 <= lo <= hi:
        raise ValueError(f"max_rows must be an int >= 1 or [lo, hi] with 1 <= lo <= hi, got {max_rows}")
    return lo, hi


def _as_list(v: Any) -> list[str]:
    return [str(p) for p in v] if isinstance(v, list | tuple) else [str(v)]


class PreparedDataModule(SplitDataModule):
    """Train/val/test loaders over caches written by ``python -m lmc_kornia.prepare``.

    Args:
        train: a cache path or a list of them (concatenated); val, test: a cache path or a list
            (``val`` defaults to ``test``; None entries are skipped).
        features: feed LMCNet-F features; batch_size, num_workers: DataLoader settings.
        max_rows: cut training pairs to random subsets of at most this many rows (an int, or a
            ``[lo, hi]`` range drawn per batch).
        synthetic: optional ``{"size": n, "seed": s, **SyntheticConfig fields}``: ``n`` synthetic
            pairs (:mod:`lmc_kornia.data.datasets.synthetic`) mixed into the training set, e.g. static
            pairs with a relative pose (for the geometric loss) next to homography warps.
        seed: of the training stream (order and subsets; see :mod:`lmc_kornia.data.pipeline.stream`).
        mix: :class:`~lmc_kornia.data.pipeline.mix.InlierMix` options for the training and validation
            pairs (None: every putative, as prepared).
        eig: eigenpair settings (see :func:`~lmc_kornia.data.pad_collate`): computed in the
            data workers for training batches.
        roll: :class:`~lmc_kornia.data.pipeline.augment.InPlaneRoll` options (``prob``,
            ``max_deg``) for the training pairs: each image turned in-plane; None: off.
        val_seed: of the validation and test pairs' regimes: fixed apart from ``seed``, so that
            runs with any seed are validated on the same inputs.

    Raises:
        ValueError: when the caches do not share one coordinate normalisation.
    """

    def __init__(
        self,
        train: str | list[str] | None = None,
        val: str | list[str] | None = None,
        test: str | list[str] | None = None,
        features: bool = False,
        batch_size: int = 16,
        num_workers: int = 2,
        max_rows: int | list[int] | None = None,
        synthetic: dict[str, Any] | None = None,
        seed: int = 0,
        mix: dict[str, Any] | None = None,
        eig: dict[str, Any] | None = None,
        val_seed: int = 0,
        roll: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(batch_size, num_workers, seed)
        self.val_seed = val_seed
        self.max_rows = _rows_range(max_rows)
        if train is None and val is None and test is None:
            raise ValueError("data=pairs|detrac|scenes needs data.train / data.val / data.test cache paths")
        self.paths: dict[str, Any] = {
            "train": _as_list(train) if train is not None else None,
            "val": val or test,
            "test": test or val,
        }
        self.features = features
        self.synthetic = dict(synthetic) if synthetic else None
        self.mix = InlierMix.from_dict(dict(mix) if mix is not None else None)
        self.eig = dict(eig) if eig else None
        self.roll = InPlaneRoll.from_dict(dict(roll) if roll else None)
        norms: dict[str, str] = {}
        for v in self.paths.values():
            for p in _as_list(v) if v else []:
                with read_cache(p) as f:  # the header only: the datasets validate the pairs
                    norms[p] = cache_normalization(f)
        if len(set(norms.values())) > 1:
            raise ValueError(f"caches mix coordinate normalisations: {norms}")
        #: coordinates: image-size normalisation for DETRAC and dynamic-warp caches, K^{-1} otherwise
        self.normalization = next(iter(norms.values()))

    def dataset(self, split: str) -> Dataset:
        path = self.paths[split]
        if path is None:
            raise ValueError(f"no {split} cache given (data.{split}=...)")
        if split != "train":
            evals = [
                PreparedPairs(p, self.features, mix=self.mix, mix_seed=self.val_seed) for p in _as_list(path)
            ]
            return evals[0] if len(evals) == 1 else ConcatPairs(evals)
        parts: list[Dataset] = [
            PreparedPairs(p, self.features, self.max_rows, mix=self.mix, roll=self.roll) for p in path
        ]
        if self.synthetic:
            from lmc_kornia.data.datasets.synthetic import SyntheticConfig
            from lmc_kornia.data.datasets.synthetic_module import SyntheticPairs

            syn = dict(self.synthetic)
            size, seed = int(syn.pop("size")), int(syn.pop("seed", 0))
            gen = {k: tuple(v) if isinstance(v, list | tuple) else v for k, v in syn.items()}
            cfg = replace(SyntheticConfig(), **gen)  # type: ignore[arg-type]
            if (cfg.mode == "static") != (self.normalization == "intrinsics"):
                raise ValueError(
                    f"synthetic mode {cfg.mode!r} does not match the caches' {self.normalization!r}"
                )
            parts.append(SyntheticPairs(size, seed, cfg))
        return parts[0] if len(parts) == 1 else ConcatPairs(parts)

    def _collate(self, items: list[dict[str, Any]]) -> Any:
        return pad_collate(items, self.eig)

    def train_dataloader(self) -> DataLoader:
        ds = self.dataset("train")
        stream = self.stream(len(ds), self.batch_size, self.seed)  # type: ignore[arg-type]
        return self._loader(ds, batch_sampler=stream, collate_fn=self._collate)
