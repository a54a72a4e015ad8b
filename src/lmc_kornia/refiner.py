"""LMCRefiner: LMCNet as a drop-in after kornia's matchers (LoFTR, LocalFeatureMatcher, LightGlue).

It returns a kornia matcher's flat dict with ``inlier_logits``, ``inlier_probs`` and ``inliers``
:math:`(NC,)` added. Coordinates are normalised as the weight was trained: ``"intrinsics"``
(``K0``/``K1``, relative pose) or ``"image"`` (``hw0``/``hw1`` to ``[-1, 1]``, dynamic scenes).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from lmc_kornia.checks import check_finite_rows, check_mask, check_points
from lmc_kornia.files import atomic_path
from lmc_kornia.flat import FlatLayout, flat_matches, gather_rows, pack_rows, scatter_rows
from lmc_kornia.model import LMCNet
from lmc_kornia.model.export import export_inputs_of
from lmc_kornia.model.normalization import NORMALIZATIONS, normalize_pixels
from lmc_kornia.model.side import (
    PREFILTERED_LOGIT,
    SIDE_CHANNELS,
    inlier_probabilities,
    pair_thresholds,
    prefilter_mask,
    resolve_prefilter,
    side_tensor,
)
from lmc_kornia.model.turns import search_turns, shared_eigenpairs
from lmc_kornia.model.weights import (
    FORMAT_VERSION,
    check_checkpoint,
    known_weights,
    load_checkpoint_file,
    resolve_weight,
)

#: the inference backends of :meth:`LMCRefiner.set_backend`
BACKENDS = ("torch", "onnxruntime")


class LMCRefiner(nn.Module):
    """Scores kornia matches with LMCNet.

    Args:
        pretrained: None (random weights), a known name (:func:`known_weights`) or a path to a
            checkpoint in our format or the authors'.
        threshold: on ``sigmoid(logit)``, for every pair; None: the checkpoint's validation-tuned
            ones (``threshold``, else 0.95, and ``threshold_ratio_tested``: ``model.side.pair_thresholds``).
        normalization: ``"intrinsics"`` or ``"image"``; a loaded checkpoint's own value wins.
        backend: ``"torch"`` or ``"onnxruntime"`` (:meth:`set_backend`).
        prefilter: ``"auto"`` (``"mutual"`` for weights reading the mutual flag), ``"none"`` or
            ``"mutual"``: only mutual matches are scored, the rest get logit -10.
        turn_search: score image 1 turned back by 0/90/180/270° and keep the most confident
            turn per pair (photos whose EXIF orientation was not applied;
            :mod:`lmc_kornia.model.turns`): the network runs on four copies of each pair.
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
        backend: str = "torch",
        prefilter: str = "auto",
        turn_search: bool = False,
        **model_conf: Any,
    ) -> None:
        super().__init__()
        self.backend, self._onnx = "torch", None
        if normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
        if threshold is not None and not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"threshold is on sigmoid(logit) and must be in [0, 1], got {threshold}")
        self.threshold, self.threshold_ratio_tested = 0.95 if threshold is None else float(threshold), None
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
            if threshold is None:
                self.threshold, self.threshold_ratio_tested = other.threshold, other.threshold_ratio_tested
        self.eval()
        self.set_backend(backend)
        self.prefilter = resolve_prefilter(prefilter, self.net.conf["side_info"])
        self.turn_search = bool(turn_search)

    def set_backend(self, backend: str, cache_dir: str | os.PathLike | None = None) -> LMCRefiner:
        """Run inference eagerly (``"torch"``) or in onnxruntime; returns ``self``.

        ``"onnxruntime"`` exports the network once per weight (cached in ``cache_dir``) and runs
        eval-mode, no-gradient float32 CPU calls there (logits within ~1e-4 of eager ones).

        Raises:
            ValueError: an unknown backend, or ``"onnxruntime"`` for a ``spectral="solve"`` model.
            ImportError: ``"onnxruntime"`` without the ``export`` extra installed.
        """
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "onnxruntime":
            from lmc_kornia.model.onnx_backend import OnnxNetwork

            self._onnx = OnnxNetwork(self.net, cache_dir)
        else:
            self._onnx = None
        self.backend = backend
        return self

    def set_pruning(self, after: int | None = None, threshold: float | None = None) -> LMCRefiner:
        """Adaptive width (weights trained with ``model.prune_heads``): drop the matches
        whose head after block ``after`` (0: off) gives a probability below ``threshold``, and run
        the later blocks on the rest (:meth:`LMCNet.set_pruning`); None keeps a setting. Returns ``self``."""
        self.net.set_pruning(after, threshold)
        return self

    # ------------------------------------------------------------------ weights
    @classmethod
    def from_pretrained(
        cls,
        name_or_path: str | os.PathLike,
        map_location: str | torch.device = "cpu",
        device: str | torch.device | None = None,
        backend: str = "torch",
        prefilter: str = "auto",
        turn_search: bool = False,
    ) -> LMCRefiner:
        """Load a named weight (``pose-v3`` or ``pose_v3``), our checkpoint or the authors'; strict.

        ``device=`` moves it there after loading; ``backend=``, ``prefilter=``, ``turn_search=``:
        the constructor's.

        Raises:
            ValueError: an unknown name (listing the known ones), a file of neither format, or
                weights that do not fit the recorded architecture.
        """
        src = resolve_weight(name_or_path)
        if isinstance(src, str):
            ckpt = torch.hub.load_state_dict_from_url(src, map_location=map_location, weights_only=True)
        else:
            ckpt = load_checkpoint_file(src, map_location)
        ref = cls.from_checkpoint_dict(ckpt, source=str(src))
        ref = ref.to(device) if device is not None else ref
        ref.prefilter = resolve_prefilter(prefilter, ref.net.conf["side_info"])
        ref.turn_search = bool(turn_search)
        return ref.set_backend(backend)

    @staticmethod
    def available_weights() -> list[str]:
        """The names :meth:`from_pretrained` loads offline (the shipped weights)."""
        return known_weights()

    @classmethod
    def from_checkpoint_dict(cls, ckpt: Mapping[str, Any], source: str = "<dict>") -> LMCRefiner:
        """Build from an in-memory checkpoint of our format or the authors'."""
        check_checkpoint(ckpt, source)
        if "network_state_dict" in ckpt:
            ref = cls.__new__(cls)
            nn.Module.__init__(ref)
            ref.net = LMCNet.from_official_checkpoint(ckpt, source=source)
            ref.threshold, ref.threshold_ratio_tested, ref.normalization = 0.95, None, "intrinsics"
            ref.backend, ref._onnx, ref.prefilter, ref.turn_search = "torch", None, "none", False
            ref.meta = {"source": source, "format": "official"}
            return ref.eval()
        cfg = ckpt["config"]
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
        ref.meta, ref.threshold_ratio_tested = dict(ckpt.get("meta", {})), cfg.get("threshold_ratio_tested")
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
                **({"threshold_ratio_tested": t} if (t := self.threshold_ratio_tested) is not None else {}),
            },
            "state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
            "meta": {"lmc_kornia": __version__, **self.meta, **(meta or {})},
        }

    def save_pretrained(self, path: str | os.PathLike, meta: Mapping[str, Any] | None = None) -> Path:
        """Write :meth:`checkpoint_dict` to ``path`` atomically (``weights_only=True`` loads it)."""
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
        n0, n1, _ = normalize_pixels(kpts0, kpts1, K0, K1, hw0, hw1, self.normalization, warn=True)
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
        return_turns: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Inlier logits of padded batches of matches.

        Args:
            kpts0, kpts1: :math:`(B, N, 2)` pixel coordinates ``(x, y)``.
            mask: :math:`(B, N)` bool real rows.
            K0, K1: :math:`(B, 3, 3)` (or (3, 3)) intrinsics, or hw0, hw1: ``(H, W)`` or :math:`(B, 2)`.
            image_feats, geom_feats: LMCNet-F inputs :math:`(B, N, 134)`, :math:`(B, N, 2)`.
            ratio, mutual, match_scores: side information :math:`(B, N)` for weights trained
                with it (``net.conf["side_info"]``): Lowe's ``d1/d2``, the mutual flag, or a
                learned matcher's confidence in [0, 1]; coordinates-only weights ignore them.
            return_turns: also return ``turn1`` :math:`(B,)`, the turn of image 1 in degrees that
                ``turn_search`` found (:func:`~lmc_kornia.model.turns.search_turns`; 0 without it).

        Returns:
            :math:`(B, N)` logits (0 on padding, -10 where the pre-filter dropped a row); any
            N >= 1 works (fewer than ``knn + 1`` or ``k_e`` matches too), N = 0 gives :math:`(B, 0)`.
        """
        check_points(kpts0, "kpts0 (pixels)", dim=2)
        check_points(kpts1, "kpts1 (pixels)", dim=2)
        if kpts0.shape != kpts1.shape:
            raise ValueError(
                f"kpts0 and kpts1 must have the same shape, got {tuple(kpts0.shape)} and {tuple(kpts1.shape)}"
            )
        m = check_mask(mask, kpts0)
        check_finite_rows(kpts0, m, "kpts0")
        check_finite_rows(kpts1, m, "kpts1")
        if kpts0.shape[1] == 0:
            empty = kpts0.new_zeros(kpts0.shape[:2])
            return (empty, empty.new_zeros(empty.shape[0], dtype=torch.long)) if return_turns else empty
        k0 = torch.where(m[..., None], kpts0, torch.zeros_like(kpts0))
        k1 = torch.where(m[..., None], kpts1, torch.zeros_like(kpts1))
        xs = self.normalize(k0, k1, K0, K1, hw0, hw1)
        cues = {"ratio": ratio, "mutual": mutual, "match_scores": match_scores}
        return self.score_normalized(xs, mask, image_feats, geom_feats, **cues, return_turns=return_turns)

    def score_normalized(
        self,
        xs: Tensor,
        mask: Tensor | None = None,
        image_feats: Tensor | None = None,
        geom_feats: Tensor | None = None,
        *,
        ratio: Tensor | None = None,
        mutual: Tensor | None = None,
        match_scores: Tensor | None = None,
        return_turns: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """:meth:`score` of :math:`(B, N, 4)` correspondences already in the weight's coordinates
        (``normalization``), with no pixel checks: :math:`(B, N)` logits (and ``turn1``)."""
        check_mask(mask, xs)
        given = {"ratio": ratio, "mutual": mutual, "match_scores": match_scores}
        if self.turn_search:
            logits, turns = search_turns(self._score_upright, xs, mask, image_feats, geom_feats, **given)
        else:
            logits = self._score_upright(xs, mask, image_feats, geom_feats, **given)
            turns = torch.zeros(xs.shape[0], dtype=torch.long, device=xs.device)
        return (logits, turns) if return_turns else logits

    def _score_upright(
        self,
        xs: Tensor,
        mask: Tensor | None,
        image_feats: Tensor | None,
        geom_feats: Tensor | None,
        shared: int = 1,
        **given: Tensor | None,
    ) -> Tensor:
        """:meth:`score_normalized` with image 1 as given: the pre-filter, then the network.
        ``shared``: the batch is that many copies of its first ``B / shared`` items turned
        (:func:`~lmc_kornia.model.turns.search_turns`), which share one graph."""
        m = check_mask(mask, xs)
        if self.net.conf["image_feats_dim"] and image_feats is None:
            raise ValueError(
                "this is an LMCNet-F weight: it needs the descriptor features image_feats/geom_feats; "
                "use LMCMatcher (it builds them from descriptors and LAFs), or build them with "
                "lmc_kornia.model.features.features_for_matches"
            )
        side = side_tensor(self.net.conf["side_info"], given, xs, m)
        keep = prefilter_mask(self.prefilter, given, m)
        grad = any(t.requires_grad for t in (xs, image_feats, geom_feats) if isinstance(t, Tensor))
        inputs = {"image_feats": image_feats, "geom_feats": geom_feats, "side": side}
        if keep is m:
            return self._logits(xs, mask, grad, shared, **inputs)
        idx, packed = pack_rows(keep)
        out = torch.where(m, PREFILTERED_LOGIT, 0.0).to(xs.dtype)
        if idx.shape[1] == 0:
            return out
        packed_inputs = {k: gather_rows(t, idx, packed) for k, t in inputs.items()}
        logits = self._logits(gather_rows(xs, idx, packed), packed, grad, shared, **packed_inputs)
        return scatter_rows(out, idx, packed, logits)

    def _logits(self, xs: Tensor, mask: Tensor | None, grad: bool, shared: int = 1, **inputs: Any) -> Tensor:
        """The network's logits :math:`(B, N)`, in onnxruntime where the backend and inputs allow;
        the graph of ``shared`` copies (:meth:`_score_upright`) is solved once."""
        if self.training or grad:
            return self.net(xs, mask=mask, **inputs)
        # no autograd graph at inference (at N = 20000: 0.4 instead of 2.7 GB peak)
        with torch.no_grad():
            if self._onnx is not None and self._onnx.supports(xs):
                return self._onnx(xs, mask, **inputs, shared=shared)
            return self.net(xs, mask=mask, **inputs, **shared_eigenpairs(self.net, xs, mask, shared))

    def export_inputs(self, data: dict[str, Any]) -> tuple[Tensor, ...]:
        """The exported network's inputs for one pair of :meth:`forward`'s dict."""
        return export_inputs_of(self, data)

    def probabilities(self, logits: Tensor) -> Tensor:
        """:func:`~lmc_kornia.model.side.inlier_probabilities` of the logits (clipped at ±10)."""
        return inlier_probabilities(logits)

    def forward(self, data: dict[str, Any]) -> dict[str, Any]:
        """Score a kornia matcher's flat output.

        Args:
            data: ``keypoints0``, ``keypoints1`` :math:`(NC, 2)` pixels; optional ``batch_indexes``
                :math:`(NC,)`, ``K0``/``K1`` or ``hw0``/``hw1``, and :math:`(NC, ...)` rows of
                :meth:`score`'s ``image_feats``, ``geom_feats``, ``ratio``, ``mutual``,
                ``match_scores``. Other keys are passed through.

        Returns:
            a new dict: every input key plus ``inlier_logits``, ``inlier_probs``, ``inliers`` (bool:
            above its pair's threshold), all :math:`(NC,)`; with ``turn_search``, ``turn1`` :math:`(B,)`.
        """
        k0, k1, bidx = flat_matches(data)
        nc = k0.shape[0]
        out = dict(data)
        if nc == 0:
            out.update(inlier_logits=k0.new_zeros(0), inlier_probs=k0.new_zeros(0))
            out["inliers"] = torch.zeros(0, dtype=torch.bool, device=k0.device)
            if self.turn_search:
                out["turn1"] = torch.zeros(0, dtype=torch.long, device=k0.device)
            return out
        if bool((bidx < 0).any()):
            raise ValueError("batch_indexes must be >= 0")
        layout = FlatLayout.of(bidx)
        per_item = layout.per_item(data, ("K0", "K1", "hw0", "hw1"))
        feats = layout.pad_rows(data, ("image_feats", "geom_feats", *SIDE_CHANNELS))
        pad0, pad1 = layout.pad(k0), layout.pad(k1)
        logits, turns = self.score(pad0, pad1, layout.mask, **per_item, **feats, return_turns=True)
        flat = layout.unpad(logits).to(k0.dtype)  # the input's floating dtype, as kornia's modules
        probs = self.probabilities(flat)
        out["inlier_logits"] = flat
        out["inlier_probs"] = probs
        thr = pair_thresholds(self.threshold, self.threshold_ratio_tested, layout.mask, feats, probs.dtype)
        out["inliers"] = probs > thr[layout.item]  # each row at its pair's threshold
        if self.turn_search:
            out["turn1"] = layout.per_id(turns)
        return out
