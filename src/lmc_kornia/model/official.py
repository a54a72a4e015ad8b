"""The authors' checkpoint layout: their key names, and loading their ``model_best.pth`` files.

``{'network_state_dict': ..., 'step': ...}`` with the module names of their implementation
(``geom_feats_embed``, ``lmcblock_list``, ...). :func:`official_to_ours` renames the keys;
:func:`load_official` infers LMCNet or LMCNet-F (feature sizes, block count) from them and loads
strictly, so the reference logits are reproduced number for number.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from lmc_kornia.model.weights import load_checkpoint_file

_OFFICIAL_KEY_MAP: list[tuple[str, str]] = [
    (r"^(geom|image)_feats_embed\.0\.", r"\1_embed."),
    (r"^(geom|image)_feats_embed\.1\.conv\.1\.", r"\1_cn.unit1.bn."),
    (r"^(geom|image)_feats_embed\.1\.conv\.3\.", r"\1_cn.unit1.conv."),
    (r"^(geom|image)_feats_embed\.1\.conv\.5\.", r"\1_cn.unit2.bn."),
    (r"^(geom|image)_feats_embed\.1\.conv\.7\.", r"\1_cn.unit2.conv."),
    (r"^lmcblock_list\.", "blocks."),
    (r"\.(lc\d)\.knn_feats\.ds_net\.", r".\1.down."),
    (r"\.(lc\d)\.knn_feats\.mlp\.0\.", r".\1.mlp_in."),
    (r"\.(lc\d)\.knn_feats\.mlp\.1\.", r".\1.mlp_bn."),
    (r"\.(lc\d)\.knn_feats\.mlp\.3\.", r".\1.mlp_out."),
    (r"\.(lc\d)\.conv_out\.", r".\1.up."),
    (r"\.(cn\d)\.conv\.1\.", r".\1.unit1.bn."),
    (r"\.(cn\d)\.conv\.3\.", r".\1.unit1.conv."),
    (r"\.(cn\d)\.conv\.5\.", r".\1.unit2.bn."),
    (r"\.(cn\d)\.conv\.7\.", r".\1.unit2.conv."),
    (r"\.(cr\d)\.filter\.1\.", r".\1.filter.unit1.bn."),
    (r"\.(cr\d)\.filter\.3\.", r".\1.filter.unit1.conv."),
    (r"\.(cr\d)\.filter\.5\.", r".\1.filter.unit2.bn."),
    (r"\.(cr\d)\.filter\.7\.", r".\1.filter.unit2.conv."),
    (r"\.cluster\.(down|up)\.conv\.1\.", r".cluster.\1.bn."),
    (r"\.cluster\.(down|up)\.conv\.3\.", r".cluster.\1.conv."),
    (r"\.cluster\.mlp_cluster\.conv1\.1\.", ".cluster.filter.unit1.bn."),
    (r"\.cluster\.mlp_cluster\.conv1\.3\.", ".cluster.filter.unit1.conv."),
    (r"\.cluster\.mlp_cluster\.conv2\.0\.", ".cluster.filter.spatial.bn."),
    (r"\.cluster\.mlp_cluster\.conv2\.2\.", ".cluster.filter.spatial.conv."),
    (r"\.cluster\.mlp_cluster\.conv3\.2\.", ".cluster.filter.unit3.bn."),
    (r"\.cluster\.mlp_cluster\.conv3\.4\.", ".cluster.filter.unit3.conv."),
    (r"^prob_predictor\.0\.", "predictor_bn."),
    (r"^prob_predictor\.2\.", "predictor."),
]


def official_to_ours(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Rename the authors' checkpoint keys to ours (values unchanged, shapes not yet fitted)."""
    out = {}
    for key, value in state_dict.items():
        new = key
        for pattern, repl in _OFFICIAL_KEY_MAP:
            new = re.sub(pattern, repl, new)
        out[new] = value
    return out


def load_official(
    net_class: type[torch.nn.Module],
    path: str | Path | Mapping[str, Any],
    map_location: str | torch.device = "cpu",
    source: str | None = None,
    **conf: Any,
) -> Any:
    """A ``net_class`` (:class:`~lmc_kornia.model.LMCNet`) from the authors' layout (see
    :meth:`LMCNet.from_official_checkpoint`, which passes its class: this module imports no network)."""
    if isinstance(path, Mapping):
        ckpt, name = path, source or "<dict>"
    else:
        # the authors' files hold plain tensors and an int: safe with weights_only
        ckpt, name = load_checkpoint_file(path, map_location), source or str(path)
    if not isinstance(ckpt, Mapping) or "network_state_dict" not in ckpt:
        raise ValueError(f"{name}: not an official LMCNet checkpoint (no 'network_state_dict' key)")
    sd = official_to_ours(ckpt["network_state_dict"])
    if "geom_embed.weight" not in sd:
        raise ValueError(f"{name}: no geom_feats_embed weights; not an LMCNet checkpoint")
    inferred = {
        "geom_feats_dim": int(sd["geom_embed.weight"].shape[1]) - 6,
        "image_feats_dim": int(sd["image_embed.weight"].shape[1]) if "image_embed.weight" in sd else 0,
        "num_blocks": len({k.split(".")[1] for k in sd if k.startswith("blocks.")}),
        "channels": int(sd["geom_embed.weight"].shape[0]),
    }
    net = net_class(**{**inferred, **conf})
    own = net.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    wrong = sorted(k for k in set(own) & set(sd) if sd[k].numel() != own[k].numel())
    if missing or unexpected or wrong:
        raise ValueError(
            f"{name}: checkpoint does not match LMCNet({inferred}): {len(missing)} tensors missing "
            f"{missing[:5]}, {len(unexpected)} unexpected {unexpected[:5]}, {len(wrong)} of another "
            f"size {wrong[:5]}"
        )
    net.load_state_dict({k: v.reshape(own[k].shape) for k, v in sd.items()}, strict=True)
    return net.eval()
