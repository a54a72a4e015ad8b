"""LMCNet (Liu et al., CVPR 2021, Fig. 3): ``xs`` :math:`(B, N, 4)` → a logit per match :math:`(B, N)`.

Equal to the authors' implementation number for number (:meth:`LMCNet.from_official_checkpoint`),
plus padded batches, on-the-fly eigenpairs, side information and the exact-solve variant.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from lmc_kornia.checks import (
    check_features,
    check_finite_rows,
    check_mask,
    check_points,
    masked_fill_rows,
)
from lmc_kornia.flat import scatter_rows
from lmc_kornia.graph import GraphLaplacian, graph_laplacian, knn_graph, laplacian_eigenpairs, solver_dtype
from lmc_kornia.model.layers import ContextNorm, LMCBlock, PruneHead, Smoother
from lmc_kornia.model.norms import MaskedBatchNorm
from lmc_kornia.model.ops import Conv1x1, full_precision, widen
from lmc_kornia.model.pruning import check_prune_conf, check_pruning, pruned_inputs
from lmc_kornia.model.side import check_side_info


def _cast(f: Tensor | None, dtype: torch.dtype) -> Tensor | None:
    """A floating feature tensor in the network's dtype (others unchanged, for the checks to name)."""
    return f.to(dtype) if isinstance(f, Tensor) and f.is_floating_point() else f


def _check_conf(c: dict[str, Any]) -> None:
    """Reject options the network cannot be built or run with, naming the option."""
    # far above any published setting: beyond them one layer's buffers reach tens of GB
    bounds = (
        ("channels", 1, 4096),
        ("clusters", 1, 4096),
        ("num_blocks", 0, 64),
        ("knn", 1, 256),
        ("k_e", 1, 4096),
    )
    for key, low, high in bounds:
        if not isinstance(c[key], int) or isinstance(c[key], bool) or not low <= c[key] <= high:
            raise ValueError(f"LMCNet option {key} must be an int in [{low}, {high}], got {c[key]!r}")
    for key in ("image_feats_dim", "geom_feats_dim"):
        if not isinstance(c[key], int) or c[key] < 0:
            raise ValueError(f"LMCNet option {key} must be an int >= 0, got {c[key]!r}")
    for key in ("use_lc", "use_cr"):
        if not isinstance(c[key], bool):
            raise ValueError(f"LMCNet option {key} must be true or false, got {c[key]!r}")
    if not c["sigma"] > 0:
        raise ValueError(f"LMCNet option sigma must be > 0, got {c['sigma']!r}")
    if not 0 <= c["min_weight"] <= 1:
        raise ValueError(f"LMCNet option min_weight must be in [0, 1], got {c['min_weight']!r}")
    if not (c["eta0"] >= 0 and c["eta_init"] >= 0):
        raise ValueError(f"LMCNet options eta0, eta_init must be >= 0, got {c['eta0']!r}, {c['eta_init']!r}")
    check_prune_conf(c["prune_heads"], c["prune_after"], c["prune_threshold"], c["num_blocks"])
    choices = {
        "spectral": ("eig", "solve"),
        "laplacian": ("reference", "normalized"),
        "eig_method": ("auto", "chebyshev", "dense", "scipy"),
    }
    for key, allowed in choices.items():
        if c[key] not in allowed:
            raise ValueError(f"LMCNet option {key} must be one of {allowed}, got {c[key]!r}")


