"""LMCRefiner: LMCNet as a drop-in after kornia's matchers (LoFTR, LocalFeatureMatcher, LightGlue).

It takes the flat dict a kornia matcher returns (``keypoints0``/``keypoints1`` :math:`(NC, 2)`
in pixels, ``batch_indexes`` :math:`(NC,)`, ...) and returns the same dict, every input key
unchanged, plus ``inlier_logits``, ``inlier_probs`` and ``inliers`` :math:`(NC,)`.

Coordinates are normalised before the network, the way the checkpoint was trained
(``normalization`` in its config):

- ``"intrinsics"``: ``K^{-1}`` with ``K0``/``K1`` :math:`(B, 3, 3)`: the relative-pose
  setting of YFCC100M/SUN3D (LMCNet's main models);
- ``"image"``: ``hw0``/``hw1`` image sizes ``(H, W)`` to ``[-1, 1]``: the dynamic-scene
  setting (DETRAC), or any pair without intrinsics.

Giving the other kind than the checkpoint expects works but warns, since the model then
sees coordinates of another scale than it was trained on.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from lmc_kornia.checks import check_finite_rows, check_mask
from lmc_kornia.files import atomic_path
from lmc_kornia.model import LMCNet
from lmc_kornia.model.normalization import (
    NORMALIZATIONS,
    normalize_with_image_size,
    normalize_with_intrinsics,
)
from lmc_kornia.model.side import SIDE_CHANNELS, side_tensor
from lmc_kornia.model.weights import FORMAT_VERSION, known_weights, load_checkpoint_file, resolve_weight


def _as_hw(hw: Any, b: int, name: str, device: torch.device) -> Tensor:
    t = torch.as_tensor(hw, dtype=torch.float64, device=device)
    if t.shape in ((2,), (1, 2)):
        t = t.expand(b, 2)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} has NaN or Inf image sizes: {t.tolist()}")
    if t.shape != (b, 2):
        raise ValueError(f"{name} must be (H, W) or (B, 2) image sizes as (H, W), got shape {tuple(t.shape)}")
    return t


class LMCRefiner(nn.Module):
    """Scores kornia matches with LMCNet.

    Args:
        pretrained: None (random weights), a known name (:func:`known_weights`) or a path to a
            checkpoint in our format or the authors'.
        threshold: inlier threshold on ``sigmoid(logit)``; None (the default): the checkpoint's
            (its validation-tuned value), or 0.95 (the reference's) without one.
        normalization: ``"intrinsics"`` or ``"image"`` (see the module docstring); a loaded
            checkpoint's own value wins.
        **model_conf: :class:`~lmc_kornia.model.LMCNet` options (ignored with ``pretrained``).

    Example:
        >>> refiner = LMCRefiner(threshold=0.9, normalization="image").eval()
        >>> out = refiner({"keypoints0": torch.rand(100, 2) * 400, "keypoints1": torch.rand(100, 2) * 400,
        ...                "hw0": (480, 640), "hw1": (480, 640)})
        >>> out["inlier_probs"].shape
        torch.Size([100])
    """

    def __init__(
        self,
        pretrained: str | os.PathLike | None = None,
        threshold: float | None = None,
        normalization: str = "intrinsics",
        **model_conf: Any,
    ) -> None:
        super().__init__()
        if normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
        if threshold is not None and not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"threshold is on sigmoid(logit) and must be in [0, 1], got {threshold}")
        self.threshold = 0.95 if threshold is None else float(threshold)
        self.normalization = normalization
        self.meta: dict[str, Any] = {}
        if pretrained is None:
            self.net = LMCNet(**model_conf)
        elif model_conf:
            raise ValueError(
                f"LMCRefiner({pretrained!r}, ...): a pretrained weight fixes the architecture; "
                f"options {sorted(model_conf)} cannot be applied to it"
            )
        else:
            other = type(self).from_pretrained(pretrained)
            self.net, self.normalization, self.meta = other.net, other.normalization, other.meta
            self.threshold = other.threshold if threshold is None else float(threshold)
        self.eval()

    # ------------------------------------------------------------------ weights
    @classmethod
    def from_pretrained(
        cls,
        name_or_path: str | os.PathLike,
        map_location: str | torch.device = "cpu",
        device: str | torch.device | None = None,
    ) -> LMCRefiner:
        """Load a named weight, our plain checkpoint or the authors' checkpoint; strict.

        ``device=`` (kornia's spelling) moves the refiner there after loading. Names also take
        the ``torch.hub`` spelling (``pose_v2`` for ``pose-v2``).

        Raises:
            ValueError: unknown name (the message lists the known ones), a file of neither
                format, or weights that do not fit the recorded architecture.
        """
        src = resolve_weight(name_or_path)
        if isinstance(src, str):
            ckpt = torch.hub.load_state_dict_from_url(src, map_location=map_location, weights_only=True)
        else:
            ckpt = load_checkpoint_file(src, map_location)
        ref = cls.from_checkpoint_dict(ckpt, source=str(src))
        return ref.to(device) if device is not None else ref

    @staticmethod
    def available_weights() -> list[str]:
        """The names :meth:`from_pretrained` loads offline (the shipped weights)."""
        return known_weights()

    @classmethod
    def from_checkpoint_dict(cls, ckpt: Mapping[str, Any], source: str = "<dict>") -> LMCRefiner:
        """Build from an in-memory checkpoint of our format or the authors'."""
        if not isinstance(ckpt, Mapping):
            raise ValueError(f"{source}: a checkpoint must be a dict, got {type(ckpt).__name__}")
        if "pytorch-lightning_version" in ckpt:
            raise ValueError(
                f"{source}: a Lightning training checkpoint (to resume training with ckpt_path=), not "
                "a refiner weight: load the run's lmc_refiner.pt, written beside its checkpoints/ "
                "folder with the tuned threshold"
            )
        if "network_state_dict" in ckpt:
            ref = cls.__new__(cls)
            nn.Module.__init__(ref)
            ref.net = LMCNet.from_official_checkpoint(ckpt, source=source)
            ref.threshold, ref.normalization = 0.95, "intrinsics"
            ref.meta = {"source": source, "format": "official"}
            return ref.eval()
        if not {"config", "state_dict"} <= set(ckpt):
            raise ValueError(f"{source}: not an lmc_kornia checkpoint (needs 'config' and 'state_dict' keys)")
        cfg = ckpt["config"]
        if not isinstance(cfg, Mapping) or not isinstance(cfg.get("model", {}), Mapping):
            raise ValueError(f"{source}: the checkpoint's 'config' must be a dict with a 'model' dict")
        bad = [
            k for k, v in ckpt["state_dict"].items() if v.is_floating_point() and not bool(v.isfinite().all())
        ]
        if bad:
            raise ValueError(
                f"{source}: {len(bad)} weight tensor(s) hold NaN or Inf values (e.g. {bad[0]}): a "
                "diverged or corrupt training run; use another checkpoint"
            )
        if int(cfg.get("format_version", FORMAT_VERSION)) > FORMAT_VERSION:
            raise ValueError(
                f"{source}: checkpoint format {cfg['format_version']} is newer than {FORMAT_VERSION}"
            )
        ref = cls(
            threshold=cfg.get("threshold", 0.95),
            normalization=cfg.get("normalization", "intrinsics"),
            **cfg.get("model", {}),
        )
        try:
            ref.net.load_state_dict(ckpt["state_dict"], strict=True)
        except RuntimeError as err:
            raise ValueError(
                f"{source}: weights do not fit the recorded architecture {cfg.get('model')}: {err}"
            ) from err
        ref.meta = dict(ckpt.get("meta", {}))
        return ref.eval()

    def checkpoint_dict(self, meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Our plain checkpoint: ``{"config", "state_dict", "meta"}`` with no pickled objects."""
        from lmc_kornia._version import __version__

        return {
            "config": {
                "format_version": FORMAT_VERSION,
                "model": dict(self.net.conf),
                "threshold": self.threshold,
                "normalization": self.normalization,
            },
            "state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
            "meta": {"lmc_kornia": __version__, **self.meta, **(meta or {})},
        }

    def save_pretrained(self, path: str | os.PathLike, meta: Mapping[str, Any] | None = None) -> Path:
        """Write :meth:`checkpoint_dict` to ``path`` (loadable with ``weights_only=True``),
        atomically: a kill or a full disk during the write leaves a previous file intact."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            torch.save(self.checkpoint_dict(meta), tmp)
        return path

    # ------------------------------------------------------------------ scoring
    def normalize(
        self,
        kpts0: Tensor,
        kpts1: Tensor,
        K0: Tensor | None = None,
        K1: Tensor | None = None,
        hw0: Any = None,
        hw1: Any = None,
    ) -> Tensor:
        """Pixels :math:`(B, N, 2)` x2 → network input :math:`(B, N, 4)` (see module docstring)."""
        b = kpts0.shape[0]
        if (K0 is None) != (K1 is None):
            raise ValueError("give both K0 and K1 or neither")
        if K0 is not None and K1 is not None:
            kind = "intrinsics"
            K0 = torch.as_tensor(K0, dtype=torch.float64, device=kpts0.device)
            K1 = torch.as_tensor(K1, dtype=torch.float64, device=kpts0.device)
            K0 = K0.expand(b, 3, 3) if K0.shape in ((3, 3), (1, 3, 3)) else K0
            K1 = K1.expand(b, 3, 3) if K1.shape in ((3, 3), (1, 3, 3)) else K1
            n0 = normalize_with_intrinsics(kpts0.double(), K0, "K0")
            n1 = normalize_with_intrinsics(kpts1.double(), K1, "K1")
        elif hw0 is not None and hw1 is not None:
            kind = "image"
            n0 = normalize_with_image_size(kpts0.double(), _as_hw(hw0, b, "hw0", kpts0.device))
            n1 = normalize_with_image_size(kpts1.double(), _as_hw(hw1, b, "hw1", kpts0.device))
        else:
            raise ValueError(
                "LMCRefiner needs intrinsics K0/K1 (B, 3, 3) or image sizes hw0/hw1 as (H, W) "
                f"to normalise pixel coordinates; this model expects {self.normalization!r}"
            )
        if kind != self.normalization:
            warnings.warn(
                f"this LMCRefiner was trained with {self.normalization!r} normalisation but got "
                f"{'K0/K1' if kind == 'intrinsics' else 'hw0/hw1'} ({kind!r}); results may be poor",
                stacklevel=3,
            )
        return torch.cat([n0, n1], -1).to(kpts0.dtype)

    def score(
        self,
        kpts0: Tensor,
        kpts1: Tensor,
        mask: Tensor | None = None,
        K0: Tensor | None = None,
        K1: Tensor | None = None,
        hw0: Any = None,
        hw1: Any = None,
        image_feats: Tensor | None = None,
        geom_feats: Tensor | None = None,
        *,
        ratio: Tensor | None = None,
        mutual: Tensor | None = None,
        match_scores: Tensor | None = None,
    ) -> Tensor:
        """Inlier logits of padded batches of matches.

        Args:
            kpts0, kpts1: :math:`(B, N, 2)` pixel coordinates ``(x, y)``.
            mask: :math:`(B, N)` bool real rows.
            K0, K1: :math:`(B, 3, 3)` (or (3, 3)) intrinsics, or hw0, hw1: ``(H, W)`` or :math:`(B, 2)`.
            image_feats, geom_feats: LMCNet-F inputs :math:`(B, N, 134)`, :math:`(B, N, 2)`.
            ratio, mutual, match_scores: side information :math:`(B, N)` for weights trained
                with it (``refiner.net.conf["side_info"]``; :mod:`lmc_kornia.model.side`):
                Lowe's ``d1/d2`` and the mutual flag of descriptor matching, or a learned
                matcher's confidence in [0, 1]. Coordinates-only weights ignore them.

        Returns:
            :math:`(B, N)` logits (0 on padding). Any N >= 1 works: with fewer than
            ``knn + 1`` matches every match is a neighbour of every other, with fewer than
            ``k_e`` the graph keeps as many eigenpairs as matches; N = 0 gives :math:`(B, 0)`.
        """
        for name, k in (("kpts0", kpts0), ("kpts1", kpts1)):
            if not isinstance(k, Tensor) or k.dim() != 3 or k.shape[-1] != 2:
                shape = tuple(k.shape) if isinstance(k, Tensor) else type(k).__name__
                raise ValueError(f"{name} must have shape (B, N, 2) in pixels, got {shape}")
            if not k.is_floating_point():
                raise ValueError(f"{name} must be a floating-point tensor, got {k.dtype}")
        if kpts0.shape != kpts1.shape:
            raise ValueError(
                f"kpts0 and kpts1 must have the same shape, got {tuple(kpts0.shape)} and {tuple(kpts1.shape)}"
            )
        m = check_mask(mask, kpts0)
        check_finite_rows(kpts0, m, "kpts0")
        check_finite_rows(kpts1, m, "kpts1")
        if kpts0.shape[1] == 0:
            return kpts0.new_zeros(kpts0.shape[:2])
        k0 = torch.where(m[..., None], kpts0, torch.zeros_like(kpts0))
        k1 = torch.where(m[..., None], kpts1, torch.zeros_like(kpts1))
        xs = self.normalize(k0, k1, K0, K1, hw0, hw1)
        if self.net.conf["image_feats_dim"] and image_feats is None:
            raise ValueError(
                "this is an LMCNet-F weight: it needs the descriptor features image_feats/geom_feats; "
                "use LMCMatcher (it builds them from descriptors and LAFs), or build them with "
                "lmc_kornia.model.features.features_for_matches"
            )
        given = {"ratio": ratio, "mutual": mutual, "match_scores": match_scores}
        side = side_tensor(self.net.conf["side_info"], given, xs, m)
        inputs = [t for t in (kpts0, kpts1, image_feats, geom_feats) if isinstance(t, Tensor)]
        if self.training or any(t.requires_grad for t in inputs):
            return self.net(xs, image_feats=image_feats, geom_feats=geom_feats, mask=mask, side=side)
        # inference (eval mode, inputs without gradients): no autograd graph is kept; at
        # N = 20000 that is the difference between 0.4 and 2.7 GB of peak memory
        with torch.no_grad():
            return self.net(xs, image_feats=image_feats, geom_feats=geom_feats, mask=mask, side=side)

    def export_inputs(self, data: dict[str, Any]) -> tuple[Tensor, ...]:
        """Every input of the exported network (:mod:`lmc_kornia.model.export`) for one pair.

        Args:
            data: the dict :meth:`forward` takes, for one pair (no ``batch_indexes`` beyond 0):
                ``keypoints0/1`` :math:`(N, 2)`, ``K0/K1`` or ``hw0/hw1``, and the weight's
                LMCNet-F features and side information.

        Returns:
            ``(xs, knn_idx, eigvals, eigvecs, *extra)`` with batch 1, in the order of
            :func:`~lmc_kornia.model.export.extra_inputs`: what the exported program (ONNX,
            ``torch.export``) takes. The coordinate normalisation, the kNN query and the
            eigen-solve run here, in Python; only the network runs in the exported graph.

        Raises:
            ValueError: more than one pair, at most ``knn`` matches, or a bad input (as :meth:`forward`).
        """
        from lmc_kornia.model.export import extra_inputs, graph_inputs

        bidx = data.get("batch_indexes")
        if isinstance(bidx, Tensor) and bidx.numel() and bool((bidx != 0).any()):
            raise ValueError("export_inputs takes one pair: batch_indexes must be all 0")
        k0, k1 = data.get("keypoints0"), data.get("keypoints1")
        if not isinstance(k0, Tensor) or not isinstance(k1, Tensor) or k0.dim() != 2 or k0.shape != k1.shape:
            raise ValueError("export_inputs needs keypoints0 and keypoints1 of one shape (N, 2)")
        m = torch.ones(1, k0.shape[0], dtype=torch.bool, device=k0.device)
        xs = self.normalize(
            k0[None], k1[None], data.get("K0"), data.get("K1"), data.get("hw0"), data.get("hw1")
        )
        xs = xs.to(self.net.predictor.weight.dtype)
        given = {k: data[k][None] if isinstance(data.get(k), Tensor) else None for k in SIDE_CHANNELS}
        extra = {"side": side_tensor(self.net.conf["side_info"], given, xs, m)}
        for key in ("image_feats", "geom_feats"):
            if isinstance(data.get(key), Tensor):
                extra[key] = data[key][None].to(xs.dtype)
        missing = [k for k in extra_inputs(self.net) if extra.get(k) is None]
        if missing:
            raise ValueError(f"this weight's exported network also takes {missing}; give them in the dict")
        return (xs, *graph_inputs(self.net, xs), *(extra[k] for k in extra_inputs(self.net)))

    def probabilities(self, logits: Tensor) -> Tensor:
        """``sigmoid`` of the logits clipped at ±10 (the reference's clipping)."""
        return torch.sigmoid(logits.clamp(-10.0, 10.0))

    def forward(self, data: dict[str, Any]) -> dict[str, Any]:
        """Score a kornia matcher's flat output.

        Args:
            data: ``keypoints0``, ``keypoints1`` :math:`(NC, 2)` pixels; optional
                ``batch_indexes`` :math:`(NC,)` (default all 0), ``K0``/``K1``
                :math:`(B, 3, 3)` or ``hw0``/``hw1`` ``(H, W)`` / :math:`(B, 2)`, and for
                LMCNet-F ``image_feats`` :math:`(NC, 134)`, ``geom_feats`` :math:`(NC, 2)`, and
                side information ``ratio``, ``mutual``, ``match_scores`` :math:`(NC,)` (see
                :meth:`score`). Other keys (``confidence``, ``lafs0``, ...) are passed through untouched.

        Returns:
            a new dict: every input key, plus ``inlier_logits``, ``inlier_probs`` (float)
            and ``inliers`` (bool), all :math:`(NC,)`, on the input's device. In eval mode with
            inputs that need no gradient, no autograd graph is built.
        """
        for key in ("keypoints0", "keypoints1"):
            if key not in data:
                raise ValueError(f"LMCRefiner input needs {key!r} (NC, 2); got keys {sorted(data)}")
        slot = sorted(k for k in ("K2", "hw2", "responses2") if k in data)
        if slot:
            raise ValueError(
                f"LMCRefiner's dict names the images 0 and 1 (K0/K1, hw0/hw1, as keypoints0/1); got {slot}, "
                "the spelling of kornia's matcher slot (LMCMatcher: K1/K2, hw1/hw2, K1 the first image)"
            )
        k0, k1 = data["keypoints0"], data["keypoints1"]
        for key, k in (("keypoints0", k0), ("keypoints1", k1)):
            if not isinstance(k, Tensor) or k.dim() != 2 or k.shape[-1] != 2:
                shape = tuple(k.shape) if isinstance(k, Tensor) else type(k).__name__
                hint = (
                    ": batched (B, N, 2) features with matches0/matches (LightGlue, glue-factory) become "
                    "this dict with lmc_kornia.adapters.from_lightglue(feats0, feats1, matches01)"
                    if isinstance(k, Tensor) and k.dim() == 3
                    else ""
                )
                raise ValueError(f"{key} must have shape (NC, 2), got {shape}{hint}")
        if k0.shape != k1.shape:
            raise ValueError(
                f"keypoints0 and keypoints1 differ in shape: {tuple(k0.shape)} vs {tuple(k1.shape)}"
            )
        nc = k0.shape[0]
        bidx = data.get("batch_indexes")
        if bidx is not None and (
            not isinstance(bidx, Tensor) or bidx.is_floating_point() or bidx.dtype == torch.bool
        ):
            kind = bidx.dtype if isinstance(bidx, Tensor) else type(bidx).__name__
            raise ValueError(f"batch_indexes must be an integer tensor (NC,), got {kind}")
        bidx = torch.zeros(nc, dtype=torch.long, device=k0.device) if bidx is None else bidx.long()
        if bidx.shape != (nc,):
            raise ValueError(f"batch_indexes must have shape (NC,) = ({nc},), got {tuple(bidx.shape)}")
        out = dict(data)
        if nc == 0:
            out["inlier_logits"] = k0.new_zeros(0)
            out["inlier_probs"] = k0.new_zeros(0)
            out["inliers"] = torch.zeros(0, dtype=torch.bool, device=k0.device)
            return out
        if bool((bidx < 0).any()):
            raise ValueError("batch_indexes must be >= 0")
        b = int(bidx.max()) + 1
        # the items that have matches, in order: a batch of a few large ids pads only those
        ids, bidx = torch.unique(bidx, sorted=True, return_inverse=True)
        counts = torch.bincount(bidx)
        per_item: dict[str, Any] = {}
        for key in ("K0", "K1", "hw0", "hw1"):
            v = data.get(key)
            rows = v.shape[0] if isinstance(v, Tensor) and v.dim() == (3 if key[0] == "K" else 2) else None
            if rows is not None and rows not in (1, b):
                empty = sorted(set(range(b)) - set(ids.tolist()))
                gap = f" (items {empty[:10]} have no matches)" if empty else ""
                raise ValueError(
                    f"{key} has {rows} rows but batch_indexes run 0..{b - 1}{gap}: give one row per item "
                    f"(B = {b}) or a single one for all"
                )
            per_item[key] = v[ids.to(v.device)] if rows == b and rows > 1 else v
        b = len(ids)
        n = int(counts.max())
        order = torch.argsort(bidx, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        pos = torch.empty_like(bidx)
        pos[order] = torch.arange(nc, device=k0.device) - starts[bidx[order]]
        mask = torch.zeros(b, n, dtype=torch.bool, device=k0.device)
        mask[bidx, pos] = True

        def pad(x: Tensor) -> Tensor:
            p = x.new_zeros((b, n) + tuple(x.shape[1:]))
            p[bidx, pos] = x
            return p

        feats = {}
        for key in ("image_feats", "geom_feats", *SIDE_CHANNELS):
            if data.get(key) is not None:
                v = data[key]
                if not isinstance(v, Tensor) or v.shape[0] != nc:
                    shape = tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__
                    raise ValueError(f"{key} must have {nc} rows (NC), one per match, got {shape}")
                feats[key] = pad(v)
        logits = self.score(
            pad(k0),
            pad(k1),
            mask,
            K0=per_item["K0"],
            K1=per_item["K1"],
            hw0=per_item["hw0"],
            hw1=per_item["hw1"],
            **feats,
        )
        flat = logits[bidx, pos].to(k0.dtype)  # the input's floating dtype, as kornia's modules
        probs = self.probabilities(flat)
        out["inlier_logits"] = flat
        out["inlier_probs"] = probs
        out["inliers"] = probs > self.threshold
        return out
