"""LightningModule training LMCNet with the paper's losses (Section 3.5).

``loss = L_cls + λ_geom · [step >= geom_loss_start] · L_geom`` with the class-balanced BCE
and the geometric loss of :mod:`lmc_kornia.training.losses` (λ = 0.5, start at 20k steps in the
paper), plus ``λ_distill · L_distill`` against a frozen teacher weight when ``distill_from`` is
set (a smaller network learning a trained one's scores), plus ``λ_prune · mean_k L_cls(head_k)``
for the pruning heads of a network that has them (``model.prune_heads``). Validation scores precision, recall
and F1, the pose AUC of the weighted 8-point estimate (no RANSAC) and LMF as a reference line.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from typing import Any

import lightning as L
import torch
from torch import Tensor
from torchmetrics import MeanMetric

from lmc_kornia.lmf import laplacian_motion_fitting
from lmc_kornia.model import LMCNet
from lmc_kornia.model.ops import full_precision
from lmc_kornia.model.pruning import prune_cut
from lmc_kornia.model.side import batch_side, inlier_probabilities
from lmc_kornia.training.losses import balanced_bce, distillation_loss, geometric_loss
from lmc_kornia.twoview.epipolar import pose_from_weights
from lmc_kornia.twoview.metrics import PairF1, PoseAUC

log = logging.getLogger(__name__)

#: the LMCNet options that decide the kNN graph and its eigenpairs (those of data.eig)
_GRAPH_KEYS = ("knn", "sigma", "min_weight", "laplacian", "k_e")
#: thresholds on sigmoid(logit) at which validation scores every pair (the module's own is added)
THRESHOLD_GRID = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 0.98)


def step_decay(step: int, start: int, every: int, factor: float, base_lr: float, min_lr: float) -> float:
    """The reference schedule as a multiplier of ``base_lr``: ×factor every ``every`` steps from ``start``."""
    if step < start:
        return 1.0
    lr = base_lr * factor ** ((step - start) // every + 1)
    return max(lr, min_lr) / base_lr


def _fused_if_supported(factory: Any, params: list[Tensor]) -> torch.optim.Optimizer:
    """``factory(params)``, with ``fused=True`` for Adam/AdamW where torch has the fused kernel.

    Torch's default CPU Adam loops over the 310 parameter tensors of LMCNet in Python
    (docs/speed.md, "Kernels"); the fused one makes the same update up to rounding. Tried for a
    ``functools.partial`` of ``Adam``/``AdamW`` naming neither ``fused`` nor ``foreach`` (Hydra's
    ``_partial_: true``); where torch refuses, the factory as given.
    """
    func = getattr(factory, "func", None)
    keywords = getattr(factory, "keywords", {}) or {}
    if params and func in (torch.optim.Adam, torch.optim.AdamW) and not {"fused", "foreach"} & set(keywords):
        try:
            return factory(params, fused=True)
        except (RuntimeError, TypeError, ValueError) as err:
            log.debug("fused %s not available (%s): the default implementation", func.__name__, err)
    return factory(params)


def _under(name: str, prefix: str) -> bool:
    """Whether a dotted parameter or module ``name`` lies at or under ``prefix``."""
    return name == prefix or name.startswith(prefix + ".")


class LMCLightningModule(L.LightningModule):
    """Trains :class:`~lmc_kornia.model.LMCNet` on padded batches from any of our DataModules.

    Args:
        model: :class:`LMCNet` options (plain values, stored in the hyperparameters).
        threshold: inlier threshold on ``sigmoid(logit)`` (0.95, the reference's).
        normalization: ``"intrinsics"`` or ``"image"``, recorded for :class:`LMCRefiner`.
        geom_loss_weight, geom_loss_start, geom_clamp: the geometric loss.
        optimizer: a partial optimizer (``params -> Optimizer``, e.g. Hydra's ``_partial_: true``
            ``torch.optim.Adam``); None: Adam at ``lr``.
        lr, decay_start, decay_every, decay_factor, min_lr: the base learning rate and the
            reference's step schedule (×factor every ``decay_every`` steps from ``decay_start``).
        lmf: options of the LMF reference line (``k_e``, ``eta``, ``threshold``), or None.
        distill_from: a teacher weight (name or path) whose logits the student learns too, or None;
            it must read the same side information. distill_weight: its loss's weight.
        prune_loss_weight: the weight of the pruning heads' balanced BCE (networks with
            ``prune_heads``).
        trainable: train only the parameters whose names start with one of these prefixes (e.g.
            ``["prune_heads"]``: heads on a trained network); the other layers are frozen and
            kept in eval mode (their batch-norm statistics stay). None: everything trains.
    """

    def __init__(
        self,
        model: dict[str, Any] | None = None,
        threshold: float = 0.95,
        normalization: str = "intrinsics",
        geom_loss_weight: float = 0.5,
        geom_loss_start: int = 20_000,
        geom_clamp: float = 0.1,
        lr: float = 1e-3,
        decay_start: int = 200_000,
        decay_every: int = 20_000,
        decay_factor: float = 0.5,
        min_lr: float = 1e-5,
        lmf: dict[str, Any] | None = None,
        optimizer: Any = None,
        distill_from: str | None = None,
        distill_weight: float = 1.0,
        prune_loss_weight: float = 1.0,
        trainable: list[str] | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer"])
        self.optimizer_factory = optimizer
        self.net = LMCNet(**(model or {}))
        self.threshold = threshold
        grid = sorted({*THRESHOLD_GRID, float(threshold)})
        self.threshold_index = grid.index(float(threshold))
        # one metric object per stage (keys "train_", ...: a ModuleDict key may not be "train")
        self.pair_f1: Any = torch.nn.ModuleDict({f"{s}_": PairF1(grid) for s in ("train", "val", "test")})
        self.lmf_f1: Any = torch.nn.ModuleDict({f"{s}_": PairF1([0.5]) for s in ("val", "test")})
        self.pose: Any = torch.nn.ModuleDict({f"{s}_": PoseAUC() for s in ("val", "test")})
        self.lmf_pose: Any = torch.nn.ModuleDict({f"{s}_": PoseAUC() for s in ("val", "test")})
        self.lmf_conf = dict(lmf) if lmf else None
        self._lmf_cache: dict[tuple, Tensor] = {}
        # the teacher is not a submodule: neither trained, nor in the checkpoints, nor moved by
        # Lightning (it follows the batch's device in _teacher_logits)
        self._teacher: list[LMCNet] = [] if not distill_from else [self._load_teacher(distill_from)]
        self.trainable = list(trainable) if trainable is not None else None
        if self.trainable is not None:
            names = [k for k, _ in self.net.named_parameters()]
            for prefix in self.trainable:
                if not any(_under(k, prefix) for k in names):
                    raise ValueError(
                        f"trainable prefix {prefix!r} names no parameter of the model; its top-level "
                        f"layers: {sorted({k.split('.')[0] for k in names})}"
                    )
            for k, p in self.net.named_parameters():
                p.requires_grad_(any(_under(k, prefix) for prefix in self.trainable))
            self.train()  # the frozen layers to eval mode (Lightning trains a module as it finds it)
        heads = [str(k) for k in self.net.conf["prune_heads"]]
        # the fraction of real rows each head keeps at prune_threshold, and of the inliers
        self.prune_kept: Any = torch.nn.ModuleDict({h: MeanMetric() for h in heads})
        self.prune_recall: Any = torch.nn.ModuleDict({h: MeanMetric() for h in heads})

    def train(self, mode: bool = True) -> LMCLightningModule:
        """As ``nn.Module.train``, with frozen layers (``trainable``) kept in eval mode."""
        super().train(mode)
        if mode and self.trainable is not None:
            for name, mod in self.net.named_modules():
                inside = any(_under(name, p) for p in self.trainable)
                above = any(_under(p, name) for p in self.trainable) if name else True
                if not inside and not above:
                    mod.eval()
        return self

    def on_fit_start(self) -> None:
        self.train(self.training)  # frozen layers in eval mode, whatever was done to the module

    def _load_teacher(self, source: str) -> LMCNet:
        from lmc_kornia.refiner import LMCRefiner

        teacher = LMCRefiner.from_pretrained(source).net.eval().requires_grad_(False)
        if list(teacher.conf["side_info"]) != list(self.net.conf["side_info"]):
            raise ValueError(
                f"distill_from={source} reads side information {teacher.conf['side_info']}, the model "
                f"{self.net.conf['side_info']}: distil from a weight with the same model.side_info"
            )
        return teacher

    def _teacher_logits(self, batch: dict[str, Tensor]) -> Tensor:
        teacher = self._teacher[0].to(batch["xs"].device)
        # the batch's eigenpairs are the student's graph's: the teacher reuses them only on the same graph
        same_eig = all(teacher.conf[k] == self.net.conf[k] for k in _GRAPH_KEYS)
        with torch.no_grad(), full_precision(batch["xs"].device):
            return teacher(
                batch["xs"],
                image_feats=batch.get("image_feats") if teacher.conf["image_feats_dim"] else None,
                geom_feats=batch.get("geom_feats") if teacher.conf["geom_feats_dim"] else None,
                eigvals=batch.get("eigvals") if same_eig else None,
                eigvecs=batch.get("eigvecs") if same_eig else None,
                mask=batch["mask"],
                side=batch_side(teacher.conf["side_info"], batch),
            )

    @property
    def _hp(self) -> Any:
        return self.hparams

    def forward(self, batch: dict[str, Tensor], return_heads: bool = False) -> Any:
        return self.net(
            batch["xs"],
            image_feats=batch.get("image_feats"),
            geom_feats=batch.get("geom_feats"),
            eigvals=batch.get("eigvals"),
            eigvecs=batch.get("eigvecs"),
            mask=batch["mask"],
            side=batch_side(self.net.conf["side_info"], batch),
            return_heads=return_heads,
        )

    def model_step(self, batch: dict[str, Tensor], stage: str) -> Tensor:
        device = batch["xs"].device
        # validation and test score what inference computes (pruning included): full precision,
        # whatever the trainer's precision (bf16-mixed autocasts every step); training autocasts
        heads: dict[int, Tensor] = {}
        with full_precision(device) if stage != "train" else contextlib.nullcontext():
            if self.net.conf["prune_heads"]:
                logits, heads = self(batch, return_heads=True)
            else:
                logits = self(batch)
        with full_precision(device):  # the losses in float32 (the 8-point solve needs it)
            return self._losses(batch, logits, stage, heads)

    def _losses(
        self, batch: dict[str, Tensor], logits: Tensor, stage: str, heads: dict[int, Tensor] | None = None
    ) -> Tensor:
        mask, labels = batch["mask"], batch["labels"]
        loss_cls = balanced_bce(logits, labels, mask)
        loss = loss_cls
        bs = int(mask.shape[0])
        if heads:
            loss_prune = torch.stack([balanced_bce(h, labels, mask) for h in heads.values()]).mean()
            loss = loss + self._hp.prune_loss_weight * loss_prune
            self.log(f"{stage}/loss_prune", loss_prune, batch_size=bs, sync_dist=stage != "train")
            if stage != "train":
                self._prune_stats(heads, labels, mask)
        has_pose = batch["has_pose"]
        use_geom = (
            self._hp.geom_loss_weight > 0
            and "virtual" in batch
            and bool(has_pose.any())
            and (stage != "train" or self.global_step >= self._hp.geom_loss_start)
        )
        loss_geom = torch.zeros((), device=logits.device)
        if use_geom:
            sel = has_pose
            loss_geom = geometric_loss(
                logits[sel], batch["xs"][sel], batch["virtual"][sel], self._hp.geom_clamp, mask[sel]
            )
            if stage == "train":
                loss = loss + self._hp.geom_loss_weight * loss_geom
        if self._teacher and stage == "train":
            loss_distill = distillation_loss(logits, self._teacher_logits(batch), mask)
            loss = loss + self._hp.distill_weight * loss_distill
            self.log(f"{stage}/loss_distill", loss_distill, batch_size=bs)
        self.log(f"{stage}/loss", loss, batch_size=bs, prog_bar=stage == "train", sync_dist=stage != "train")
        self.log(f"{stage}/loss_cls", loss_cls, batch_size=bs, sync_dist=stage != "train")
        self.log(f"{stage}/loss_geom", loss_geom, batch_size=bs, sync_dist=stage != "train")
        probs = inlier_probabilities(logits.detach())
        self.pair_f1[stage + "_"].update(probs, labels, mask)
        if stage != "train":
            self._eval_extras(batch, logits.detach(), stage)
        return loss

    def _prune_stats(self, heads: dict[int, Tensor], labels: Tensor, mask: Tensor) -> None:
        """Per pair: the share of real rows each head keeps at ``prune_threshold``, and of inliers."""
        thr = prune_cut(self.net.conf["prune_threshold"])
        real, inl = mask.float(), (mask & (labels > 0)).float()
        for k, h in heads.items():
            kept = (h.detach() >= thr).float()
            has = inl.sum(1) > 0
            self.prune_kept[str(k)].update((kept * real).sum(1) / real.sum(1).clamp(min=1))
            if bool(has.any()):
                self.prune_recall[str(k)].update(((kept * inl).sum(1) / inl.sum(1).clamp(min=1))[has])

    def _eval_extras(self, batch: dict[str, Tensor], logits: Tensor, stage: str) -> None:
        mask = batch["mask"]
        has_pose = batch["has_pose"]
        if bool(has_pose.any()):
            sel = has_pose
            r, t, ok = pose_from_weights(batch["xs"][sel], torch.relu(torch.tanh(logits[sel])), mask[sel])
            self.pose[stage + "_"].update(r, t, batch["R"][sel], batch["t"][sel], ok)
        if self.lmf_conf is not None:
            inl = self._lmf_inliers(batch["xs"], mask)
            self.lmf_f1[stage + "_"].update(inl.float(), batch["labels"], mask)
            if bool(has_pose.any()):
                sel = has_pose
                r, t, ok = pose_from_weights(batch["xs"][sel], inl[sel].to(batch["xs"].dtype), mask[sel])
                self.lmf_pose[stage + "_"].update(r, t, batch["R"][sel], batch["t"][sel], ok)

    def _lmf_inliers(self, xs: Tensor, mask: Tensor) -> Tensor:
        """LMF inliers :math:`(B, N)`, cached by content: the validation pairs repeat every epoch."""
        key = (tuple(xs.shape), float(xs.double().sum()), float((xs.double() ** 2).sum()), int(mask.sum()))
        if key not in self._lmf_cache:
            self._lmf_cache[key] = laplacian_motion_fitting(xs, mask=mask, **(self.lmf_conf or {}))["inliers"]
        return self._lmf_cache[key].to(xs.device)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor | None:
        if not bool((batch["mask"] & (batch["labels"] != 0)).any()):
            # nothing to learn from (every pair empty or unlabelled): no step, rather than a
            # loss without a graph; the step counter does not move
            return None
        loss = self.model_step(batch, "train")
        if self.global_step % 50 == 0:
            for name, value in self.net.etas.items():
                self.log(f"eta/{name.removesuffix('.eta')}", value, batch_size=1)
        return loss

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        if (batch_idx + 1) % 50 == 0:
            self._log_metrics("train")

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self.model_step(batch, "val")

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self.model_step(batch, "test")

    def _log_metrics(self, stage: str) -> None:
        """Log the stage's epoch metrics (Lightning returns them from ``trainer.validate``/``test``).

        ``{stage}/f1``, ``precision``, ``recall``: mean per-pair values at the model's threshold;
        ``{stage}/f1_best`` and ``threshold_best``: at the grid threshold with the best mean F1
        (what :func:`lmc_kornia.training.thresholds.tune_threshold` picks); pose AUC/mAP of the weighted
        8-point estimate; the same with an ``lmf_`` prefix for Laplacian Motion Fitting.
        """
        out: dict[str, float] = {}
        pf = self.pair_f1[stage + "_"]
        if int(pf.pairs):
            res = {k: v.reshape(-1) for k, v in pf.compute().items()}  # torchmetrics squeezes size-1 results
            for key in ("precision", "recall", "f1"):
                out[f"{stage}/{key}"] = float(res[key][self.threshold_index])
            best = int(res["f1"].argmax())
            out[f"{stage}/f1_best"] = float(res["f1"][best])
            out[f"{stage}/threshold_best"] = pf.grid[best]
        pf.reset()
        if stage != "train":
            for prefix, coll in (("", self.pose[stage + "_"]), ("lmf_", self.lmf_pose[stage + "_"])):
                if coll.update_count:
                    out.update({f"{stage}/{prefix}{k}": float(v) for k, v in coll.compute().items()})
                coll.reset()
            for k in self.prune_kept:
                for name, metric in (("kept", self.prune_kept[k]), ("recall", self.prune_recall[k])):
                    if metric.update_count:
                        out[f"{stage}/prune{k}_{name}"] = float(metric.compute())
                    metric.reset()
            lmf = self.lmf_f1[stage + "_"]
            if int(lmf.pairs):
                out.update({f"{stage}/lmf_{k}": float(v.reshape(-1)[0]) for k, v in lmf.compute().items()})
            lmf.reset()
        self.log_dict(out, sync_dist=stage != "train", prog_bar=False)

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val")

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test")

    def configure_optimizers(self) -> Any:
        hp = self._hp
        factory = self.optimizer_factory or functools.partial(torch.optim.Adam, lr=hp.lr)
        opt = _fused_if_supported(factory, [p for p in self.parameters() if p.requires_grad])

        def schedule(step: int) -> float:
            return step_decay(step, hp.decay_start, hp.decay_every, hp.decay_factor, hp.lr, hp.min_lr)

        sched = torch.optim.lr_scheduler.LambdaLR(opt, schedule)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
