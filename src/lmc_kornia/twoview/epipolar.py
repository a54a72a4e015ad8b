"""Two-view epipolar geometry in torch shared by training and evaluation. The 8-point solve is
written here: kornia's ``find_fundamental`` has a NaN backward at repeated singular values.
"""

from __future__ import annotations

import torch
from kornia.geometry.epipolar import motion_from_essential_choose_solution, normalize_points
from torch import Tensor


def _design(x0: Tensor, x1: Tensor) -> Tensor:
    """Rows of ``x1ᵀ E x0 = 0`` for ``vec(E)`` row-major: :math:`(B, N, 9)`."""
    u0, v0 = x0[..., 0], x0[..., 1]
    u1, v1 = x1[..., 0], x1[..., 1]
    one = torch.ones_like(u0)
    return torch.stack([u1 * u0, u1 * v0, u1, v1 * u0, v1 * v0, v1, u0, v0, one], -1)


def weighted_eight_point(
    x0: Tensor, x1: Tensor, weights: Tensor, min_gap: float = 1e-10
) -> tuple[Tensor, Tensor]:
    """``E`` :math:`(B, 3, 3)` minimising ``Σ w_i (x1_iᵀ E x0_i)²``, ``‖E‖ = 1`` (Hartley-normalised, no
    rank-2 step, as the reference) of ``x0, x1`` :math:`(B, N, 2)`, ``weights`` :math:`(B, N)`, and
    ``ok`` :math:`(B,)`: false (``E = 0``) where the two smallest eigenvalues are within ``min_gap``."""
    dtype = x0.dtype
    x0d, x1d, wd = x0.double(), x1.double(), weights.double().clamp_min(0.0)
    p0, t0 = normalize_points(x0d, weights=wd)
    p1, t1 = normalize_points(x1d, weights=wd)
    a = _design(p0, p1)
    m = a.transpose(1, 2) @ (wd.unsqueeze(-1) * a)
    with torch.no_grad():
        ev = torch.linalg.eigvalsh(m)
        scale = ev[:, -1].abs().clamp_min(1e-300)
        enough = (wd > 1e-6).sum(1) >= 8
        ok = enough & ((ev[:, 1] - ev[:, 0]) / scale > min_gap) & torch.isfinite(ev).all(1)
    safe = torch.diag(torch.arange(1.0, 10.0, dtype=torch.float64, device=m.device))
    m = torch.where(ok[:, None, None], m, safe)
    _, vecs = torch.linalg.eigh(m)
    e = vecs[..., 0].reshape(-1, 3, 3)
    e = t1.transpose(1, 2) @ e @ t0
    e = e / e.flatten(1).norm(dim=1).clamp_min(1e-300)[:, None, None]
    e = torch.where(ok[:, None, None], e, torch.zeros_like(e))
    return e.to(dtype), ok


def symmetric_epipolar_distance(x0: Tensor, x1: Tensor, e: Tensor, eps: float = 1e-12) -> Tensor:
    """Squared symmetric epipolar distance ``(x1ᵀEx0)² (1/‖(Ex0)_{12}‖² + 1/‖(Eᵀx1)_{12}‖²)``.

    ``x0, x1`` :math:`(B, V, 2)`, ``e`` :math:`(B, 3, 3)` → :math:`(B, V)`; the line norms are floored
    at ``eps`` (kornia's ignores its ``eps``: NaN gradients for a degenerate ``E``).
    """
    h0 = torch.cat([x0, torch.ones_like(x0[..., :1])], -1)
    h1 = torch.cat([x1, torch.ones_like(x1[..., :1])], -1)
    l1 = h0 @ e.transpose(1, 2)  # lines in image 1: E x0
    l0 = h1 @ e  # lines in image 0: Eᵀ x1
    num = (h1 * l1).sum(-1) ** 2
    return num * (1.0 / (l1[..., :2].pow(2).sum(-1) + eps) + 1.0 / (l0[..., :2].pow(2).sum(-1) + eps))


def rotation_error_deg(r_est: Tensor, r_gt: Tensor) -> Tensor:
    """Angle of ``R_estᵀ R_gt`` in degrees: :math:`(B, 3, 3)` x2 → :math:`(B,)`."""
    cos = ((r_est.transpose(1, 2) @ r_gt).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


def translation_error_deg(t_est: Tensor, t_gt: Tensor) -> Tensor:
    """Angle between translation directions up to sign, degrees: :math:`(B, 3)` x2 → :math:`(B,)`."""
    t_est, t_gt = t_est.reshape(-1, 3), t_gt.reshape(-1, 3)
    cos = (t_est * t_gt).sum(-1).abs() / (t_est.norm(dim=-1) * t_gt.norm(dim=-1)).clamp_min(1e-12)
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


def pose_error_deg(r_est: Tensor, t_est: Tensor, r_gt: Tensor, t_gt: Tensor) -> Tensor:
    """``max(R_err, t_err)`` in degrees, :math:`(B,)`."""
    return torch.maximum(rotation_error_deg(r_est, r_gt), translation_error_deg(t_est, t_gt))


def pose_from_weights(
    xs: Tensor, weights: Tensor, mask: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Relative pose from the weighted 8-point essential matrix (no RANSAC; fast validation).

    ``xs`` :math:`(B, N, 4)`, ``weights`` :math:`(B, N)` → ``R`` :math:`(B, 3, 3)`, ``t``, ``ok``.
    """
    w = weights if mask is None else weights * mask.to(weights.dtype)
    with torch.no_grad():
        e, ok = weighted_eight_point(xs[..., :2], xs[..., 2:], w)
        eye = torch.eye(3, dtype=xs.dtype, device=xs.device).expand(xs.shape[0], 3, 3)
        sel = w > 0
        r, t, _, _ = motion_from_essential_choose_solution(
            torch.where(ok[:, None, None], e, eye), eye, eye, xs[..., :2], xs[..., 2:], mask=sel
        )
    return r, t.reshape(-1, 3), ok
