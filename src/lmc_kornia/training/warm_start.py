"""Warm starts: a new model initialised from a trained weight (``train init_from=<name or path>``)."""

from __future__ import annotations

import logging

import torch

from lmc_kornia.refiner import LMCRefiner
from lmc_kornia.training.module import LMCLightningModule

log = logging.getLogger(__name__)


def init_from(module: LMCLightningModule, source: str) -> int:
    """Warm start: copy every tensor of a weight (name or path) whose name and shape match.

    E.g. LMCNet-F from the coordinates-only model: everything but the feature embedding is
    copied. Returns the number of tensors copied (logged, and recorded in the meta).
    """
    theirs = LMCRefiner.from_pretrained(source).net.state_dict()
    mine = module.net.state_dict()
    same = {k: v for k, v in theirs.items() if k in mine and mine[k].shape == v.shape}
    for k, v in theirs.items():  # a layer with more input channels here (e.g. + geom_feats):
        w = mine.get(k)  # its first channels from the weight, the new ones start at zero
        widen = w is not None and k not in same and w.dim() == v.dim() >= 2 and w.shape[0] == v.shape[0]
        if widen and w is not None and w.shape[2:] == v.shape[2:] and w.shape[1] > v.shape[1]:
            same[k] = torch.cat([v, v.new_zeros(v.shape[0], w.shape[1] - v.shape[1], *v.shape[2:])], 1)
    mine.update(same)
    module.net.load_state_dict(mine)
    log.info("initialised %d of %d tensors from %s", len(same), len(mine), source)
    if len(same) < 0.5 * len(mine):
        log.warning(
            "init_from=%s: only %d of %d tensors fit this model (another architecture?); the rest "
            "start from random values",
            source,
            len(same),
            len(mine),
        )
    return len(same)
