"""The evaluation's stage cache: local features per image and putative matches per pair, in HDF5.

``<cache_dir>/features-<hash>.h5`` holds one group per image, named by the SHA-1 of the image
file's bytes, with ``xy``, ``response``, ``size``, ``angle``, ``desc`` and the image size ``hw``;
``matches-<hash>.h5`` (its hash includes the features') one group per pair of image keys with
``idx``, ``ratio``, ``mutual``, ``dist``. The hashes are of the settings, so a run with another
detector or matcher never reads these results, and a run with a new pruner or estimator reuses
them; keyed by content, a cached result is never reused for another image of the same name
(another folder, a file changed in place). Groups are written with the cache protocol of
:mod:`lmc_kornia.data.pipeline.cache` (temporary name, rename): an interrupted run leaves none
half-written. Several processes may share a ``cache_dir`` (the shards of ``shard=i/n`` run side by
side, a user reading the cache): HDF5 locks a file while one of them has it open, and the others
wait for the lock (:func:`open_locked`) instead of failing.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from lmc_kornia.data.pipeline.cache import drop_partial, is_lock_error, write_group
from lmc_kornia.twoview.features import detect
from lmc_kornia.twoview.io import read_gray
from lmc_kornia.twoview.matching import match_features

#: matching settings only LightGlue reads (left out of the other matchers' cache hashes)
_LIGHTGLUE_KEYS = ("filter_threshold", "lightglue_weights")

#: how long a process waits for another one's lock on a cache file before giving up (s)
LOCK_TIMEOUT_S = 60.0


def open_locked(path: Path, mode: str, timeout_s: float | None = None) -> h5py.File:
    """``h5py.File(path, mode)``, retried while another process holds the file's HDF5 lock.

    HDF5 refuses to open a file another process has open for writing (or, for writing, one it
    has open at all) with ``OSError`` ("unable to lock file", errno 11). Each of our accesses
    holds the lock for milliseconds, so waiting is the right answer; after ``timeout_s`` (default
    :data:`LOCK_TIMEOUT_S`) the error names the file and what holds it.
    """
    wait = LOCK_TIMEOUT_S if timeout_s is None else timeout_s
    deadline = time.monotonic() + wait
    delay = 0.01
    while True:
        try:
            return h5py.File(path, mode)
        except OSError as err:
            locked = is_lock_error(err)
            if not locked or time.monotonic() > deadline:
                if locked:
                    raise OSError(
                        f"{path}: another process has held this cache file's HDF5 lock for more than "
                        f"{wait:g} s (another evaluate with the same cache_dir, "
                        "or a program that keeps it open); close it or use another cache_dir"
                    ) from err
                raise
            time.sleep(delay)
            delay = min(2 * delay, 0.2)


def settings_hash(conf: Any) -> str:
    """A short hash of settings (JSON with sorted keys)."""
    return hashlib.sha1(json.dumps(conf, sort_keys=True, default=str).encode()).hexdigest()[:12]


class StageCache:
    """Features and matches cached in two HDF5 files keyed by settings hashes (see the module).

    Args:
        cache_dir: the folder; features: ``detector``, ``num_features``, ``contrast_threshold``,
            ``weights``, ``resize_max``; matching: ``matcher``, ``ratio`` (LightGlue:
            ``filter_threshold``, ``lightglue_weights``).

    ``stats`` counts what was computed and what was read, ``time_ms`` the time spent computing,
    per stage.
    """

    def __init__(self, cache_dir: str | Path, features: dict[str, Any], matching: dict[str, Any]) -> None:
        self.features, self.matching = dict(features), dict(matching)
        if self.matching.get("matcher") != "lightglue":
            for key in _LIGHTGLUE_KEYS:
                self.matching.pop(key, None)
        fh = settings_hash(self.features)
        mh = settings_hash({"features": fh, **self.matching})
        root = Path(cache_dir)
        root.mkdir(parents=True, exist_ok=True)
        self.feat_path, self.match_path = root / f"features-{fh}.h5", root / f"matches-{mh}.h5"
        for path in (self.feat_path, self.match_path):
            with open_locked(path, "a") as f:
                drop_partial(f)
        self.stats = {"features": {"computed": 0, "cached": 0}, "matches": {"computed": 0, "cached": 0}}
        self.time_ms = {"features": 0.0, "matches": 0.0}

    def _cached(
        self, path: Path, key: str, stage: str, compute: Callable[[], dict[str, np.ndarray]]
    ) -> dict[str, np.ndarray]:
        """The arrays of group ``key`` in ``path``, computed (timed, written atomically) if absent."""
        with open_locked(path, "r") as f:
            if key in f:
                self.stats[stage]["cached"] += 1
                return {k: np.asarray(f[key][k]) for k in f[key]}
        t0 = time.perf_counter()
        data = compute()
        self.time_ms[stage] += 1000 * (time.perf_counter() - t0)
        self.stats[stage]["computed"] += 1
        with open_locked(path, "a") as f:
            if key not in f:  # another process sharing the cache may have written it meanwhile
                write_group(f, key, data)
        return data

    def attributes(self, path: Path) -> tuple[dict[str, torch.Tensor], np.ndarray, str]:
        """The keypoint attribute dict of ``path``, its image size ``(H, W)`` and its cache key."""

        def compute() -> dict[str, np.ndarray]:
            img = read_gray(path)
            hw = np.array(img.shape[:2], dtype=np.float64)
            attr = detect(
                img,
                self.features["detector"],
                self.features["num_features"],
                self.features["contrast_threshold"],
                self.features.get("weights"),
                self.features.get("resize_max"),
            )
            return {**{k: v.numpy() for k, v in attr.items()}, "hw": hw}

        key = hashlib.sha1(path.read_bytes()).hexdigest()
        data = self._cached(self.feat_path, key, "features", compute)
        hw = data.pop("hw")
        return {k: torch.from_numpy(v) for k, v in data.items()}, hw, key

    def matches(
        self,
        key0: str,
        key1: str,
        a0: dict[str, torch.Tensor],
        a1: dict[str, torch.Tensor],
        hw0: np.ndarray | None = None,
        hw1: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """The putative matches of the images with feature keys ``key0``, ``key1`` (cached);
        LightGlue also needs the image sizes ``(H, W)``."""
        if self.matching["matcher"] == "lightglue" and (hw0 is None or hw1 is None):
            raise ValueError("matcher 'lightglue' needs the image sizes hw0, hw1")  # before the cache

        def compute() -> dict[str, np.ndarray]:
            return match_features(a0, a1, hw0, hw1, self.matching)

        return self._cached(self.match_path, f"{key0}_{key1}", "matches", compute)
