r"""``python -m lmc_kornia.prepare`` (or ``lmc-prepare``): a data source → the HDF5 training cache.

Images → local features → nearest-neighbour putatives → labels → one group per pair in
``output`` (:mod:`lmc_kornia.data.pipeline.cache`); ``source=<name>`` is ``conf/source/<name>.yaml``.
Resumable, safe against Ctrl-C/SIGTERM/SIGKILL between pairs, sharded with ``shard=i/n`` and
``merge=[...]`` (data/README.md).

Examples::

    python -m lmc_kornia.prepare source=scenes root=../shared/data/train_scenes output=scenes.h5 workers=2
    python -m lmc_kornia.prepare source=pairs pairs_file=pairs_with_gt.txt image_dir=. output=pairs.h5
    python -m lmc_kornia.prepare 'merge=[part0.h5,part1.h5]' output=all.h5
"""

from __future__ import annotations

import logging
import signal
import sys

import hydra
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from lmc_kornia.cli.entry_points import user_errors
from lmc_kornia.data.pipeline.build import build_cache
from lmc_kornia.data.pipeline.cache import merge_caches
from lmc_kornia.data.pipeline.jobs import Terminated, parse_shard
from lmc_kornia.runtime import match_threads_to_cpus, tune_malloc
from lmc_kornia.twoview.features import DETECTORS

log = logging.getLogger(__name__)


def prepare(cfg: DictConfig) -> dict[str, int]:
    """Check the config, build the source, run it into ``cfg.output``; returns the counts."""
    if not cfg.output:
        raise ValueError("output=<path of the HDF5 cache> is required")
    if cfg.merge is not None:  # merge=[] too: an empty list is refused, not a default source built
        return merge_caches(list(cfg.merge), cfg.output)
    if cfg.features.detector not in DETECTORS:
        raise ValueError(f"unknown features.detector {cfg.features.detector!r}; known: {list(DETECTORS)}")
    source = instantiate(cfg.source, _convert_="all")
    features = OmegaConf.to_container(cfg.features, resolve=True)
    eig = OmegaConf.to_container(cfg.cache_eigs, resolve=True) if cfg.cache_eigs else None
    return build_cache(
        source,
        cfg.output,
        features,  # type: ignore[arg-type]
        workers=cfg.workers,
        max_pairs=cfg.max_pairs,
        cache_eigs=eig,  # type: ignore[arg-type]
        shard=parse_shard(cfg.shard),
        progress=cfg.progress,
    )


@hydra.main(version_base="1.3", config_path="pkg://lmc_kornia.conf", config_name="prepare")
def main(cfg: DictConfig) -> None:
    """Hydra entry point; exits with status 143 (128 + SIGTERM) when terminated, the cache intact."""
    tune_malloc()
    match_threads_to_cpus()
    try:
        with user_errors("prepare"):
            prepare(cfg)
    except Terminated:
        if cfg.merge is not None:
            log.warning("terminated: %s is as it was before the merge; run the merge again", cfg.output)
        else:
            log.warning(
                "terminated: %s holds every pair completed so far; the same command resumes", cfg.output
            )
        sys.exit(128 + signal.SIGTERM)


if __name__ == "__main__":
    main()
