"""Helpers shared by the tests (importable by subprocesses started from the repository root)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path

import h5py
import lightning as L
import numpy as np
import torch
from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, open_dict

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
CONF = Path(str(resources.files("lmc_kornia") / "conf"))

#: a tiny training run on synthetic pairs (seconds on a CPU)
TINY = [
    "model.channels=16",
    "model.clusters=8",
    "model.num_blocks=1",
    "data.n_range=[60,120]",
    "data.batch_size=2",
    "data.val_size=2",
    "lmf.k_e=16",
    "trainer.accelerator=cpu",
]
#: TINY for file-backed data (no generator options: n_range, val_size)
TINY_FILES = [o for o in TINY if not o.startswith(("data.n_range", "data.val_size"))]


def data_root() -> Path:
    """Real image sets: $LMC_KORNIA_DATA or ../shared/data beside the checkout."""
    return Path(os.environ.get("LMC_KORNIA_DATA", SHARED / "data"))


def reference_root() -> Path:
    """The authors' reference outputs: $LMC_KORNIA_REFERENCE or ../shared/reference/official_lmcnet."""
    return Path(os.environ.get("LMC_KORNIA_REFERENCE", SHARED / "reference" / "official_lmcnet"))


def compose(
    config: str, overrides: list[str], out_dir: Path | str | None = None, config_dir: Path = CONF
) -> DictConfig:
    """The composed command config (``train``, ``eval``, ``prepare``) of the packaged conf/
    (``config_dir``: another folder, e.g. ``CONF / "hloc"`` for ``hloc_filter``).

    With ``out_dir`` the Hydra runtime config is set too (as ``@hydra.main`` would), so that
    ``${hydra:runtime.output_dir}`` resolves to it.
    """
    import lmc_kornia.cli.train  # noqa: F401  (stores model/lmcnet_defaults, as the command does)

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        cfg = hydra_compose(config, overrides=list(overrides), return_hydra_config=out_dir is not None)
    if out_dir is not None:
        with open_dict(cfg):
            cfg.hydra.runtime.output_dir = str(out_dir)
        HydraConfig.instance().set_config(cfg)
    return cfg


def prepare_cfg(**kw) -> DictConfig:
    """The ``prepare`` config with ``key=value`` overrides (progress off)."""
    return compose("prepare", [f"{k}={v}" for k, v in {"progress": "false", **kw}.items()])


def eval_cfg(overrides: list[str]) -> DictConfig:
    """The ``eval`` config with overrides."""
    return compose("eval", overrides)


def train_cfg(overrides: list[str], out_dir: Path | str | None = None) -> DictConfig:
    """The ``train`` config with overrides (and its run directory)."""
    return compose("train", overrides, out_dir)


def run_steps(overrides, out_dir, steps):
    """Train ``steps`` steps of the TINY model on file-backed data (``overrides``), validating at the end."""
    from lmc_kornia.cli.train import run

    steps_ = [f"trainer.max_steps={steps}", f"trainer.val_check_interval={steps}"]
    return run(train_cfg([*TINY_FILES, *overrides, *steps_], out_dir))  # overrides may null a TINY group


def quiet_trainer(max_steps: int, val_every: int, **kw) -> L.Trainer:
    """A CPU ``L.Trainer`` of ``max_steps`` steps validating every ``val_every``: no logger,
    checkpoints, progress bar or sanity validation (``kw``: further Trainer arguments)."""
    return L.Trainer(
        accelerator="cpu",
        max_steps=max_steps,
        val_check_interval=val_every,
        check_val_every_n_epoch=None,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        num_sanity_val_steps=0,
        **kw,
    )


def cache_contents(path) -> dict[str, np.ndarray]:
    """Every array of a prepared cache by ``pair/key``."""
    with h5py.File(path, "r") as f:
        return {f"{n}/{k}": np.asarray(f["pairs"][n][k]) for n in f["pairs"] for k in f["pairs"][n]}


def tiny_cache(path, source, n_pairs=3):
    """A prepared cache of synthetic pairs (pixels, labels, features; K, R, t for "pairs")."""
    from lmc_kornia.data.datasets.synthetic import SyntheticConfig, sample_pair
    from lmc_kornia.data.pipeline.cache import open_cache, write_pair

    mode = "static" if source == "pairs" else "dynamic"
    with open_cache(path, source) as f:
        for i in range(n_pairs):
            p = sample_pair(i, SyntheticConfig(mode=mode, n_range=(80, 120)))
            n = len(p["labels"])
            data = {
                "pixels": p["pixels"],
                "labels": p["labels"],
                "image_feats": np.zeros((n, 134)),
                "geom_feats": np.zeros((n, 2)),
                "ratio": np.random.default_rng(i).uniform(0.5, 1.0, n),
                "mutual": (np.random.default_rng(i + 1).random(n) > 0.5).astype(np.float64),
                "hw0": p["hw"],
                "hw1": p["hw"],
            }
            if mode == "static":
                data.update(K0=p["K0"], K1=p["K1"], R=p["R"], t=p["t"])
            write_pair(f, f"p{i}", data)
    return path


