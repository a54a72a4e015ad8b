"""Synthetic two-view putative matches with exact ground truth: the embedded default data.

:func:`sample_pair` makes a pair from a seed (a fixed validation set, an endless reproducible
training stream; the DataModule is in :mod:`~lmc_kornia.data.datasets.synthetic_module`):
``static`` (planar depth layers, two random cameras, random and repeated-pattern outliers, ``K^{-1}``
coordinates with R, t and virtual matches) or ``dynamic`` (moving boxes before a static camera,
DETRAC's labels, image-size coordinates).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from lmc_kornia.twoview.geometry import correct_matches, essential_from_pose, pixels_to_camera, pixels_to_unit


@dataclass
class SyntheticConfig:
    """Parameters of the synthetic pair generator (all ranges are sampled uniformly per pair)."""

    mode: str = "static"
    n_range: tuple[int, int] = (500, 2000)
    outlier_ratio: tuple[float, float] = (0.7, 0.95)
    structured_fraction: float = 0.15
    noise_px: tuple[float, float] = (0.3, 1.5)
    image_hw: tuple[int, int] = (480, 640)
    focal: tuple[float, float] = (350.0, 900.0)
    rotation_deg: tuple[float, float] = (3.0, 25.0)
    baseline: tuple[float, float] = (0.3, 2.0)
    planes: tuple[int, int] = (2, 5)
    objects: tuple[int, int] = (2, 5)
    object_motion_px: tuple[float, float] = (8.0, 60.0)
    virtual_grid: int = 20
    #: make the virtual correspondences (static mode): the geometric loss's only input from the
    #: pair, and most of the time to make one
    virtual: bool = True
    features: bool = False

    def __post_init__(self) -> None:
        """Reject ranges the generator cannot honour (instead of silently changing them)."""

        def check_range(name: str, lo_min: float, hi_max: float = float("inf")) -> None:
            value = getattr(self, name)
            try:  # any sequence (a list, a tuple, OmegaConf's ListConfig), not a number or a string
                seq = () if isinstance(value, str) else tuple(value)
            except TypeError:
                seq = ()
            if len(seq) != 2 or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in seq):
                raise ValueError(f"synthetic {name} must be a pair [lo, hi] of numbers, got {value!r}")
            if not lo_min <= value[0] <= value[1] <= hi_max:
                bounds = f"{lo_min} <= lo <= hi" + (f" <= {hi_max}" if hi_max != float("inf") else "")
                raise ValueError(f"synthetic {name} must be [lo, hi] with {bounds}, got {list(value)}")

        if self.mode not in ("static", "dynamic"):
            raise ValueError(f"synthetic mode must be 'static' or 'dynamic', got {self.mode!r}")
        check_range("n_range", 1)
        check_range("outlier_ratio", 0.0, 1.0)
        check_range("noise_px", 0.0)
        check_range("focal", 1e-6)
        check_range("rotation_deg", 0.0, 180.0)
        check_range("baseline", 1e-6)
        check_range("planes", 0)
        check_range("objects", 1)
        check_range("object_motion_px", 0.0)
        if not 0.0 <= self.structured_fraction <= 1.0:
            raise ValueError(
                f"synthetic structured_fraction must be in [0, 1], got {self.structured_fraction}"
            )
        if self.virtual_grid < 3:
            raise ValueError(f"synthetic virtual_grid must be >= 3, got {self.virtual_grid}")


def _keypoints(rng: np.random.Generator, n: int, hw: tuple[int, int]) -> np.ndarray:
    """SIFT-like keypoint locations ``(n, 2)``: texture blobs plus a uniform part."""
    h, w = hw
    n_blob = int(0.7 * n)
    centres = rng.uniform([0, 0], [w, h], size=(int(rng.integers(10, 40)), 2))
    which = rng.integers(0, len(centres), n_blob)
    spread = rng.uniform(10, 60, size=len(centres))[which, None]
    blob = centres[which] + rng.normal(size=(n_blob, 2)) * spread
    uni = rng.uniform([0, 0], [w, h], size=(n - n_blob, 2))
    pts = np.concatenate([blob, uni])
    return np.clip(pts, 0, [w - 1, h - 1])


def _intrinsics(rng: np.random.Generator, cfg: SyntheticConfig) -> np.ndarray:
    h, w = cfg.image_hw
    f = rng.uniform(*cfg.focal)
    cx, cy = w / 2 + rng.uniform(-0.05, 0.05) * w, h / 2 + rng.uniform(-0.05, 0.05) * h
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])


def _rotation(rng: np.random.Generator, max_deg: tuple[float, float]) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(*max_deg))
    r, _ = cv2.Rodrigues(axis * angle)
    return r


def _depths(rng: np.random.Generator, pix: np.ndarray, K: np.ndarray, cfg: SyntheticConfig) -> np.ndarray:
    """Depth of each pixel ``(n,)`` in a scene of occluding tilted planes and clutter."""
    rays = np.c_[pix, np.ones(len(pix))] @ np.linalg.inv(K).T
    h, w = cfg.image_hw
    depth = np.full(len(pix), np.inf)
    n_planes = int(rng.integers(cfg.planes[0], cfg.planes[1] + 1))
    for i in range(n_planes + 1):
        normal = np.array([0, 0, -1.0]) + rng.normal(scale=0.4, size=3)
        normal /= np.linalg.norm(normal)
        d0 = rng.uniform(3, 8) if i else rng.uniform(10, 20)
        if i:
            x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
            half = rng.uniform(0.15, 0.5, size=2) * [w, h]
            inside = (np.abs(pix[:, 0] - x0) < half[0]) & (np.abs(pix[:, 1] - y0) < half[1])
        else:
            inside = np.ones(len(pix), dtype=bool)
        # plane n·X = -d0 through the point at depth d0 on the optical axis
        denom = rays @ normal
        z = np.where(np.abs(denom) > 1e-3, -d0 / denom, np.inf)
        z = np.where((z > 0.5) & inside, z, np.inf)
        depth = np.minimum(depth, z)
    clutter = rng.random(len(pix)) < 0.1
    depth[clutter] = rng.uniform(2, 15, size=int(clutter.sum()))
    depth[~np.isfinite(depth)] = rng.uniform(10, 20, size=int((~np.isfinite(depth)).sum()))
    return depth


def correct_to_epipolar(E: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Move point pairs ``(V, 2)`` x2 onto ``x1ᵀ E x0 = 0`` by optimal triangulation; ``(V, 4)``.

    :func:`lmc_kornia.twoview.geometry.correct_matches` (the Hartley-Sturm correction of
    ``cv2.correctMatches``, vectorised) with ``E`` as the fundamental matrix of normalised
    coordinates.
    """
    return correct_matches(E, p0, p1)


