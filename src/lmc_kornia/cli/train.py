"""``python -m lmc_kornia.train`` (or ``lmc-train``): train LMCNet with Hydra and Lightning.

The configs ship in the package (``lmc_kornia/conf``). A run directory gets
``checkpoints/last.ckpt`` (resume: ``ckpt_path=``), the best checkpoint, ``lmc_refiner.pt``
(:meth:`lmc_kornia.LMCRefiner.from_pretrained`), ``summary.json`` and logs (docs/training.md).

Examples::

    python -m lmc_kornia.train
    python -m lmc_kornia.train +experiment=ablation_ke16
    python -m lmc_kornia.train -m +experiment=ablation_ke16,ablation_ke32,ablation_ke64
"""

from __future__ import annotations

import inspect
import json
import logging
import platform
import signal
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from lightning.pytorch.callbacks import ModelCheckpoint, ProgressBar
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from lmc_kornia.cli.entry_points import user_errors
from lmc_kornia.files import write_text_atomic
from lmc_kornia.model import LMCNet
from lmc_kornia.refiner import LMCRefiner
from lmc_kornia.runtime import match_threads_to_cpus, tune_malloc
from lmc_kornia.training.checkpoints import RunSettings
from lmc_kornia.training.module import LMCLightningModule
from lmc_kornia.training.thresholds import tune_threshold
from lmc_kornia.training.warm_start import init_from

log = logging.getLogger(__name__)

#: ``conf/model/lmcnet.yaml`` extends this node, so that every key of ``LMCNet.default_conf`` takes a
#: ``model.<key>=`` override and a new switch is written once, in the network
ConfigStore.instance().store(group="model", name="lmcnet_defaults", node=LMCNet.default_conf)


def _instantiate_group(group: DictConfig | None) -> list[Any]:
    if not group:
        return []
    return [instantiate(c) for c in group.values() if c is not None and "_target_" in c]


def _floats(results: list[dict[str, Any]]) -> dict[str, float]:
    """The metrics Lightning's ``validate``/``test`` return (one dict per loader) as plain floats."""
    return {k: float(v) for r in results for k, v in r.items()}


def check_resume_checkpoint(path: str | Path) -> None:
    """Raise a clear error unless ``path`` is a Lightning training checkpoint to resume from.

    A refiner weight (``lmc_refiner.pt``, a shipped name) or an authors' checkpoint starts a new
    run with ``init_from=`` instead.
    """
    from lmc_kornia.model.weights import load_checkpoint_file

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(
            f"ckpt_path: no checkpoint file at {p} (resume from a run's checkpoints/last.ckpt)"
        )
    try:
        ckpt = load_checkpoint_file(p)
    except ValueError as err:
        raise ValueError(f"ckpt_path: {err}") from err
    if isinstance(ckpt, dict) and "pytorch-lightning_version" in ckpt:
        return
    if isinstance(ckpt, dict) and ({"config", "state_dict"} <= set(ckpt) or "network_state_dict" in ckpt):
        raise ValueError(
            f"ckpt_path={p} is a refiner weight (an lmc_refiner.pt or an authors' checkpoint), not a "
            f"training checkpoint: start a new run from it with init_from={p}"
        )
    raise ValueError(
        f"ckpt_path={p} is not a Lightning training checkpoint (resume from checkpoints/last.ckpt)"
    )


def _side_by_side(metrics: dict[str, float], stage: str) -> dict[str, dict[str, float]]:
    """``{"model": {...}, "lmf": {...}}`` from ``stage/...`` and ``stage/lmf_...`` keys."""
    pre, lmf = f"{stage}/", f"{stage}/lmf_"
    return {
        "model": {k.removeprefix(pre): v for k, v in metrics.items() if not k.startswith(lmf)},
        "lmf": {k.removeprefix(lmf): v for k, v in metrics.items() if k.startswith(lmf)},
    }


def geometric_loss_in_run(cfg: DictConfig) -> bool:
    """Whether the geometric loss can take part in training: ``loss.geom_loss_weight > 0`` and
    ``loss.geom_loss_start < trainer.max_steps`` (no limit when ``max_steps`` is unset or −1).

    When it cannot, the training pairs need no virtual correspondences (the loss's only input
    from the data), and a DataModule that makes them (``train_virtual``) is told to skip them.
    """
    # what the training module gets: the loss group's values over the module's own defaults
    defaults = inspect.signature(LMCLightningModule).parameters
    loss = {k: defaults[k].default for k in ("geom_loss_weight", "geom_loss_start")}
    loss.update(cfg.get("loss") or {})
    if float(loss["geom_loss_weight"]) <= 0:
        return False
    max_steps = cfg.trainer.get("max_steps")
    if max_steps is None or int(max_steps) < 0:
        return True
    return int(loss["geom_loss_start"]) < int(max_steps)


