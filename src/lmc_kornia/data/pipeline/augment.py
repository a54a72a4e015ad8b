"""In-plane camera roll of prepared training pairs (issue #25's rotation augmentation).

Internet photos come turned by 90° or 180° (EXIF orientation not applied, a camera held
sideways), and SIFT-like descriptors match them as well as upright ones. A turn of an image by
θ about its principal point is, in ``K^{-1}`` coordinates, a roll of its camera about the optical
axis: ``x' = R_z(θ) x``. Rolling image 0 by θ₀ and image 1 by θ₁ keeps every label and changes
the relative pose ``X₁ = R X₀ + t`` to ``R' = R_z(θ₁) R R_z(θ₀)ᵀ``, ``t' = R_z(θ₁) t``. Written
here: kornia's augmentations act on images, and a cache holds correspondences.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lmc_kornia.twoview.geometry import essential_from_pose, normalized_virtual_grid


def roll_matrix(deg: float) -> np.ndarray:
    """``R_z(θ)`` (3, 3): a rotation by ``deg`` degrees about the optical axis."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class InPlaneRoll:
    """Each image of a training draw is rolled with probability ``prob`` by an angle drawn
    uniformly in ``[-max_deg, max_deg]``."""

    prob: float = 0.5
    max_deg: float = 180.0

    def __post_init__(self) -> None:
        if not 0 <= self.prob <= 1:
            raise ValueError(f"data.roll.prob must be in [0, 1], got {self.prob!r}")
        if not 0 <= self.max_deg <= 180:
            raise ValueError(f"data.roll.max_deg must be in [0, 180] degrees, got {self.max_deg!r}")

    @classmethod
    def from_dict(cls, conf: dict[str, Any] | None) -> InPlaneRoll | None:
        """None (or an empty dict) is off; unknown keys are refused by name."""
        if not conf:
            return None
        unknown = set(conf) - {"prob", "max_deg"}
        if unknown:
            raise ValueError(f"unknown data.roll options {sorted(unknown)}; known: ['max_deg', 'prob']")
        return cls(**{k: float(v) for k, v in conf.items()})

    def angles(self, rng: np.random.Generator) -> tuple[float, float]:
        """The roll of image 0 and of image 1 in degrees (0: not rolled)."""
        turn = rng.random(2) < self.prob
        deg = rng.uniform(-self.max_deg, self.max_deg, 2)
        return float(deg[0] * turn[0]), float(deg[1] * turn[1])

    def apply(self, item: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        """``item`` (``xs`` :math:`(N, 4)` in ``K^{-1}`` coordinates, ``R``, ``t``, ``virtual``)
        with both images rolled; labels and side information unchanged. Returns the item."""
        a0, a1 = self.angles(rng)
        if a0 == 0 and a1 == 0:
            return item
        r0, r1 = roll_matrix(a0), roll_matrix(a1)
        xs = item["xs"]
        item["xs"] = np.concatenate([xs[:, :2] @ r0[:2, :2].T, xs[:, 2:] @ r1[:2, :2].T], 1).astype(xs.dtype)
        if "R" in item:
            r = r1 @ item["R"].astype(np.float64) @ r0.T
            t = r1 @ item["t"].astype(np.float64)
            item["R"], item["t"] = r.astype(np.float32), t.astype(np.float32)
            item["virtual"] = normalized_virtual_grid(essential_from_pose(r, t)).astype(np.float32)
        item.pop("eigvals", None)  # the graph of rolled coordinates is another graph
        item.pop("eigvecs", None)
        return item