def virtual_correspondences(
    E: np.ndarray, hw: tuple[int, int], K0: np.ndarray, K1: np.ndarray, grid: int = 20
) -> np.ndarray:
    """Ground-truth virtual matches ``(grid², 4)`` in normalised coordinates.

    A ``grid x grid`` lattice of pixels in each image, normalised by ``K^{-1}``, then moved
    onto the true epipolar geometry (:func:`correct_to_epipolar`).
    """
    h, w = hw
    u, v = np.meshgrid(np.linspace(0, w - 1, grid), np.linspace(0, h - 1, grid))
    pix = np.c_[u.ravel(), v.ravel(), np.ones(grid * grid)]
    return correct_to_epipolar(E, pixels_to_camera(pix[:, :2], K0), pixels_to_camera(pix[:, :2], K1))


def _sample_static(rng: np.random.Generator, cfg: SyntheticConfig) -> dict[str, Any]:
    h, w = cfg.image_hw
    n = int(rng.integers(cfg.n_range[0], cfg.n_range[1] + 1))
    ratio = rng.uniform(*cfg.outlier_ratio)
    # at least 8 inliers where the pair has 8 matches (the 8-point geometry), never more than n
    n_in = min(n, max(min(8, n), round(n * (1 - ratio))))
    K0, K1 = _intrinsics(rng, cfg), _intrinsics(rng, cfg)
    for _ in range(20):
        R = _rotation(rng, cfg.rotation_deg)
        t = rng.normal(size=3)
        t = t / np.linalg.norm(t) * rng.uniform(*cfg.baseline)
        pix0 = _keypoints(rng, 4 * n_in, cfg.image_hw)
        z = _depths(rng, pix0, K0, cfg)
        X = (np.c_[pix0, np.ones(len(pix0))] @ np.linalg.inv(K0).T) * z[:, None]
        X1 = X @ R.T + t
        proj = X1 @ K1.T
        pix1 = proj[:, :2] / proj[:, 2:3]
        vis = (X1[:, 2] > 0.5) & (pix1[:, 0] >= 0) & (pix1[:, 0] < w) & (pix1[:, 1] >= 0) & (pix1[:, 1] < h)
        if vis.sum() >= n_in:
            break
    idx = np.flatnonzero(vis)[:n_in]
    n_in = len(idx)
    sigma = rng.uniform(*cfg.noise_px)
    in0 = pix0[idx] + rng.normal(scale=sigma, size=(n_in, 2))
    in1 = pix1[idx] + rng.normal(scale=sigma, size=(n_in, 2))
    n_out = max(0, n - n_in)
    n_struct = int(round(cfg.structured_fraction * n_out))
    out0 = _keypoints(rng, n_out, cfg.image_hw)
    out1 = _keypoints(rng, n_out, cfg.image_hw)
    if n_struct and vis.sum() > 0:
        # a repeated pattern: one visible patch matched to a copy shifted by a constant offset
        centre = pix0[rng.choice(np.flatnonzero(vis))]
        cand = np.flatnonzero(vis & (np.linalg.norm(pix0 - centre, axis=1) < 120))
        take = rng.choice(cand, size=min(n_struct, len(cand)), replace=len(cand) < n_struct)
        offset = rng.uniform(25, 120) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
        out0[: len(take)] = pix0[take] + rng.normal(scale=sigma, size=(len(take), 2))
        out1[: len(take)] = pix1[take] + offset + rng.normal(scale=sigma, size=(len(take), 2))
    p0 = np.concatenate([in0, out0])
    p1 = np.concatenate([in1, out1])
    labels = np.concatenate([np.ones(n_in), -np.ones(n_out)])
    # what a descriptor would see: true matches and repeated-pattern copies look alike
    look_alike = np.concatenate([np.ones(n_in, bool), np.arange(n_out) < (n_struct if vis.sum() else 0)])
    order = rng.permutation(len(p0))
    p0, p1, labels, look_alike = p0[order], p1[order], labels[order], look_alike[order]
    roll = float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
    x0, x1 = pixels_to_camera(p0, K0), pixels_to_camera(p1, K1)
    t_unit = t / np.linalg.norm(t)
    pair = {
        "xs": np.concatenate([x0, x1], 1).astype(np.float32),
        "labels": labels.astype(np.float32),
        "R": R.astype(np.float32),
        "t": t_unit.astype(np.float32),
        "K0": K0.astype(np.float32),
        "K1": K1.astype(np.float32),
        "hw": np.array(cfg.image_hw, dtype=np.float32),
        "pixels": np.concatenate([p0, p1], 1).astype(np.float32),
        **(_simulated_sift_features(rng, look_alike, roll, K1[0, 0] / K0[0, 0]) if cfg.features else {}),
    }
    if cfg.virtual:  # no random draw: the pair is the same either way
        virtual = virtual_correspondences(
            essential_from_pose(R, t_unit), cfg.image_hw, K0, K1, cfg.virtual_grid
        )
        pair["virtual"] = virtual.astype(np.float32)
    return pair


