"""Side information: ``ratio`` (Lowe's ``d1 / d2``), ``mutual`` (0/1) and ``match_scores`` (a
learned matcher's confidence), each a value and a "present" flag (why: docs/usage.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from lmc_kornia.checks import CHECKS

#: every side channel, in the order of the embedding's input channels
SIDE_CHANNELS = ("ratio", "mutual", "match_scores")
#: the matchers' kinds and the channels each gives
SOURCES = {"descriptor matching": ("ratio", "mutual"), "a learned matcher": ("match_scores",)}
_HOW = {
    "ratio": "ratio= (B, N): Lowe's d1/d2 of each match (LMCMatcher computes it from the descriptors)",
    "mutual": "mutual= (B, N): 1 for mutual nearest neighbours (LMCMatcher computes it)",
    "match_scores": "match_scores= (B, N): the learned matcher's confidence in [0, 1]",
}


def check_side_info(names: Sequence[str]) -> list[str]:
    """The ``side_info`` option as a list in :data:`SIDE_CHANNELS` order; unknown names refused."""
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ValueError(
            f"LMCNet option side_info must be a list of names from {SIDE_CHANNELS}, got {names!r}"
        )
    unknown = sorted(set(names) - set(SIDE_CHANNELS))
    if unknown:
        raise ValueError(f"unknown side_info channels {unknown}; known: {list(SIDE_CHANNELS)}")
    return [n for n in SIDE_CHANNELS if n in names]


def accepted_sets(side_info: Sequence[str]) -> list[tuple[str, ...]]:
    """The sets of channels an input may give to a weight with these ``side_info`` channels."""
    return [s for s in (tuple(c for c in chans if c in side_info) for chans in SOURCES.values()) if s]


def side_tensor(
    side_info: Sequence[str],
    inputs: Mapping[str, Tensor | None],
    like: Tensor,
    mask: Tensor | None = None,
    rows: Mapping[str, Tensor] | None = None,
) -> Tensor | None:
    """The network's side input :math:`(B, N, 2S)`, ``S = len(side_info)``, from per-match tensors.

    Args:
        side_info: the weight's channels; inputs: ``ratio``, ``mutual``, ``match_scores`` :math:`(B, N)`.
        like: the correspondences :math:`(B, N, 4)`; mask: :math:`(B, N)` real rows.
        rows: per channel, :math:`(B,)` bools: the pairs that carry it (a training batch mixing
            descriptor matches and a learned matcher's; default: every pair of a given tensor).

    Returns None for a coordinates-only weight, else the ``S`` values then the ``S`` present flags.
    Raises ValueError naming missing channels, a wrong shape or values outside [0, 1].
    """
    if not side_info:
        return None
    b, n = like.shape[:2]
    carried = {}
    for name in side_info:
        r = (rows or {}).get(name)
        if inputs.get(name) is None:
            carried[name] = torch.zeros(b, dtype=torch.bool)
        else:
            carried[name] = torch.ones(b, dtype=torch.bool) if r is None else r.detach().bool().cpu()
    sets = accepted_sets(side_info)
    if rows:  # the channel sets of the batch's pairs
        patterns = {frozenset(c for c in side_info if bool(carried[c][i])) for i in range(b)}
    else:
        patterns = {frozenset(c for c in side_info if inputs.get(c) is not None)}
    for given in patterns:
        if any(given == set(s) for s in sets):
            continue
        wants = " or ".join(
            f"{' and '.join(s)} ({kind})"
            for kind, s in zip(SOURCES, (tuple(c for c in ch if c in side_info) for ch in SOURCES.values()))
            if s
        )
        best = min(sets, key=lambda s: len(set(s) - given))
        missing = [c for c in best if c not in given]
        extra = sorted(given - set(best))
        raise ValueError(
            f"this weight was trained with side information and needs {wants}; "
            f"got {sorted(given) or 'none'}"
            + (f"; missing: {'; '.join(_HOW[c] for c in missing)}" if missing else "")
            + (f"; not given together with the others: {extra}" if extra and not missing else "")
        )
    m = torch.ones(b, n, dtype=torch.bool, device=like.device) if mask is None else mask
    cols, flags = [], []
    for name in side_info:
        real = m & carried[name].to(like.device)[:, None]
        flags.append(real.to(like.dtype))
        v = inputs.get(name)
        if v is None:
            cols.append(like.new_zeros(b, n))
            continue
        if not isinstance(v, Tensor) or tuple(v.shape) != (b, n):
            shape = tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__
            raise ValueError(f"{name} must have shape (B, N) = {(b, n)}, got {shape}")
        v = v.to(device=like.device, dtype=like.dtype)
        if CHECKS:
            vals = v[real]
            if not bool(torch.isfinite(vals).all()) or bool((vals < 0).any()) or bool((vals > 1).any()):
                raise ValueError(f"{name} must hold values in [0, 1] on real rows (no NaN/Inf)")
        cols.append(torch.where(real, v, torch.zeros_like(v)))
    return torch.stack(cols + flags, -1)


def prefer_learned(side_info: Sequence[str], rows: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Which pairs feed which channels, a learned matcher's scores first: a pair that carries
    ``match_scores`` (LightGlue's matches, whose descriptors give ``ratio`` and ``mutual`` too)
    feeds a weight that reads ``match_scores`` those alone, as it was trained.

    ``rows``: channel → :math:`(B,)` bools (the pairs that carry it); returns the pairs that feed it.
    """
    out = {k: v.bool() for k, v in rows.items()}
    learned = out.get("match_scores")
    if learned is not None and "match_scores" in side_info:
        for k in SOURCES["descriptor matching"]:
            if k in out:
                out[k] = out[k] & ~learned
    return out


def batch_side(side_info: Sequence[str], batch: Mapping[str, Tensor]) -> Tensor | None:
    """:func:`side_tensor` of a padded training batch (``pad_collate``: ``<channel>_given`` (B,)
    says which pairs carry a channel), each pair feeding the channels of :func:`prefer_learned`."""
    rows = {k: batch[f"{k}_given"] for k in SIDE_CHANNELS if f"{k}_given" in batch}
    return side_tensor(side_info, batch, batch["xs"], batch["mask"], prefer_learned(side_info, rows))


#: the pre-filters of :func:`prefilter_mask`; ``"auto"``: ``"mutual"`` for weights reading ``mutual``
PREFILTERS = ("auto", "none", "mutual")
#: logits are clipped to ±LOGIT_CLIP before the sigmoid (the reference's clipping)
LOGIT_CLIP = 10.0
#: the logit of a match the pre-filter drops: the clip's floor (sigmoid(-10) = 4.5e-5)
PREFILTERED_LOGIT = -LOGIT_CLIP


def inlier_probabilities(logits: Tensor) -> Tensor:
    """``sigmoid`` of the logits clipped at ±:data:`LOGIT_CLIP` (the reference's clipping), any shape."""
    return torch.sigmoid(logits.clamp(-LOGIT_CLIP, LOGIT_CLIP))


def resolve_prefilter(prefilter: str, side_info: Sequence[str]) -> str:
    """``"none"`` or ``"mutual"``: ``prefilter`` with ``"auto"`` resolved for a weight's ``side_info``."""
    if prefilter not in PREFILTERS:
        raise ValueError(f"prefilter must be one of {PREFILTERS}, got {prefilter!r}")
    if prefilter == "auto":
        return "mutual" if "mutual" in side_info else "none"
    if prefilter == "mutual" and "mutual" not in side_info:
        raise ValueError(
            "prefilter='mutual' needs a weight that reads the mutual flag (side_info with 'mutual'); "
            f"this one reads {list(side_info) or 'coordinates only'}"
        )
    return prefilter


def prefilter_mask(prefilter: str, given: Mapping[str, Tensor | None], mask: Tensor) -> Tensor:
    """The rows scored :math:`(B, N)`: with ``prefilter="mutual"`` and descriptor cues (``mutual``, no
    ``match_scores``) ``mask & mutual``, else ``mask``. The mutual subset scores better and faster
    (docs/regimes_eval.md); a learned matcher's matches are not filtered."""
    mutual = given.get("mutual")
    if prefilter == "none" or mutual is None or given.get("match_scores") is not None:
        return mask
    return mask & (mutual.to(mask.device) > 0.5)


def descriptor_cues(
    desc0: Tensor, desc1: Tensor, idxs: Tensor, dm: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """``ratio`` and ``mutual`` :math:`(M,)` of matches ``idxs`` :math:`(M, 2)` between descriptors.

    Args:
        desc0, desc1: :math:`(N_0, D)`, :math:`(N_1, D)`; idxs: kornia's nearest-neighbour matches.
        dm: their L2 distance matrix :math:`(N_0, N_1)` if the caller has it.

    Returns:
        Lowe's ``d1/d2`` of each ``desc0`` row (1 without a second neighbour) and the mutual flag.
    """
    dm = torch.cdist(desc0.float(), desc1.float()) if dm is None else dm.float()
    i0, i1 = idxs[:, 0].long(), idxs[:, 1].long()
    if dm.shape[1] >= 2:
        first, second = dm[i0].topk(2, dim=1, largest=False).values.unbind(1)
        ratio = torch.where(second > 0, first / second.clamp_min(torch.finfo(second.dtype).tiny), 1.0)
    else:
        ratio = torch.ones(len(i0), device=dm.device)
    mutual = (dm.argmin(0)[i1] == i0).float()
    return ratio.clamp(0.0, 1.0), mutual


#: a pair whose every match has a Lowe ratio at or below this was ratio-tested by its matcher
RATIO_TESTED_MAX = 0.9


def ratio_tested(given: Mapping[str, Tensor | None], mask: Tensor) -> Tensor:
    """:math:`(B,)` bools: the pairs given as a ratio test's survivors (descriptor cues, no
    ``match_scores``, every real row's ``ratio`` <= :data:`RATIO_TESTED_MAX`). Plain nearest
    neighbours of a few hundred keypoints or more always hold ambiguous matches above it."""
    ratio = given.get("ratio")
    if ratio is None or given.get("match_scores") is not None:
        return torch.zeros(mask.shape[0], dtype=torch.bool, device=mask.device)
    high = (ratio.to(mask.device) > RATIO_TESTED_MAX) & mask
    return mask.any(1) & ~high.any(1)


def pair_thresholds(
    threshold: float,
    threshold_ratio_tested: float | None,
    mask: Tensor,
    given: Mapping[str, Tensor | None],
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """:math:`(B,)` each pair's threshold on the inlier probability: ``threshold_ratio_tested`` for
    the :func:`ratio_tested` pairs where a weight has one (ratio-test survivors hold fewer
    outliers; its value is chosen on validation pose AUC, docs/training.md), else ``threshold``."""
    out = torch.full(mask.shape[:1], float(threshold), dtype=dtype, device=mask.device)
    if threshold_ratio_tested is None:
        return out
    return out.masked_fill(ratio_tested(given, mask), float(threshold_ratio_tested))
