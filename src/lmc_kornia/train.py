"""``python -m lmc_kornia.train`` (or ``lmc-train``): train LMCNet with Hydra and Lightning.

The configs ship inside the package (``lmc_kornia/conf``), so an installed package finds
them without a source checkout. The bare command runs the quick CPU profile on synthetic
data and leaves in its run directory (``hydra.run.dir=...`` to choose it):

- ``checkpoints/last.ckpt`` (resume with ``ckpt_path=...``) and the best checkpoint;
- ``lmc_refiner.pt``: the plain checkpoint :meth:`lmc_kornia.LMCRefiner.from_pretrained` loads;
- ``summary.json``: metrics of the model (best checkpoint by validation F1) and of LMF side
  by side, on the validation pairs and on held-out test pairs (``"test"``);
- ``csv/`` and ``tensorboard/`` logs.

Examples::

    python -m lmc_kornia.train
    python -m lmc_kornia.train +experiment=ablation_ke16
    python -m lmc_kornia.train -m +experiment=ablation_ke16,ablation_ke32,ablation_ke64
    python -m lmc_kornia.train trainer=paper data.batch_size=32
"""

from __future__ import annotations

import json
import logging
import platform
import time
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from lmc_kornia.module import LMCLightningModule
from lmc_kornia.refiner import LMCRefiner

log = logging.getLogger(__name__)


def _instantiate_group(group: DictConfig | None) -> list[Any]:
    if not group:
        return []
    return [instantiate(c) for c in group.values() if c is not None and "_target_" in c]


def _side_by_side(metrics: dict[str, float], stage: str) -> dict[str, dict[str, float]]:
    """``{"model": {...}, "lmf": {...}}`` from ``stage/...`` and ``stage/lmf_...`` keys."""
    pre, lmf = f"{stage}/", f"{stage}/lmf_"
    return {
        "model": {k.removeprefix(pre): v for k, v in metrics.items() if not k.startswith(lmf)},
        "lmf": {k.removeprefix(lmf): v for k, v in metrics.items() if k.startswith(lmf)},
    }


def run(cfg: DictConfig) -> dict[str, Any]:
    """Train, validate the best checkpoint, write ``lmc_refiner.pt`` and ``summary.json``.

    Returns:
        the summary dict.
    """
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    L.seed_everything(cfg.seed, workers=True)
    datamodule = instantiate(cfg.data)
    normalization = getattr(datamodule, "normalization", "intrinsics")
    module = LMCLightningModule(
        model=OmegaConf.to_container(cfg.model, resolve=True),  # type: ignore[arg-type]
        threshold=cfg.threshold,
        normalization=normalization,
        lmf=OmegaConf.to_container(cfg.lmf, resolve=True) if cfg.get("lmf") else None,  # type: ignore[arg-type]
        **cfg.loss,
        **cfg.optim,
    )
    callbacks = _instantiate_group(cfg.get("callbacks"))
    loggers = _instantiate_group(cfg.get("logger"))
    trainer: L.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    start = time.perf_counter()
    trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
    wall = time.perf_counter() - start
    if getattr(trainer, "fast_dev_run", False):
        return {"fast_dev_run": True, "global_step": trainer.global_step}
    best = next(
        (c.best_model_path for c in callbacks if hasattr(c, "best_model_path") and c.best_model_path), ""
    )
    final = LMCLightningModule.load_from_checkpoint(best, map_location="cpu") if best else module
    val_trainer = L.Trainer(
        accelerator=cfg.trainer.get("accelerator", "auto"),
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_checkpointing=False,
    )
    val_trainer.validate(final, datamodule=datamodule, verbose=False)
    val_metrics = dict(getattr(final, "last_val", {}))
    test_metrics: dict[str, float] = {}
    if hasattr(datamodule, "test_dataloader"):
        # the checkpoint was chosen on the validation pairs: report held-out pairs too
        val_trainer.test(final, datamodule=datamodule, verbose=False)
        test_metrics = dict(getattr(final, "last_test", {}))
    refiner = LMCRefiner(threshold=cfg.threshold, normalization=normalization, **final.net.conf)
    refiner.net.load_state_dict(final.net.state_dict())
    device = str(next(module.parameters()).device)
    meta = {
        "task_name": cfg.task_name,
        "global_step": trainer.global_step,
        "wall_time_s": round(wall, 1),
        "device": device if device == "cpu" else torch.cuda.get_device_name(),
        "host": platform.processor() or platform.machine(),
        "overrides": list(HydraConfig.get().overrides.task),
        "best_checkpoint": best,
    }
    refiner.save_pretrained(out_dir / "lmc_refiner.pt", meta=meta)
    summary = {**meta, **_side_by_side(val_metrics, "val"), "etas": final.net.etas}
    if test_metrics:
        summary["test"] = _side_by_side(test_metrics, "test")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    log.info("summary: %s", json.dumps(summary))
    return summary


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (console script ``lmc-train``)."""
    run(cfg)


if __name__ == "__main__":
    main()