def _virtual_only_if_used(datamodule: Any, cfg: DictConfig) -> None:
    """Skip the training pairs' virtual correspondences where no step can use them (see above)."""
    if not hasattr(datamodule, "train_virtual"):
        return
    if geometric_loss_in_run(cfg):
        if not datamodule.train_virtual:
            raise ValueError(
                f"data.train_virtual=false, but the geometric loss starts at step "
                f"{cfg.loss.geom_loss_start} < trainer.max_steps={cfg.trainer.max_steps}: it would "
                "have no virtual correspondences (set loss.geom_loss_weight=0 to train without it)"
            )
    elif datamodule.train_virtual:
        datamodule.train_virtual = False
        log.info(
            "training pairs without virtual correspondences: the geometric loss cannot start "
            "within trainer.max_steps (loss.geom_loss_start=%s)",
            cfg.get("loss", {}).get("geom_loss_start"),
        )


def resolve_auto_resume(out_dir: Path) -> dict[str, Any] | str | None:
    """``ckpt_path=auto``: what a run directory holds decides how its run goes on.

    Returns:
        the run's summary when it finished (``summary.json``, written last: nothing to redo), else
        the path of its ``checkpoints/last.ckpt`` to resume from, else ``None`` (a new run). A
        killed sweep (``-m``) rerun with the same command so continues where each run stopped.
    """
    summary = out_dir / "summary.json"
    if summary.is_file():
        try:
            return dict(json.loads(summary.read_text()))
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(
                f"ckpt_path=auto: {summary} is unreadable ({err}); remove it to redo the run"
            ) from err
    last = out_dir / "checkpoints" / "last.ckpt"
    return str(last) if last.is_file() else None


def check_run_config(cfg: DictConfig, out_dir: Path) -> None:
    """Refuse, before any work, settings that would fail late or silently (each named).

    A run directory that holds a run's ``checkpoints/last.ckpt`` is not trained into again
    without ``ckpt_path=`` (that would overwrite the finished run's resume point).
    """
    last = out_dir / "checkpoints" / "last.ckpt"
    if last.exists() and not cfg.get("ckpt_path"):
        raise ValueError(
            f"{out_dir} holds a training run ({last}): resume it with ckpt_path={last}, "
            "or train into another folder (hydra.run.dir=...)"
        )
    t = cfg.trainer
    max_steps = t.get("max_steps")
    if max_steps is not None and (not isinstance(max_steps, int) or max_steps == 0 or max_steps < -1):
        raise ValueError(f"trainer.max_steps must be a positive int (or -1), got {max_steps!r}")
    vci = t.get("val_check_interval")
    if vci is not None and (isinstance(vci, bool) or not isinstance(vci, int | float) or vci <= 0):
        raise ValueError(f"trainer.val_check_interval must be > 0 (steps, or a fraction), got {vci!r}")