def _simulated_sift_features(
    rng: np.random.Generator, look_alike: np.ndarray, rotation_deg: float, scale: float
) -> dict[str, np.ndarray]:
    """LMCNet-F features of simulated SIFT attributes (the reference's layout: see
    :mod:`lmc_kornia.model.features`).

    Responses, sizes and orientations follow SIFT-like distributions; descriptors are
    non-negative 128-vectors of OpenCV's norm. True matches (and repeated-pattern copies)
    keep the descriptor up to noise, the size up to the zoom and the orientation up to the
    in-plane rotation; nearest-neighbour outliers get a merely similar descriptor.
    """
    from lmc_kornia.model.features import sift_correspondence_features

    n = len(look_alike)
    resp0 = np.abs(rng.normal(0.03, 0.02, n))
    resp1 = np.where(look_alike, resp0 * rng.lognormal(0, 0.2, n), np.abs(rng.normal(0.03, 0.02, n)))
    size0 = rng.lognormal(np.log(3.0), 0.6, n)
    size1 = np.where(look_alike, size0 * scale * rng.lognormal(0, 0.1, n), rng.lognormal(np.log(3.0), 0.6, n))
    ang0 = rng.uniform(0, 360, n)
    ang1 = np.where(look_alike, ang0 - rotation_deg + rng.normal(0, 5, n), rng.uniform(0, 360, n))
    d0 = rng.gamma(0.6, 1.0, (n, 128))
    mix = np.where(look_alike, rng.uniform(0.05, 0.3, n), rng.uniform(0.35, 0.8, n))[:, None]
    d1 = (1 - mix) * d0 + mix * rng.gamma(0.6, 1.0, (n, 128))
    d0 = 512.0 * d0 / np.linalg.norm(d0, axis=1, keepdims=True)
    d1 = 512.0 * d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    t = {
        k: torch.from_numpy(np.asarray(v, dtype=np.float32))
        for k, v in dict(
            r0=resp0, r1=resp1, s0=size0, s1=size1, a0=ang0, a1=np.mod(ang1, 360), d0=d0, d1=d1
        ).items()
    }
    img, geo = sift_correspondence_features(
        t["r0"], t["r1"], t["s0"], t["s1"], t["a0"], t["a1"], t["d0"], t["d1"]
    )
    return {"image_feats": img.numpy(), "geom_feats": geo.numpy()}


