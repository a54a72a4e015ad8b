r"""``python -m lmc_kornia.hloc_filter`` (``lmc-hloc-filter``): LMCNet between hloc's matching and mapping.

Reads hloc's ``features.h5``, ``matches.h5`` and a pairs list and writes a ``matches.h5`` of the
same layout in which the matches LMCNet rejects are ``-1`` (:mod:`lmc_kornia.hloc`); pairs not in
the list are copied untouched. Then point hloc's triangulation or localisation at ``output``.
``cameras=`` (optional) gives per-image intrinsics in hloc's query-list format.

Example::

    python -m lmc_kornia.hloc_filter features=outputs/sfm/features.h5 matches=outputs/sfm/matches.h5 \
        pairs=outputs/sfm/pairs.txt output=outputs/sfm/matches-lmc.h5 cameras=queries_with_intrinsics.txt
"""

from __future__ import annotations

import json
import logging

import hydra
from omegaconf import DictConfig

from lmc_kornia.cli.entry_points import user_errors
from lmc_kornia.hloc import filter_matches, read_cameras
from lmc_kornia.refiner import LMCRefiner
from lmc_kornia.runtime import match_threads_to_cpus, tune_malloc

log = logging.getLogger(__name__)


def run(cfg: DictConfig) -> dict[str, int]:
    """Check the config and filter; returns the counts."""
    for key in ("features", "matches", "pairs", "output"):
        if not cfg.get(key):
            raise ValueError(f"hloc_filter needs {key}=<path> (features, matches, pairs, output)")
    if cfg.threshold is not None and not 0.0 <= float(cfg.threshold) <= 1.0:
        raise ValueError(f"threshold is on the inlier probability and must be in [0, 1], got {cfg.threshold}")
    refiner = LMCRefiner.from_pretrained(
        cfg.checkpoint, backend=cfg.backend, prefilter=cfg.prefilter, turn_search=cfg.turn_search
    )
    if cfg.threshold is not None:  # one threshold for every pair
        refiner.threshold, refiner.threshold_ratio_tested = float(cfg.threshold), None
    cameras = read_cameras(cfg.cameras) if cfg.cameras else None
    counts = filter_matches(
        cfg.features,
        cfg.matches,
        cfg.pairs,
        cfg.output,
        refiner,
        cameras,
        cfg.pseudo_focal,
        batch_size=cfg.batch_size,
        device=cfg.device,
        matcher=cfg.matcher,
    )
    log.info("hloc_filter: %s", json.dumps(counts))
    return counts


@hydra.main(version_base="1.3", config_path="pkg://lmc_kornia.conf.hloc", config_name="hloc_filter")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (console script ``lmc-hloc-filter``)."""
    tune_malloc()
    match_threads_to_cpus()
    with user_errors("hloc_filter"):
        print(json.dumps(run(cfg)))


if __name__ == "__main__":
    main()
