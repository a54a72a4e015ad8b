"""Warm starts: a new model initialised from a trained weight (``train init_from=<name or path>``)."""

from __future__ import annotations

import logging

import torch

from lmc_kornia.refiner import LMCRefiner
from lmc_kornia.training.module import LMCLightningModule

log = logging.getLogger(__name__)
#: the geometry embedding, the one layer whose inputs depend on the model's options
EMBED = "geom_embed.weight"


def init_from(module: LMCLightningModule, source: str) -> int:
    """Warm start: copy every tensor of a weight (name or path) whose name and shape match.

    E.g. LMCNet-F from the coordinates-only model: everything but the feature embedding is
    copied (the geometry embedding by input channel name, :func:`_embed_by_name`). Returns the
    number of tensors copied (logged, and recorded in the meta).
    """
    net = LMCRefiner.from_pretrained(source).net
    theirs, mine = net.state_dict(), module.net.state_dict()
    same = {k: v for k, v in theirs.items() if k in mine and mine[k].shape == v.shape}
    src, dst = theirs.get(EMBED), mine.get(EMBED)
    # other geometry inputs (geom_feats, side channels): each input channel from the source's channel
    # of the same name, so a weight that reads more starts as the source on the source's inputs
    other_inputs = _embed_inputs(net.conf) != _embed_inputs(module.net.conf)
    if src is not None and dst is not None and src.shape[0] == dst.shape[0] and other_inputs:
        same[EMBED] = _embed_by_name(src, net.conf, dst, module.net.conf)
    for k, v in theirs.items():  # any other layer with more input channels here:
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


def _embed_inputs(conf: dict) -> list[str]:
    """Names of the geometry embedding's input channels: 6 of the correspondence, the
    ``geom_feats``, then each side channel's value and its "present" flag (model/side.py)."""
    side = list(conf.get("side_info") or [])
    geom = [f"geom_feats{i}" for i in range(int(conf.get("geom_feats_dim") or 0))]
    return [f"xs{i}" for i in range(6)] + geom + side + [f"{n} present" for n in side]


def _embed_by_name(theirs: torch.Tensor, their_conf: dict, mine: torch.Tensor, my_conf: dict) -> torch.Tensor:
    """The embedding's weight with each input channel copied from the source's channel of the
    same name; a channel the source lacks starts at zero (so the model is the source on inputs
    without it), e.g. ``match_scores`` added to a weight that reads ``ratio`` and ``mutual``."""
    src = {n: j for j, n in enumerate(_embed_inputs(their_conf))}
    out = mine.new_zeros(mine.shape)
    for j, name in enumerate(_embed_inputs(my_conf)):
        if name in src:
            out[:, j] = theirs[:, src[name]]
    return out