def run(cfg: DictConfig) -> dict[str, Any]:
    """Train, validate the best checkpoint, write ``lmc_refiner.pt`` and ``summary.json``.

    Returns:
        the summary dict.
    """
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    if cfg.get("ckpt_path") == "auto":
        finished = resolve_auto_resume(out_dir)
        if isinstance(finished, dict):
            log.info("%s holds a finished run (summary.json): nothing to do", out_dir)
            return finished
        cfg.ckpt_path = finished
    check_run_config(cfg, out_dir)
    L.seed_everything(cfg.seed, workers=True)
    datamodule = instantiate(cfg.data, _convert_="all")  # plain lists and dicts for the library
    _virtual_only_if_used(datamodule, cfg)
    normalization = getattr(datamodule, "normalization", "intrinsics")
    module = LMCLightningModule(
        model=OmegaConf.to_container(cfg.model, resolve=True),  # type: ignore[arg-type]
        threshold=cfg.threshold,
        normalization=normalization,
        lmf=OmegaConf.to_container(cfg.lmf, resolve=True) if cfg.get("lmf") else None,  # type: ignore[arg-type]
        optimizer=instantiate(cfg.optim.optimizer),
        lr=cfg.optim.optimizer.lr,
        decay_start=cfg.optim.decay_start,
        decay_every=cfg.optim.decay_every,
        decay_factor=cfg.optim.decay_factor,
        min_lr=cfg.optim.min_lr,
        trainable=OmegaConf.to_container(cfg.optim.trainable) if cfg.optim.get("trainable") else None,  # type: ignore[arg-type]
        **cfg.loss,
    )
    if cfg.get("ckpt_path"):
        check_resume_checkpoint(cfg.ckpt_path)
    copied = init_from(module, cfg.init_from) if cfg.get("init_from") else 0
    callbacks = _instantiate_group(cfg.get("callbacks"))
    legs = ("ckpt_path", "hydra", "callbacks", "logger")  # may differ between the legs of one run
    settings = {
        k: OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
        for k, v in cfg.items()
        if k not in legs
    }
    settings.get("trainer", {}).pop("default_root_dir", None)
    run_settings = RunSettings(settings)
    callbacks.insert(0, run_settings)
    if cfg.trainer.get("enable_progress_bar") is False:  # Lightning refuses a progress bar callback then
        callbacks = [c for c in callbacks if not isinstance(c, ProgressBar)]
    loggers = _instantiate_group(cfg.get("logger"))
    trainer: L.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    start = time.perf_counter()
    trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
    wall = time.perf_counter() - start
    if getattr(trainer, "fast_dev_run", False):
        return {"fast_dev_run": True, "global_step": trainer.global_step}
    best_cb = next((c for c in callbacks if isinstance(c, ModelCheckpoint) and c.best_model_path), None)
    best = best_cb.best_model_path if best_cb is not None else ""
    best_score = (
        float(best_cb.best_model_score)
        if best_cb is not None and best_cb.best_model_score is not None
        else None
    )
    final = LMCLightningModule.load_from_checkpoint(best, map_location="cpu") if best else module
    val_trainer = L.Trainer(
        accelerator=cfg.trainer.get("accelerator", "auto"),
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_checkpointing=False,
    )
    val_metrics = _floats(val_trainer.validate(final, datamodule=datamodule, verbose=False))
    test_metrics: dict[str, float] = {}
    paths = getattr(datamodule, "paths", None)
    if isinstance(paths, dict) and paths.get("test") is not None and paths.get("test") == paths.get("val"):
        # the test cache is the validation cache: the same numbers, not computed twice
        test_metrics = {f"test/{k.removeprefix('val/')}": v for k, v in val_metrics.items()}
    elif hasattr(datamodule, "test_dataloader"):
        # the checkpoint was chosen on the validation pairs: report held-out pairs too
        test_metrics = _floats(val_trainer.test(final, datamodule=datamodule, verbose=False))
    threshold, threshold_f1 = float(cfg.threshold), dict[str, float]()
    if cfg.get("tune_threshold"):
        threshold, threshold_f1 = tune_threshold(final, datamodule.val_dataloader())
        log.info("inlier threshold tuned on the validation pairs: %.2f (F1 %s)", threshold, threshold_f1)
    elif val_metrics.get("val/f1_best", 0.0) - val_metrics.get("val/f1", 0.0) > 0.05:
        log.warning(
            "the saved threshold %.2f gives validation F1 %.3f, the best threshold %.2f gives %.3f: "
            "train with tune_threshold=true, or load the refiner with threshold=%.2f",
            threshold,
            val_metrics["val/f1"],
            val_metrics.get("val/threshold_best", float("nan")),
            val_metrics["val/f1_best"],
            val_metrics.get("val/threshold_best", float("nan")),
        )
    refiner = LMCRefiner(threshold=threshold, normalization=normalization, **final.net.conf)
    refiner.net.load_state_dict(final.net.state_dict())
    device = str(next(module.parameters()).device)
    meta = {
        "task_name": cfg.task_name,
        "global_step": trainer.global_step,
        "wall_time_s": round(wall, 1),
        "train_time_s": round(run_settings.train_seconds(), 1),  # every leg of a resumed run
        "device": device if device == "cpu" else torch.cuda.get_device_name(),
        "host": platform.processor() or platform.machine(),
        "overrides": list(HydraConfig.get().overrides.task),
        "best_checkpoint": best,
        "best_score": best_score,
        "threshold": threshold,
        "init_from": cfg.get("init_from"),
        "init_tensors": copied,
        "threshold_val_f1": threshold_f1,
        "batch_size": cfg.data.get("batch_size"),
        "max_steps": cfg.trainer.get("max_steps"),
        # the per-match inputs the weight needs besides the coordinates (lmc_kornia.model.side)
        "side_info": list(final.net.conf["side_info"]),
        "resumed_with_changes": run_settings.changes,
    }
    refiner.save_pretrained(out_dir / "lmc_refiner.pt", meta=meta)
    summary = {**meta, **_side_by_side(val_metrics, "val"), "etas": final.net.etas}
    if test_metrics:
        summary["test"] = _side_by_side(test_metrics, "test")
    write_text_atomic(out_dir / "summary.json", json.dumps(summary, indent=2))
    log.info("summary: %s", json.dumps(summary))
    return summary


@hydra.main(version_base="1.3", config_path="pkg://lmc_kornia.conf", config_name="train")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (console script ``lmc-train``).

    SIGTERM (``kill``, ``timeout``, a scheduler's preemption) stops training after the current
    batch with ``checkpoints/last.ckpt`` written; the process exits with status 143 (128 +
    SIGTERM), so that a scheduler sees the run as interrupted. Ctrl-C keeps the last one written (status 1).
    """
    tune_malloc()
    match_threads_to_cpus()
    try:
        with user_errors("train"):
            run(cfg)
    except SIGTERMException:
        last = Path(HydraConfig.get().runtime.output_dir) / "checkpoints" / "last.ckpt"
        log.warning("terminated: the state reached is in %s; resume with ckpt_path=%s", last, last)
        sys.exit(128 + signal.SIGTERM)


if __name__ == "__main__":
    main()