class LMCNet(nn.Module):
    """LMCNet / LMCNet-F inlier classifier.

    Args:
        **conf: overrides of :attr:`default_conf`: sizes (``channels``, ``clusters``,
            ``num_blocks``), the graph (``knn``, ``sigma``, ``min_weight``, ``laplacian``),
            smoothing (``spectral`` ``"eig"`` with ``k_e`` eigenpairs or ``"solve"`` by CG,
            ``eta0`` of the LMF residual, ``eta_init`` of the CR-Layers, ``eig_method``), inputs
            (``image_feats_dim`` 134 for LMCNet-F, ``geom_feats_dim``, ``side_info``), the
            Table 5 ablations ``use_lc``, ``use_cr``, and adaptive width (LightGlue's point
            pruning): ``prune_heads`` lists the blocks after which a :class:`PruneHead` sits;
            in eval mode, ``prune_after`` (0: off) names the head whose matches below
            probability ``prune_threshold`` are dropped before the later blocks, which run on
            the rest with their own graph and eigenpairs (:meth:`set_pruning`).

    Example:
        >>> net = LMCNet().eval()
        >>> logits = net(torch.rand(1, 300, 4) * 2 - 1)
        >>> logits.shape
        torch.Size([1, 300])
    """

    default_conf: dict[str, Any] = {
        "channels": 128,
        "clusters": 128,
        "num_blocks": 4,
        "knn": 8,
        "sigma": 0.1,
        "min_weight": 0.05,
        "laplacian": "reference",
        "spectral": "eig",
        "k_e": 32,
        "eta0": 10.0,
        "eta_init": 10.0,
        "eig_method": "auto",
        "image_feats_dim": 0,
        "geom_feats_dim": 0,
        "side_info": [],
        "use_lc": True,
        "use_cr": True,
        "prune_heads": [],
        "prune_after": 0,
        "prune_threshold": 0.05,
    }

    def __init__(self, **conf: Any) -> None:
        super().__init__()
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise ValueError(f"unknown LMCNet options {sorted(unknown)}; known: {sorted(self.default_conf)}")
        self.conf = {**copy.deepcopy(self.default_conf), **conf}
        c = self.conf
        _check_conf(c)
        c["side_info"] = check_side_info(c["side_info"])
        d = c["channels"]
        self.geom_embed = Conv1x1(6 + c["geom_feats_dim"] + 2 * len(c["side_info"]), d)
        self.geom_cn = ContextNorm(d)
        if c["image_feats_dim"]:
            self.image_embed = Conv1x1(c["image_feats_dim"], d)
            self.image_cn = ContextNorm(d)
        self.blocks = nn.ModuleList(
            LMCBlock(d, c["clusters"], c["use_lc"], c["use_cr"], c["eta_init"])
            for _ in range(c["num_blocks"])
        )
        self.predictor_bn = MaskedBatchNorm(d)
        self.predictor = Conv1x1(d, 1)
        c["prune_heads"] = sorted(c["prune_heads"])
        if c["prune_heads"]:
            self.prune_heads = nn.ModuleDict({str(k): PruneHead(d) for k in c["prune_heads"]})

    def set_pruning(self, after: int | None = None, threshold: float | None = None) -> LMCNet:
        """Change the inference pruning (``prune_after``: 0 off, or a block of ``prune_heads``;
        ``prune_threshold``); None keeps a setting. Returns ``self``."""
        c = self.conf
        after = c["prune_after"] if after is None else after
        threshold = c["prune_threshold"] if threshold is None else threshold
        check_pruning(after, threshold, c["prune_heads"])
        c["prune_after"], c["prune_threshold"] = after, float(threshold)
        return self

    @property
    def etas(self) -> dict[str, float]:
        """The learnable η of every CR-Layer, by parameter name."""
        return {k: float(v.detach()) for k, v in self.named_parameters() if k.endswith(".eta")}

    def graph_inputs(self, xs: Tensor, mask: Tensor | None = None) -> tuple[Tensor | None, Tensor | None]:
        """Eigenpairs ``(B, k_e)``, ``(B, N, k_e)`` of ``xs``'s graph, as :meth:`forward` computes them."""
        _, vals, vecs = self.graph(xs, mask)
        return vals.to(xs.dtype), vecs.to(xs.dtype)

    def graph(self, xs: Tensor, mask: Tensor | None = None) -> tuple[GraphLaplacian, Tensor, Tensor]:
        """The Laplacian of ``xs``'s graph with this model's settings and its eigenpairs (solver dtype)."""
        c = self.conf
        with torch.no_grad():
            lap = graph_laplacian(
                xs, c["knn"], c["sigma"], c["min_weight"], mask, c["laplacian"], dtype=solver_dtype(xs.device)
            )
            vals, vecs = laplacian_eigenpairs(lap, c["k_e"], method=c["eig_method"])
        return lap, vals, vecs

    def forward(
        self,
        xs: Tensor,
        image_feats: Tensor | None = None,
        geom_feats: Tensor | None = None,
        eigvals: Tensor | None = None,
        eigvecs: Tensor | None = None,
        mask: Tensor | None = None,
        side: Tensor | None = None,
        return_heads: bool = False,
    ) -> Tensor | tuple[Tensor, dict[int, Tensor]]:
        """Inlier logits of a batch of correspondences.

        Args:
            xs: :math:`(B, N, 4)` ``(x0, y0, x1, y1)``, normalised (``K^{-1}`` or image size).
            image_feats, geom_feats: LMCNet-F features :math:`(B, N, 134)`, :math:`(B, N, 2)`.
            eigvals, eigvecs: precomputed :math:`(B, k_e)`, :math:`(B, N, k_e)`; None: computed.
            mask: :math:`(B, N)` bool real rows.
            side: :math:`(B, N, 2S)` (:func:`~lmc_kornia.model.side.side_tensor`).
            return_heads: also return each pruning head's logits :math:`(B, N)` by block (training).

        Returns:
            :math:`(B, N)` logits in the parameters' dtype (inputs are cast to it); padding 0. In
            eval mode with ``prune_after`` set, a pruned row's logit is its head's (below
            ``logit(prune_threshold)``).
        """
        c = self.conf
        check_points(xs)
        m = check_mask(mask, xs)
        check_finite_rows(xs, m)
        dtype = self.predictor.weight.dtype
        xs = xs.to(dtype)
        image_feats, geom_feats = _cast(image_feats, dtype), _cast(geom_feats, dtype)
        b, n, _ = xs.shape
        if n == 0 or b == 0:
            empty = xs.new_zeros(b, n)
            return (empty, {k: empty.clone() for k in c["prune_heads"]}) if return_heads else empty
        if bool(c["image_feats_dim"]) != (image_feats is not None):
            raise ValueError(
                f"this model was built with image_feats_dim={c['image_feats_dim']}: "
                + ("pass image_feats (B, N, C)" if c["image_feats_dim"] else "do not pass image_feats")
            )
        if bool(c["geom_feats_dim"]) != (geom_feats is not None):
            raise ValueError(
                f"this model was built with geom_feats_dim={c['geom_feats_dim']}: "
                + ("pass geom_feats (B, N, C)" if c["geom_feats_dim"] else "do not pass geom_feats")
            )
        side = _cast(side, dtype)
        if bool(c["side_info"]) != (side is not None):
            raise ValueError(
                f"this model was built with side_info={c['side_info']}: "
                + ("pass side (B, N, S)" if c["side_info"] else "do not pass side")
            )
        check_features(image_feats, xs, "image_feats", c["image_feats_dim"] or None)
        check_features(geom_feats, xs, "geom_feats", c["geom_feats_dim"] or None)
        check_features(side, xs, "side", 2 * len(c["side_info"]) or None)
        for name, f in (("image_feats", image_feats), ("geom_feats", geom_feats), ("side", side)):
            if f is not None:
                check_finite_rows(f, m, name)
        xs = masked_fill_rows(xs, m)
        knn, smoother, knn_mask = self._graph_parts(xs, m, eigvals, eigvecs)
        if geom_feats is not None:
            geom_feats = masked_fill_rows(geom_feats, m)
        if image_feats is not None:
            image_feats = masked_fill_rows(image_feats, m)
        if side is not None:
            side = masked_fill_rows(side, m)
        heads: dict[int, Tensor] | None = {} if return_heads else None
        prune = not self.training and bool(c["prune_after"]) and c["prune_threshold"] > 0
        logits = self._network(xs, knn, smoother, knn_mask, image_feats, geom_feats, side, heads, prune)
        logits = logits * m.to(logits.dtype)
        if heads is not None:
            return logits, {k: v * m.to(v.dtype) for k, v in heads.items()}
        return logits

    def _graph_parts(
        self, xs: Tensor, m: Tensor, eigvals: Tensor | None = None, eigvecs: Tensor | None = None
    ) -> tuple[tuple[Tensor, Tensor | None], Smoother, Tensor | None]:
        """The LC-Layers' neighbours, the CR-Layers' smoother and the mask they take (None: no
        padding) for ``xs`` :math:`(B, N, 4)` with real rows ``m``; eigenpairs computed unless given."""
        c = self.conf
        b = xs.shape[0]
        knn_mask = None if bool(m.all()) else m
        given = c["spectral"] == "eig" and eigvals is not None and eigvecs is not None
        # the graph and eigenpairs in full precision, also under autocast (bf16-mixed training)
        with torch.no_grad(), full_precision(xs.device):
            if given:
                # precomputed eigenpairs: the LC-Layers need only the neighbours, not L
                knn_idx, _, knn_valid = knn_graph(xs, c["knn"], m)
            else:
                # float64: the eigenpairs need it, and CG reaches its 1e-8 tolerance
                lap = graph_laplacian(
                    xs,
                    c["knn"],
                    c["sigma"],
                    c["min_weight"],
                    m,
                    c["laplacian"],
                    dtype=solver_dtype(xs.device),
                )
                knn_idx, knn_valid = lap.knn_idx, lap.knn_valid
        if c["spectral"] == "solve":
            smoother = Smoother(laplacian=lap)
        else:
            if eigvals is None or eigvecs is None:
                with torch.no_grad(), full_precision(xs.device):
                    eigvals, eigvecs = laplacian_eigenpairs(lap, c["k_e"], method=c["eig_method"])
            if eigvecs.shape[:2] != xs.shape[:2] or eigvals.shape != (b, eigvecs.shape[-1]):
                raise ValueError(
                    f"eigvals/eigvecs must have shapes (B, k) and (B, N, k) for xs {tuple(xs.shape)}; "
                    f"got {tuple(eigvals.shape)} and {tuple(eigvecs.shape)}"
                )
            if not bool(torch.isfinite(eigvals).all()) or not bool(torch.isfinite(eigvecs[m]).all()):
                raise ValueError("eigvals/eigvecs hold NaN or Inf values (on real rows)")
            eigvecs = masked_fill_rows(eigvecs.to(xs.dtype), m)
            smoother = Smoother(eigvals.to(xs.dtype), eigvecs)
        # the LC-Layers use k neighbours with the node itself, the graph k + 1
        k_lc = min(c["knn"], knn_idx.shape[-1])
        valid = knn_valid[..., :k_lc]
        knn = (knn_idx[..., :k_lc], None if knn_mask is None and bool(valid.all()) else valid)
        return knn, smoother, knn_mask

    def _network(
        self,
        xs: Tensor,
        knn: tuple[Tensor, Tensor | None],
        smoother: Smoother,
        mask: Tensor | None,
        image_feats: Tensor | None,
        geom_feats: Tensor | None,
        side: Tensor | None = None,
        heads: dict[int, Tensor] | None = None,
        prune: bool = False,
    ) -> Tensor:
        """The layers of Fig. 3 on prepared inputs (no checks; no host synchronisation unless
        ``prune``). ``heads``: filled with each pruning head's logits :math:`(B, N)` by block."""
        f = self._embed(xs, smoother, mask, image_feats, geom_feats, side)
        cr = self.conf["use_cr"]
        pruned = None
        for i, block in enumerate(self.blocks, 1):
            f = block(f, knn, smoother if cr else None, mask)
            head = self.prune_heads[str(i)] if str(i) in getattr(self, "prune_heads", {}) else None
            if head is not None and heads is not None and pruned is None:  # on every row
                heads[i] = head(f, mask)
            if head is not None and prune and i == self.conf["prune_after"] and pruned is None:
                early = heads[i] if heads is not None else head(f, mask)
                pruned = pruned_inputs(self, xs, f, mask, early)
                if pruned is not None:
                    xs, f, mask, knn, smoother, _ = pruned
        logits = self._predict(f, mask)
        if pruned is None:
            return logits
        idx, packed = pruned[-1]
        return scatter_rows(early, idx, packed, logits)

    def _embed(
        self,
        xs: Tensor,
        smoother: Smoother,
        mask: Tensor | None,
        image_feats: Tensor | None,
        geom_feats: Tensor | None,
        side: Tensor | None,
    ) -> Tensor:
        """The first ContextNorm's features :math:`(B, d, N)` of the coordinates, the LMF residual
        of their motion (Eq. 4) and the optional inputs."""
        x = xs.transpose(1, 2)
        motion = x[:, 2:] - x[:, :2]
        eta0 = torch.full((), float(self.conf["eta0"]), dtype=xs.dtype, device=xs.device)
        parts = [x, smoother(motion, eta0) - motion]
        if geom_feats is not None:
            parts.append(geom_feats.transpose(1, 2))
        if side is not None:
            parts.append(side.transpose(1, 2))
        f = self.geom_cn(self.geom_embed(torch.cat(parts, 1)), mask)
        if image_feats is not None:
            f = f + self.image_cn(self.image_embed(image_feats.transpose(1, 2)), mask)
        return f

    def _predict(self, f: Tensor, mask: Tensor | None) -> Tensor:
        # float32 logits also under autocast (the losses and thresholds need them)
        return widen(self.predictor(torch.relu(self.predictor_bn(f, mask))).squeeze(1))

    def forward_graph(
        self,
        xs: Tensor,
        knn_idx: Tensor,
        eigvals: Tensor,
        eigvecs: Tensor,
        image_feats: Tensor | None = None,
        geom_feats: Tensor | None = None,
        side: Tensor | None = None,
    ) -> Tensor:
        """:meth:`forward`'s logits :math:`(B, N)` with the graph given (``knn_idx`` :math:`(B, N, k)`,
        the eigenpairs: :func:`lmc_kornia.model.export.graph_inputs`), as pure tensor code without
        checks, masks or data-dependent control flow, for ``torch.export``, ONNX and ``torch.compile``."""
        k_lc = min(self.conf["knn"], knn_idx.shape[-1])
        smoother = Smoother(eigvals, eigvecs)
        return self._network(xs, (knn_idx[..., :k_lc], None), smoother, None, image_feats, geom_feats, side)

    @classmethod
    def from_official_checkpoint(
        cls,
        path: str | Path | Mapping[str, Any],
        map_location: str | torch.device = "cpu",
        source: str | None = None,
        **conf: Any,
    ) -> LMCNet:
        """The authors' checkpoint (a ``model_best.pth`` path or its dict), LMCNet or LMCNet-F
        inferred from its keys, loaded strictly, in eval mode; ``**conf``: e.g. ``k_e``.

        Raises:
            ValueError: not the authors' layout, or keys that do not match (named by ``source``).
        """
        from lmc_kornia.model.official import load_official

        return load_official(cls, path, map_location, source, **conf)
