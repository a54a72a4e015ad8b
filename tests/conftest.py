"""Shared fixtures: paths to ../shared (reference outputs, real data), dtypes, devices."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def data_root() -> Path:
    """Real image sets: $LMC_KORNIA_DATA or ../shared/data beside the checkout."""
    return Path(os.environ.get("LMC_KORNIA_DATA", SHARED / "data"))


def reference_root() -> Path:
    """The authors' reference outputs: $LMC_KORNIA_REFERENCE or ../shared/reference/official_lmcnet."""
    return Path(os.environ.get("LMC_KORNIA_REFERENCE", SHARED / "reference" / "official_lmcnet"))


@pytest.fixture
def data_dir() -> Path:
    path = data_root()
    if not path.is_dir():
        pytest.skip(f"real data not found at {path} (set LMC_KORNIA_DATA)")
    return path


@pytest.fixture
def reference_dir() -> Path:
    path = reference_root()
    if not (path / "reference_io.npz").is_file():
        pytest.skip(f"reference outputs not found at {path} (set LMC_KORNIA_REFERENCE)")
    return path


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request: pytest.FixtureRequest) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request: pytest.FixtureRequest) -> torch.dtype:
    return request.param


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
