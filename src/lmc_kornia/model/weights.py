"""Weights on disk: the shipped names, our plain checkpoint files and clear errors for bad files.

Named weights are looked up in the package's ``weights/`` folder, then in
``$LMC_KORNIA_WEIGHTS``, then in :data:`urls` (a module-level ``{name: [primary, mirror]}``, as
kornia's; empty: every shipped weight is a file of the package, loaded offline).
"""

from __future__ import annotations

import os
import pickle
import zipfile
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import torch

FORMAT_VERSION = 1

#: Named weights: ``name -> [primary url, mirror]``. Files are looked up first in the
#: package's ``weights/`` folder, then in ``$LMC_KORNIA_WEIGHTS``, then downloaded.
urls: dict[str, list[str]] = {}


def known_weights() -> list[str]:
    """Names accepted by :meth:`LMCRefiner.from_pretrained` (shipped files and ``urls``)."""
    names = set(urls)
    pkg = resources.files("lmc_kornia") / "weights"
    if pkg.is_dir():
        names |= {p.name.removesuffix(".pt") for p in pkg.iterdir() if p.name.endswith(".pt")}
    return sorted(names)


def resolve_weight(name_or_path: str | os.PathLike) -> Path | str:
    """The file of a weight name or path (a ``str`` URL for names only in :data:`urls`).

    Raises:
        FileNotFoundError: a path that is not a file; ValueError: an unknown name (the known
            ones are listed).
    """
    path = Path(name_or_path)
    if path.suffix or path.exists() or os.sep in str(name_or_path):
        if not path.is_file():
            raise FileNotFoundError(f"no checkpoint file at {path}")
        return path
    name = str(name_or_path)
    if name not in known_weights() and name.replace("_", "-") in known_weights():
        name = name.replace("_", "-")  # the torch.hub entry's spelling (pose_v2) of pose-v2
    pkg = resources.files("lmc_kornia") / "weights" / f"{name}.pt"
    if pkg.is_file():
        return Path(str(pkg))
    env = os.environ.get("LMC_KORNIA_WEIGHTS")
    if env and (Path(env) / f"{name}.pt").is_file():
        return Path(env) / f"{name}.pt"
    if name in urls:
        return urls[name][0]
    raise ValueError(
        f"unknown pretrained weights {name!r}; known names: {known_weights()} (or pass a file path)"
    )


def load_checkpoint_file(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Any:
    """``torch.load(path, weights_only=True)`` with errors that name the file and say what is wrong.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an empty, truncated or corrupt file, a file that is not a PyTorch
            checkpoint, or one holding pickled objects (which weights-only loading refuses).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {path}")
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{path}: empty file (0 bytes), not a checkpoint")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        if zipfile.is_zipfile(path):
            raise ValueError(
                f"{path}: holds pickled Python objects, which are not loaded (weights_only=True); an "
                "lmc_kornia weight holds plain tensors and values only (LMCRefiner.save_pretrained)"
            ) from err
        raise ValueError(f"{path}: not a PyTorch checkpoint (unreadable data)") from err
    except (RuntimeError, EOFError, KeyError, ValueError, OSError) as err:
        with open(path, "rb") as f:
            zip_header = f.read(4) == b"PK\x03\x04"  # torch.save writes a zip archive
        if zip_header:
            raise ValueError(
                f"{path}: not a readable PyTorch checkpoint: the file ({size} bytes) is truncated or "
                "corrupt; copy or save it again"
            ) from err
        raise ValueError(f"{path}: not a PyTorch checkpoint ({type(err).__name__}: {err})") from err


def check_checkpoint(ckpt: Any, source: str) -> None:
    """Refuse, naming ``source``, what is not a refiner weight of our format or the authors'.

    Checked before anything is built from ``ckpt``, so a bad file fails with its name, not deep
    inside ``load_state_dict``.

    Raises:
        ValueError: not a dict, a Lightning training checkpoint, missing ``config``/``state_dict``,
            a ``config`` without a ``model`` dict, NaN/Inf weights, or a newer format version.
    """
    if not isinstance(ckpt, Mapping):
        raise ValueError(f"{source}: a checkpoint must be a dict, got {type(ckpt).__name__}")
    if "pytorch-lightning_version" in ckpt:
        raise ValueError(
            f"{source}: a Lightning training checkpoint (to resume training with ckpt_path=), not "
            "a refiner weight: load the run's lmc_refiner.pt, written beside its checkpoints/ "
            "folder with the tuned threshold, or lmc_kornia.training.refiner_from_checkpoint(path)"
        )
    if "network_state_dict" in ckpt:  # the authors' format: LMCNet.from_official_checkpoint checks it
        return
    if not {"config", "state_dict"} <= set(ckpt):
        raise ValueError(f"{source}: not an lmc_kornia checkpoint (needs 'config' and 'state_dict' keys)")
    cfg = ckpt["config"]
    if not isinstance(cfg, Mapping) or not isinstance(cfg.get("model", {}), Mapping):
        raise ValueError(f"{source}: the checkpoint's 'config' must be a dict with a 'model' dict")
    bad = [k for k, v in ckpt["state_dict"].items() if v.is_floating_point() and not bool(v.isfinite().all())]
    if bad:
        raise ValueError(
            f"{source}: {len(bad)} weight tensor(s) hold NaN or Inf values (e.g. {bad[0]}): a "
            "diverged or corrupt training run; use another checkpoint"
        )
    if int(cfg.get("format_version", FORMAT_VERSION)) > FORMAT_VERSION:
        raise ValueError(
            f"{source}: checkpoint format {cfg['format_version']} is newer than {FORMAT_VERSION}"
        )
