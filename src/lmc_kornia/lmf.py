"""Laplacian Motion Fitting (Algorithm 1), a handcrafted pruner: the motion ``m = (x1 − x0, y1 − y0)``
smoothed on the kNN graph, ``s = U diag(1 / (1 + ηλ)) Uᵀ m`` (Proposition 1); an outlier's residual
``‖s − m‖`` is large. The eigenpairs are solved in float32 to 1e-4 (the same decisions as float64).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lmc_kornia.checks import check_finite_rows, check_mask, check_points, masked_fill_rows
from lmc_kornia.graph import (
    EigMethod,
    LaplacianKind,
    graph_laplacian,
    laplacian_eigenpairs,
    solve_smooth,
    solver_dtype,
    spectral_smooth,
)
from lmc_kornia.model.ops import full_precision


def laplacian_motion_fitting(
    xs: Tensor,
    k_e: int = 128,
    eta: float = 10.0,
    threshold: float = 0.025,
    knn: int = 8,
    sigma: float = 0.1,
    mask: Tensor | None = None,
    min_weight: float = 0.05,
    laplacian: LaplacianKind = "reference",
    spectral: str = "eig",
    eig_method: EigMethod = "auto",
    solver_tol: float = 1e-4,
    precise: bool = False,
) -> dict[str, Tensor]:
    """Score correspondences by their motion residual (Algorithm 1; paper defaults).

    Args:
        xs: :math:`(B, N, 4)` normalised; mask: :math:`(B, N)` real rows.
        k_e, eta, threshold: eigenpairs (128), η of Eq. (2), ε of ``‖R(η)m − m‖ < ε``.
        knn, sigma, min_weight, laplacian: the graph (:func:`lmc_kornia.graph.graph_laplacian`).
        spectral: ``"eig"`` or ``"solve"``; eig_method, solver_tol: the eigen-solve's.
        precise: float64 and the network's 1e-6 tolerance.

    Returns:
        ``residual`` :math:`(B, N, 2)`, ``score`` :math:`(B, N)` its norm, ``inliers`` (bool).

    Example:
        >>> out = laplacian_motion_fitting(torch.rand(1, 500, 4))
        >>> out["score"].shape, out["inliers"].dtype
        (torch.Size([1, 500]), torch.bool)
    """
    check_points(xs)
    if spectral not in ("eig", "solve"):
        raise ValueError(f"spectral must be 'eig' or 'solve', got {spectral!r}")
    m = check_mask(mask, xs)
    check_finite_rows(xs, m)
    b, n, _ = xs.shape
    if n == 0 or b == 0:
        out = xs.dtype if xs.dtype in (torch.float32, torch.float64) else torch.float32
        return {
            "residual": xs.new_zeros(b, n, 2, dtype=out),
            "score": xs.new_zeros(b, n, dtype=out),
            "inliers": torch.zeros(b, n, dtype=torch.bool, device=xs.device),
        }
    xs = masked_fill_rows(xs.detach(), m)
    motion = xs[..., 2:] - xs[..., :2]
    # full precision also inside a caller's autocast region (sparse products have no 16-bit kernels)
    with torch.no_grad(), full_precision(xs.device):
        exact = precise or spectral == "solve"
        dtype = solver_dtype(xs.device) if exact else torch.float32
        lap = graph_laplacian(xs, knn, sigma, min_weight, m, laplacian, dtype=dtype)
        if spectral == "solve":
            smooth = solve_smooth(motion.to(lap.diag.dtype), lap, eta)
        else:
            tol, degree = (1e-6, 24) if precise else (solver_tol, 12)
            vals, vecs = laplacian_eigenpairs(lap, k_e, method=eig_method, tol=tol, degree=degree)
            smooth = spectral_smooth(motion.to(vals.dtype), vals, vecs, eta)
    # the residual in float64: |m| of extreme coordinates squared overflows float32
    wide = torch.float64 if xs.device.type != "mps" else torch.float32
    res64 = masked_fill_rows(smooth.to(wide) - motion.to(wide), m)
    score = res64.norm(dim=-1)
    out = xs.dtype if xs.dtype in (torch.float32, torch.float64) else torch.float32
    return {"residual": res64.to(out), "score": score.to(out), "inliers": (score < threshold) & m}


class LaplacianMotionFitting(nn.Module):
    """:func:`laplacian_motion_fitting` as a module (its keyword arguments fixed): ``forward(xs, mask)``."""

    def __init__(self, k_e: int = 128, eta: float = 10.0, threshold: float = 0.025, **graph: object) -> None:
        super().__init__()
        self.k_e, self.eta, self.threshold = k_e, eta, threshold
        self.graph = graph

    def forward(self, xs: Tensor, mask: Tensor | None = None) -> dict[str, Tensor]:
        return laplacian_motion_fitting(
            xs,
            self.k_e,
            self.eta,
            self.threshold,
            mask=mask,
            **self.graph,  # type: ignore[arg-type]
        )
