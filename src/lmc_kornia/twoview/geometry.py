"""Small NumPy two-view helpers shared by the dataset readers, the preparation CLI and evaluation."""

from __future__ import annotations

import numpy as np


def skew(t: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[t]ₓ`` (3, 3) of a 3-vector."""
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``E = [t/‖t‖]ₓ R`` (3, 3) for ``X₁ = R X₀ + t``, so that ``x₁ᵀ E x₀ = 0``."""
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return skew(t / max(float(np.linalg.norm(t)), 1e-12)) @ np.asarray(R, dtype=np.float64)


def pixels_to_camera(pixels: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``K^{-1} [u, v, 1]``: pixels (n, 2) → normalised camera coordinates (n, 2)."""
    return (np.c_[pixels, np.ones(len(pixels))] @ np.linalg.inv(K).T)[:, :2]


def pixels_to_unit(pixels: np.ndarray, hw: np.ndarray | tuple[float, float]) -> np.ndarray:
    """Pixels (n, 2) to ``[-1, 1]`` by the image size ``hw = (H, W)``: ``2u/(W−1) − 1``, ``2v/(H−1) − 1``.

    The NumPy twin of :func:`lmc_kornia.model.normalization.normalize_with_image_size`.
    """
    h, w = float(hw[0]), float(hw[1])
    return pixels * np.array([2.0 / (w - 1), 2.0 / (h - 1)]) - 1.0


def centred_intrinsics(hw: np.ndarray | tuple[float, float], focal_ratio: float) -> np.ndarray:
    """A pinhole ``K`` (3, 3) with focal ``focal_ratio`` x the long side of ``hw = (H, W)`` and
    the principal point at the image centre."""
    h, w = float(hw[0]), float(hw[1])
    f = focal_ratio * max(h, w)
    return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])


def normalize_matches(
    pixels: np.ndarray,
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
    hw0: np.ndarray | None = None,
    hw1: np.ndarray | None = None,
) -> np.ndarray:
    """Matches in pixels (n, 4) to the network's coordinates (n, 4): ``K^{-1}`` when ``K0``/``K1``
    are given (the relative-pose setting), else ``[-1, 1]`` by the image sizes ``hw0``/``hw1``."""
    if K0 is not None and K1 is not None:
        return np.c_[pixels_to_camera(pixels[:, :2], K0), pixels_to_camera(pixels[:, 2:], K1)]
    if hw0 is None or hw1 is None:
        raise ValueError("normalize_matches needs K0 and K1, or hw0 and hw1")
    return np.c_[pixels_to_unit(pixels[:, :2], hw0), pixels_to_unit(pixels[:, 2:], hw1)]


def point_to_line_distance(xs: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Mean distance of each correspondence ``(n, 4)`` to its two epipolar lines under ``E``."""
    h0 = np.c_[xs[:, :2], np.ones(len(xs))]
    h1 = np.c_[xs[:, 2:], np.ones(len(xs))]
    l1 = h0 @ E.T
    l0 = h1 @ E
    alg = np.abs((h1 * l1).sum(1))
    d1 = alg / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = alg / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return 0.5 * (d0 + d1)


def epipolar_labels(
    pixels: np.ndarray, K0: np.ndarray, K1: np.ndarray, R: np.ndarray, t: np.ndarray, threshold_px: float
) -> np.ndarray:
    """Labels (n,) of pixel matches (n, 4) under a known pose: +1 when the mean
    point-to-epipolar-line distance (in pixels, ``F = K1^{-T} [t]ₓ R K0^{-1}``) is below
    ``threshold_px``, else −1."""
    if len(pixels) == 0:
        return np.zeros(0)
    f = np.linalg.inv(K1).T @ essential_from_pose(R, t) @ np.linalg.inv(K0)
    return np.where(point_to_line_distance(pixels, f) < threshold_px, 1.0, -1.0)


def _polymul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Row-wise product of polynomials ``(V, m)`` x ``(V, n)`` (coefficients highest first)."""
    out = np.zeros((p.shape[0], p.shape[1] + q.shape[1] - 1))
    for j in range(q.shape[1]):
        out[:, j : j + p.shape[1]] += p * q[:, j : j + 1]
    return out


def _line_foot(line: np.ndarray) -> np.ndarray:
    """The point of each line ``(V, 3)`` ``(λ, μ, ν)`` closest to the origin, homogeneous ``(V, 3)``."""
    lam, mu, nu = line[:, 0], line[:, 1], line[:, 2]
    return np.stack([-lam * nu, -mu * nu, lam**2 + mu**2], 1)


def correct_matches(F: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Optimal correction of point pairs onto ``x1ᵀ F x0 = 0`` (Hartley & Sturm), vectorised.

    The algorithm of ``cv2.correctMatches`` (Hartley & Zisserman, Algorithm 12.1: each pair is
    moved to the closest pair, in the sum of squared image distances, that satisfies the
    epipolar constraint), for all pairs at once. Written here because OpenCV solves point by
    point, most of the time to make a synthetic pair (docs/speed.md, "Kernels"). The roots of the
    degree-6 polynomial
    (H&Z Eq. 12.7) are the eigenvalues of its companion matrices, in one batched call.

    Args:
        F: (3, 3) fundamental (or, for normalised coordinates, essential) matrix.
        p0, p1: (V, 2) points in image 0 and 1.

    Returns:
        (V, 4) corrected ``(x0, y0, x1, y1)``.
    """
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    v = len(p0)
    if v == 0:
        return np.zeros((0, 4))
    F = np.asarray(F, np.float64)
    # move both points to the origin: F_i = T1^-T F T0^-1 with T = [[1, 0, -x], [0, 1, -y], [0, 0, 1]]
    t0 = np.tile(np.eye(3), (v, 1, 1))
    t1 = t0.copy()
    t0[:, :2, 2], t1[:, :2, 2] = p0, p1
    f = np.swapaxes(t1, 1, 2) @ F @ t0  # T^-1 of a translation is the opposite translation
    # epipoles of F_i: F's own null vectors moved by the translations (F_i x = 0 <=> F T0 x = 0),
    # scaled to e1² + e2² = 1
    u, _, vt = np.linalg.svd(F)
    e0 = np.c_[vt[-1, :2] - p0 * vt[-1, 2], np.full(v, vt[-1, 2])]
    e1 = np.c_[u[:2, -1] - p1 * u[2, -1], np.full(v, u[2, -1])]
    e0 = e0 / np.linalg.norm(e0[:, :2], axis=1, keepdims=True).clip(1e-300)
    e1 = e1 / np.linalg.norm(e1[:, :2], axis=1, keepdims=True).clip(1e-300)

    def rot(e: np.ndarray) -> np.ndarray:
        r = np.zeros((v, 3, 3))
        r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1] = e[:, 0], e[:, 1], -e[:, 1], e[:, 0]
        r[:, 2, 2] = 1.0
        return r

    r0, r1 = rot(e0), rot(e1)
    f = r1 @ f @ np.swapaxes(r0, 1, 2)
    fa, fb = e0[:, 2], e1[:, 2]  # f and f' of H&Z
    a, b, c, d = f[:, 1, 1], f[:, 1, 2], f[:, 2, 1], f[:, 2, 2]
    # g(t) = t ((a t + b)² + f'² (c t + d)²)² − (a d − b c) (1 + f² t²)² (a t + b)(c t + d)
    p1q = np.stack([a**2 + fb**2 * c**2, 2 * (a * b + fb**2 * c * d), b**2 + fb**2 * d**2], 1)
    first = np.c_[_polymul(p1q, p1q), np.zeros(v)]  # t · P², degree 5 (as a degree-6 row)
    q = np.stack([fa**4, np.zeros(v), 2 * fa**2, np.zeros(v), np.ones(v)], 1)
    second = _polymul(q, np.stack([a * c, a * d + b * c, b * d], 1)) * (a * d - b * c)[:, None]
    g = np.c_[np.zeros(v), first] - second
    # roots: eigenvalues of the companion matrices (leading coefficients floored, never 0)
    lead = g[:, 0]
    lead = np.where(np.abs(lead) < 1e-300, 1e-300, lead)
    comp = np.zeros((v, 6, 6))
    comp[:, 0, :] = -g[:, 1:] / lead[:, None]
    comp[:, np.arange(1, 6), np.arange(5)] = 1.0
    t = np.linalg.eigvals(comp).real  # the cost is evaluated at the real parts of all six

    def cost(t: np.ndarray) -> np.ndarray:
        num = (c[:, None] * t + d[:, None]) ** 2
        den = (a[:, None] * t + b[:, None]) ** 2 + fb[:, None] ** 2 * num
        return t**2 / (1 + fa[:, None] ** 2 * t**2) + num / np.maximum(den, 1e-300)

    s = cost(t)
    best = t[np.arange(v), s.argmin(1)]
    s_inf = 1.0 / np.maximum(fa**2, 1e-300) + c**2 / np.maximum(a**2 + fb**2 * c**2, 1e-300)
    at_inf = s_inf < s.min(1)
    # the lines through the epipoles at the optimal t, and their feet at the origin
    l0 = np.stack([best * fa, np.ones(v), -best], 1)
    l1 = np.stack([-fb * (c * best + d), a * best + b, c * best + d], 1)
    l0[at_inf] = np.stack([fa, np.zeros(v), -np.ones(v)], 1)[at_inf]
    l1[at_inf] = np.stack([-fb * c, a, c], 1)[at_inf]
    x0 = _line_foot(l0)
    x1 = _line_foot(l1)
    # back to the input frames: x = T^-1 Rᵀ x̂
    inv0, inv1 = t0.copy(), t1.copy()
    inv0[:, :2, 2], inv1[:, :2, 2] = p0, p1
    x0 = np.einsum("vij,vj->vi", inv0 @ np.swapaxes(r0, 1, 2), x0)
    x1 = np.einsum("vij,vj->vi", inv1 @ np.swapaxes(r1, 1, 2), x1)
    return np.c_[x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]]


def normalized_virtual_grid(E: np.ndarray, grid: int = 20) -> np.ndarray:
    """OANet's virtual matches ``(grid², 4)`` for the geometric loss: a grid over [-1, 1) in both
    images (normalised coordinates), moved onto ``E`` by :func:`correct_matches`."""
    step = 2.0 / grid
    u, v = np.meshgrid(np.arange(-1, 1, step), np.arange(-1, 1, step))
    pts = np.c_[u.ravel(), v.ravel()]
    return correct_matches(E, pts, pts)