def coherent_motion(
    n: int, outlier_ratio: float, seed: int = 0, dtype=torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Correspondences ``(1, n, 4)`` of a smooth motion field with random outliers, and labels ``(1, n)``."""
    g = torch.Generator().manual_seed(seed)
    x0 = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1
    a = torch.tensor([[1.05, 0.08], [-0.06, 0.97]], dtype=torch.float64)
    x1 = x0 @ a.T + torch.tensor([0.1, -0.05], dtype=torch.float64)
    x1 = x1 + 0.05 * torch.sin(2 * x0.flip(1)) + 0.002 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    labels = torch.rand(n, generator=g) >= outlier_ratio
    x1[~labels] = torch.rand(int((~labels).sum()), 2, generator=g, dtype=torch.float64) * 2 - 1
    return torch.cat([x0, x1], 1)[None].to(dtype), labels[None]


class RecordBatches(L.Callback):
    """Appends ``{"step", "xs"}`` (a fingerprint of each training batch) to a JSON-lines file."""

    def __init__(self, path: str) -> None:
        self.path = Path(path)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"step": trainer.global_step, "xs": float(batch["xs"].double().sum())}) + "\n")


class KillAt(L.Callback):
    """Sends this process ``signal`` when training reaches ``step`` (at the start of that batch);
    ``group``: to its whole process group (DataLoader workers included), as a scheduler does;
    ``linger``: seconds the batch then goes on (a real step is long enough for what the signal
    did elsewhere, e.g. a worker's death, to reach the main process mid-batch);
    ``in_validation``: at the start of the first validation batch at that step instead."""

    def __init__(
        self,
        step: int,
        signal: int = int(signal.SIGKILL),
        group: bool = False,
        linger: float = 0.0,
        in_validation: bool = False,
    ) -> None:
        self.step, self.signal, self.group, self.linger = step, signal, group, linger
        self.in_validation = in_validation
        self.sent = False

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if not self.in_validation:
            self._fire(trainer)

    def on_validation_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        if self.in_validation and not trainer.sanity_checking:
            self._fire(trainer)

    def _fire(self, trainer) -> None:
        if trainer.global_step == self.step and not self.sent:
            self.sent = True
            if self.group:
                # from another process, as a scheduler's (a DataLoader worker exits quietly on a
                # SIGTERM from its parent, and dies of one from anyone else)
                cmd = f"import os; os.killpg({os.getpgid(0)}, {self.signal})"
                subprocess.run([sys.executable, "-c", cmd], check=False)
            else:
                os.kill(os.getpid(), self.signal)
            time.sleep(self.linger)  # resumed after the signal handlers (PEP 475)


def read_batches(path: Path) -> dict[int, float]:
    """The fingerprints :class:`RecordBatches` wrote, by step."""
    return {r["step"]: r["xs"] for r in map(json.loads, path.read_text().splitlines())}


_SIGKILL_DRIVER = """
import os, signal, sys
import {patched} as patched
write, written = patched.write_group, [0]
def write_then_die(group, *args, **kwargs):  # SIGKILL right after the n-th write is on disk
    write(group, *args, **kwargs)
    written[0] += {counted!r} in group.file.filename
    if written[0] == {n}:
        os.kill(os.getpid(), signal.SIGKILL)
patched.write_group = write_then_die
from {cli} import main
sys.argv = [{cli!r}, *sys.argv[1:]]
main()
"""


def sigkill_driver(cli: str, patched: str, n: int, counted: str = "") -> str:
    """A ``python -c`` script that runs CLI module ``cli`` (its Hydra arguments follow) and
    SIGKILLs itself right after the ``n``-th :func:`~lmc_kornia.data.pipeline.cache.write_group` call of
    module ``patched`` that writes to a file whose name contains ``counted`` has been flushed:
    a crash, an OOM kill or a pulled plug between two entries, deterministically (an outside
    kill timed by a file's growth can land inside an HDF5 write, which is not survivable)."""
    return _SIGKILL_DRIVER.format(cli=cli, patched=patched, n=int(n), counted=counted)


class FailAt(L.Callback):
    """Raises ``RuntimeError`` inside the training step of ``step`` (after its batch was drawn)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_before_backward(self, trainer, pl_module, loss) -> None:
        if trainer.global_step == self.step:
            raise RuntimeError(f"a failure inside step {self.step}")
