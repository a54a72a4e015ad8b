"""Batching pairs with different numbers of correspondences: padding plus a mask.

The reference cut every batch to its smallest pair, throwing correspondences away; here
every pair keeps all its rows, padded to the largest N of the batch, and ``mask`` marks the
real ones (the network, losses and metrics all honour it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lmc_kornia.graph import laplacian_eigs
from lmc_kornia.model.side import SIDE_CHANNELS


def pad_collate(items: Sequence[dict[str, Any]], eig: dict[str, Any] | None = None) -> dict[str, Tensor]:
    """Stack pair dicts into a padded batch.

    Args:
        items: dicts with ``xs`` :math:`(N_i, 4)`, ``labels`` :math:`(N_i,)` in {+1, −1, 0}
            and optionally ``virtual`` :math:`(V, 4)`, ``R`` (3, 3), ``t`` (3,), ``K0``, ``K1``,
            ``hw`` (2,), ``image_feats`` :math:`(N_i, C)`, ``geom_feats`` :math:`(N_i, C)`,
            side information ``ratio``, ``mutual``, ``match_scores`` :math:`(N_i,)` (a key some
            items lack is stacked with zeros there and ``<key>_given`` :math:`(B,)` says which have it).
        eig: if given, ``{"k_e", "knn", "sigma", "min_weight", "laplacian"}``: eigenpairs are
            computed here (in the data workers) and added as ``eigvals``/``eigvecs``.

    Returns:
        ``xs`` :math:`(B, N, 4)`, ``mask`` :math:`(B, N)`, ``labels`` :math:`(B, N)` float
        (0 on padding), ``has_pose`` :math:`(B,)`, and the stacked optional keys.
    """
    if not items:
        raise ValueError("pad_collate needs at least one item")
    b = len(items)
    n = max(len(it["xs"]) for it in items)
    xs = torch.zeros(b, n, 4, dtype=torch.float32)
    labels = torch.zeros(b, n, dtype=torch.float32)
    mask = torch.zeros(b, n, dtype=torch.bool)
    out: dict[str, Tensor] = {}
    for i, it in enumerate(items):
        k = len(it["xs"])
        xs[i, :k] = torch.as_tensor(np.asarray(it["xs"]), dtype=torch.float32)
        labels[i, :k] = torch.as_tensor(np.asarray(it["labels"]), dtype=torch.float32)
        mask[i, :k] = True
    for key in ("image_feats", "geom_feats"):
        if key in items[0]:
            c = np.asarray(items[0][key]).shape[-1]
            f = torch.zeros(b, n, c, dtype=torch.float32)
            for i, it in enumerate(items):
                f[i, : len(it["xs"])] = torch.as_tensor(np.asarray(it[key]), dtype=torch.float32)
            out[key] = f
    for key in SIDE_CHANNELS:  # per-match side information (B, N), 0 on padding and where absent
        given = [it.get(key) is not None for it in items]
        if any(given):
            v = torch.zeros(b, n, dtype=torch.float32)
            for i, it in enumerate(items):
                if given[i]:
                    v[i, : len(it["xs"])] = torch.as_tensor(np.asarray(it[key], dtype=np.float32))
            out[key] = v
            out[f"{key}_given"] = torch.tensor(given)
    has_pose = torch.tensor([("R" in it and it["R"] is not None) for it in items])
    if bool(has_pose.any()):
        eye = np.eye(3)
        out["R"] = torch.as_tensor(np.stack([it.get("R", eye) for it in items]), dtype=torch.float32)
        out["t"] = torch.as_tensor(
            np.stack([np.reshape(it.get("t", np.zeros(3)), 3) for it in items]), dtype=torch.float32
        )
        if any("virtual" in it for it in items):
            v = max(len(it.get("virtual", ())) for it in items)
            virt = torch.zeros(b, v, 4, dtype=torch.float32)
            for i, it in enumerate(items):
                if "virtual" in it:
                    virt[i] = torch.as_tensor(np.asarray(it["virtual"]), dtype=torch.float32)
            out["virtual"] = virt
    if all("eigvals" in it for it in items) and len({len(it["eigvals"]) for it in items}) == 1:
        ke = len(items[0]["eigvals"])  # eigenpairs cached with the pairs: padding rows stay zero
        vecs = torch.zeros(b, n, ke, dtype=torch.float32)
        for i, it in enumerate(items):
            vecs[i, : len(it["xs"])] = torch.as_tensor(np.asarray(it["eigvecs"]), dtype=torch.float32)
        out["eigvals"] = torch.as_tensor(np.stack([it["eigvals"] for it in items]), dtype=torch.float32)
        out["eigvecs"] = vecs
    for key in ("K0", "K1", "hw"):
        if all(key in it for it in items):
            out[key] = torch.as_tensor(np.stack([it[key] for it in items]), dtype=torch.float32)
    out.update(xs=xs, mask=mask, labels=labels, has_pose=has_pose)
    if eig is not None and "eigvals" not in out:
        out["eigvals"], out["eigvecs"] = laplacian_eigs(xs, mask=mask, **eig)
    return out
