"""``last.ckpt`` a run can always resume from (:class:`LastCheckpoint`) and a best checkpoint that
survives resumes (:class:`BestCheckpoint`); the rules: docs/reliability.md.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import Checkpoint, ModelCheckpoint
from lightning.pytorch.utilities.exceptions import SIGTERMException

from lmc_kornia.files import replace_durably

log = logging.getLogger(__name__)


class LastCheckpoint(Checkpoint):
    """``<dirpath>/last.ckpt``, atomically, after every validation (never before a due one), every
    ``every_n_train_steps`` (0: never), at the end and on SIGTERM. List it after :class:`BestCheckpoint`."""

    FILENAME = "last.ckpt"

    def __init__(self, dirpath: str | os.PathLike, every_n_train_steps: int = 0) -> None:
        if every_n_train_steps < 0:
            raise ValueError(f"every_n_train_steps must be >= 0, got {every_n_train_steps}")
        self.dirpath = Path(dirpath)
        self.every_n_train_steps = every_n_train_steps
        # (global step, validations ended) of the state last written: a validation changes the
        # state (best score, loop counters) without a step
        self._saved: tuple[int, int] = (-1, -1)
        self._validations = 0

    @property
    def path(self) -> Path:
        return self.dirpath / self.FILENAME

    def save(self, trainer: L.Trainer) -> None:
        """Write the trainer's state to ``last.ckpt`` (all ranks call it; rank 0 writes)."""
        key = (trainer.global_step, self._validations)
        if trainer.sanity_checking or key == self._saved:
            return
        tmp = self.dirpath / f".{self.FILENAME}.tmp"
        if trainer.is_global_zero:
            self.dirpath.mkdir(parents=True, exist_ok=True)
        trainer.save_checkpoint(tmp)
        if trainer.is_global_zero:
            replace_durably(tmp, self.path)
        self._saved = key

    def on_train_batch_end(self, trainer: L.Trainer, *args: Any) -> None:
        if (
            self.every_n_train_steps
            and trainer.global_step % self.every_n_train_steps == 0
            and not validation_follows(trainer)
        ):
            self.save(trainer)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.state.fn == "fit" and not trainer.sanity_checking:
            self._validations += 1
            self.save(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.save(trainer)

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        # SIGTERM comes after a batch: keep the state. Other exceptions may come mid-batch (the
        # stream one batch ahead), so the last resume point written at a boundary is kept
        if not isinstance(exception, SIGTERMException):
            log.warning(
                "%s during training: %s keeps the last state written before it",
                type(exception).__name__,
                self.path,
            )
            return
        # inside a validation: keep the write before its batch (a resume would lose metrics)
        if trainer.state.fn != "fit" or trainer.validating:
            return
        try:
            self.save(trainer)
        except Exception as err:  # the exception being handled matters more than this one
            log.error("could not write %s after %s: %s", self.path, type(exception).__name__, err)


class BestCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` whose best score and path survive a resume into a new directory."""

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        best = state_dict.get("best_model_path") or ""
        if best and not Path(best).is_file():
            log.warning(
                "the best checkpoint this run resumes from, %s (%s %s), is gone: its score is "
                "forgotten, and the best of this run's own validations is kept",
                best,
                self.monitor,
                state_dict.get("best_model_score"),
            )
            state_dict = {
                **state_dict,
                "best_model_path": "",
                "best_model_score": None,
                "best_k_models": {},
                "kth_best_model_path": "",
                "kth_value": None,
            }
        super().load_state_dict({**state_dict, "dirpath": self.dirpath})


def validation_follows(trainer: L.Trainer) -> bool:
    """Whether Lightning validates right after this batch (its ``_should_check_val_fx``; True without it)."""
    loop = trainer.fit_loop.epoch_loop
    try:
        return bool(loop._should_check_val_fx(trainer.fit_loop._data_fetcher))
    except (AttributeError, TypeError):  # another Lightning's private API
        return True


class RunSettings(L.Callback):
    """Keeps the run's ``settings`` in its checkpoints: a resume with other settings warns and lists
    every changed key in :attr:`changes`; also the training time of all legs (:meth:`train_seconds`)."""

    def __init__(self, settings: dict[str, Any]) -> None:
        self.settings = settings
        self.changes: dict[str, list[Any]] = {}
        self._earlier_s = 0.0  # training seconds of the legs before this one
        self._t0: float | None = None

    def train_seconds(self) -> float:
        """Seconds spent in ``fit``'s training loop (validations included), over every leg."""
        running = time.perf_counter() - self._t0 if self._t0 is not None else 0.0
        return self._earlier_s + running

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._t0 = time.perf_counter()

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._earlier_s, self._t0 = self.train_seconds(), None

    def state_dict(self) -> dict[str, Any]:
        return {"settings": self.settings, "train_s": self.train_seconds()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._earlier_s = float(state_dict.get("train_s", 0.0))
        old = _flat(state_dict.get("settings") or {})
        new = _flat(self.settings)
        self.changes = {
            k: [old.get(k), new.get(k)] for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)
        }
        if self.changes:
            shown = "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in list(self.changes.items())[:12])
            log.warning("resumed with other settings than the run was started with: %s", shown)


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def refiner_from_checkpoint(path: str | os.PathLike, threshold: float | None = None) -> Any:
    """The :class:`~lmc_kornia.LMCRefiner` of a training checkpoint (network, normalisation, its or the
    given ``threshold``), without the training module. Raises ValueError for another file."""
    from lmc_kornia.model.weights import load_checkpoint_file
    from lmc_kornia.refiner import LMCRefiner

    ckpt = load_checkpoint_file(path)
    hp = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    if not isinstance(hp, dict) or "pytorch-lightning_version" not in ckpt or "model" not in hp:
        raise ValueError(f"{path}: not a training checkpoint of lmc_kornia.train (checkpoints/*.ckpt)")
    state = {k.removeprefix("net."): v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    refiner = LMCRefiner(
        threshold=float(hp.get("threshold", 0.95) if threshold is None else threshold),
        normalization=hp.get("normalization", "intrinsics"),
        **hp["model"],
    )
    refiner.net.load_state_dict(state)
    return refiner