def _sample_dynamic(rng: np.random.Generator, cfg: SyntheticConfig) -> dict[str, Any]:
    h, w = cfg.image_hw
    n = int(rng.integers(cfg.n_range[0], cfg.n_range[1] + 1))
    ratio = rng.uniform(*cfg.outlier_ratio)
    n_true = min(n, max(min(8, n), round(n * (1 - ratio))))
    n_obj = int(rng.integers(cfg.objects[0], cfg.objects[1] + 1))
    boxes, motions = [], []
    for _ in range(n_obj):
        bw, bh = rng.uniform(0.08, 0.3) * w, rng.uniform(0.08, 0.3) * h
        x0, y0 = rng.uniform(0, w - bw), rng.uniform(0, h - bh)
        ang = rng.uniform(0, 2 * np.pi)
        d = rng.uniform(*cfg.object_motion_px) * np.array([np.cos(ang), np.sin(ang)])
        boxes.append((x0, y0, x0 + bw, y0 + bh))
        motions.append((d, rng.uniform(0.92, 1.08)))
    boxes_a = np.array(boxes)

    def owner(p: np.ndarray, bx: np.ndarray) -> np.ndarray:
        inside = (p[:, None, 0] >= bx[None, :, 0]) & (p[:, None, 0] <= bx[None, :, 2])
        inside &= (p[:, None, 1] >= bx[None, :, 1]) & (p[:, None, 1] <= bx[None, :, 3])
        return np.where(inside.any(1), inside.argmax(1), -1)

    boxes1 = np.array(
        [
            np.r_[
                (np.array(b[:2]) + np.array(b[2:])) / 2
                + m[0]
                - (np.array(b[2:]) - np.array(b[:2])) * m[1] / 2,
                (np.array(b[:2]) + np.array(b[2:])) / 2
                + m[0]
                + (np.array(b[2:]) - np.array(b[:2])) * m[1] / 2,
            ]
            for b, m in zip(boxes, motions, strict=True)
        ]
    )
    sigma = rng.uniform(*cfg.noise_px)
    pts = _keypoints(rng, 3 * n_true, cfg.image_hw)
    own = owner(pts, boxes_a)
    # a third of the true matches on the background at least, the rest on objects
    obj_idx = np.flatnonzero(own >= 0)
    bg_idx = np.flatnonzero(own < 0)
    n_obj_pts = min(len(obj_idx), int(0.6 * n_true))
    take = np.r_[rng.permutation(obj_idx)[:n_obj_pts], rng.permutation(bg_idx)[: n_true - n_obj_pts]].astype(
        int
    )
    p0 = pts[take]
    o = own[take]
    p1 = p0.copy()
    for k, (d, s) in enumerate(motions):
        sel = o == k
        c = (boxes_a[k, :2] + boxes_a[k, 2:]) / 2
        p1[sel] = (p0[sel] - c) * s + c + d
    p0 = p0 + rng.normal(scale=sigma, size=p0.shape)
    p1 = p1 + rng.normal(scale=sigma, size=p1.shape)
    lab_true = np.where(o >= 0, 1.0, 0.0)
    n_out = max(0, n - len(p0))
    q0, q1 = _keypoints(rng, n_out, cfg.image_hw), _keypoints(rng, n_out, cfg.image_hw)
    o0, o1 = owner(q0, boxes_a), owner(q1, boxes1)
    lab_out = np.where((o0 < 0) & (o1 < 0), 0.0, -1.0)
    P0, P1 = np.concatenate([p0, q0]), np.concatenate([p1, q1])
    labels = np.concatenate([lab_true, lab_out])
    order = rng.permutation(len(P0))
    P0, P1, labels = P0[order], P1[order], labels[order]
    P0 = np.clip(P0, 0, [w - 1, h - 1])
    P1 = np.clip(P1, 0, [w - 1, h - 1])
    return {
        "xs": np.concatenate([pixels_to_unit(P0, (h, w)), pixels_to_unit(P1, (h, w))], 1).astype(np.float32),
        "labels": labels.astype(np.float32),
        "hw": np.array(cfg.image_hw, dtype=np.float32),
        "boxes0": boxes_a.astype(np.float32),
        "pixels": np.concatenate([P0, P1], 1).astype(np.float32),
    }


def sample_pair(seed: int | np.random.Generator, cfg: SyntheticConfig | None = None) -> dict[str, Any]:
    """One synthetic pair, deterministic from ``seed`` (see the module docstring).

    Returns:
        dict with ``xs`` (N, 4) float32 normalised, ``labels`` (N,) in {+1, −1, 0},
        ``pixels`` (N, 4), ``hw`` (2,) as (H, W); static mode adds ``R`` (3, 3), ``t`` (3,)
        unit, ``K0``, ``K1`` (3, 3) and (unless ``cfg.virtual`` is false) ``virtual`` (grid², 4).
    """
    cfg = cfg or SyntheticConfig()
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if cfg.mode == "static":
        return _sample_static(rng, cfg)
    if cfg.mode == "dynamic":
        return _sample_dynamic(rng, cfg)
    raise ValueError(f"SyntheticConfig.mode must be 'static' or 'dynamic', got {cfg.mode!r}")
