"""Real posed multi-view scenes as training pairs: ``python -m lmc_kornia.prepare source=scenes``.

A scene is a folder with ``images/`` and ``cameras.json`` = ``{image: {"K": 3x3, "T_cw": 4x4}}``
(world-to-camera, OpenCV axes). Candidate pairs are matched as a user's images are (SIFT + nearest
neighbour; ``features=disk_lightglue``: DISK + LightGlue, its ``match_scores`` stored), labelled by
the ground-truth epipolar geometry (+1 below ``label_threshold_px``) and kept by
:class:`PairSelection` (rotation range, inlier count and share, parallax; data/README.md).
``augment``: each image zoomed, toned and JPEG-compressed before detection, ``K`` adjusted
(:mod:`lmc_kornia.data.datasets.looks`).
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lmc_kornia.data.datasets.looks import ImageLooks
from lmc_kornia.twoview.features import detect
from lmc_kornia.twoview.geometry import epipolar_labels, pixels_to_camera
from lmc_kornia.twoview.io import read_gray
from lmc_kornia.twoview.matching import match_features, putatives


@dataclass
class Scene:
    """Posed images of one scene.

    Attributes:
        name: the scene's name (pair names start with it).
        image_dir: folder the image names are relative to.
        images: image names, in a fixed order.
        K: name → (3, 3) pinhole intrinsics of the image as stored.
        T_cw: name → (4, 4) world-to-camera pose (OpenCV axes).
        dist: name → OpenCV distortion coefficients of the keypoints (empty: undistorted images).
        points: name → ids of the 3-D points the image sees (COLMAP models; for covisibility).
    """

    name: str
    image_dir: Path
    images: list[str]
    K: dict[str, np.ndarray]
    T_cw: dict[str, np.ndarray]
    dist: dict[str, np.ndarray] = field(default_factory=dict)
    points: dict[str, np.ndarray] = field(default_factory=dict)


def _check_camera(scene: str, image: str, K: np.ndarray, T: np.ndarray) -> None:
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(
            f"scene {scene}: image {image}: K must be a finite 3x3 with fx, fy > 0, got {K.tolist()}"
        )
    if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"scene {scene}: image {image}: T_cw must be a finite 4x4 with last row 0 0 0 1")
    r = T[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
        raise ValueError(f"scene {scene}: image {image}: T_cw[:3, :3] is not a rotation")


def read_scene(path: str | Path) -> Scene:
    """A scene folder of the ``train_scenes`` layout (see the module docstring).

    Raises:
        FileNotFoundError: no ``cameras.json`` or a listed image missing.
        ValueError: a malformed camera (naming the scene and the image).
    """
    root = Path(path)
    cam_file = root / "cameras.json"
    if not cam_file.is_file():
        raise FileNotFoundError(f"scene {root}: no cameras.json")
    try:
        cams = json.loads(cam_file.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{cam_file}: not valid JSON ({err})") from err
    if not isinstance(cams, dict) or not cams:
        raise ValueError(f"{cam_file}: expected {{image: {{'K': 3x3, 'T_cw': 4x4}}}} with at least one image")
    image_dir = root / "images"
    K, T = {}, {}
    for name in sorted(cams):
        cam = cams[name]
        if not isinstance(cam, dict) or "K" not in cam or "T_cw" not in cam:
            raise ValueError(f"{cam_file}: image {name}: needs 'K' and 'T_cw'")
        K[name] = np.asarray(cam["K"], dtype=np.float64)
        T[name] = np.asarray(cam["T_cw"], dtype=np.float64)
        _check_camera(root.name, name, K[name], T[name])
        if not (image_dir / name).is_file():
            raise FileNotFoundError(
                f"scene {root.name}: image {image_dir / name} listed in cameras.json is missing"
            )
    return Scene(root.name, image_dir, sorted(cams), K, T)


def find_scenes(root: str | Path) -> list[Path]:
    """Scene folders under ``root``: ``root`` itself if it has ``cameras.json``, else its
    subfolders that do."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"scenes root folder not found: {root}")
    if (root / "cameras.json").is_file():
        return [root]
    found = sorted(p for p in root.iterdir() if (p / "cameras.json").is_file())
    if not found:
        raise FileNotFoundError(f"{root}: no scene folders (subfolders with cameras.json)")
    return found


def relative_pose(T0: np.ndarray, T1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R``, ``t`` of ``X_1 = R X_0 + t`` from two world-to-camera poses (4, 4)."""
    T01 = T1 @ np.linalg.inv(T0)
    return T01[:3, :3], T01[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def triangulation_angles_deg(pixels: np.ndarray, K0: np.ndarray, K1: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angle between the two viewing rays of each match ``(n, 4)`` in degrees (its parallax).

    For a correct match the rays meet at the 3-D point, so this is its triangulation angle.
    """
    if len(pixels) == 0:
        return np.zeros(0)
    r0 = np.c_[pixels_to_camera(pixels[:, :2], K0), np.ones(len(pixels))] @ R.T  # in camera 1's axes
    r1 = np.c_[pixels_to_camera(pixels[:, 2:], K1), np.ones(len(pixels))]
    cos = (r0 * r1).sum(1) / (np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@dataclass
class PairSelection:
    """Which pairs of a scene are kept (see the module docstring for each rule)."""

    rotation_deg: tuple[float, float] = (0.0, 60.0)
    max_candidates: int = 300
    min_inliers: int = 20
    min_inlier_ratio: float = 0.05
    min_tri_angle_deg: float = 1.0
    #: COLMAP models: shared 3-D points over the smaller image's count, within this range
    overlap: tuple[float, float] = (0.1, 1.0)
    seed: int = 0

    def __post_init__(self) -> None:
        lo, hi = self.rotation_deg
        if not 0 <= lo <= hi <= 180:
            raise ValueError(
                f"rotation_deg must be [lo, hi] with 0 <= lo <= hi <= 180, got {list(self.rotation_deg)}"
            )
        if not 0 <= self.overlap[0] <= self.overlap[1] <= 1:
            raise ValueError(f"overlap must be [lo, hi] within [0, 1], got {list(self.overlap)}")
        if self.max_candidates < 1 or self.min_inliers < 0 or not 0 <= self.min_inlier_ratio <= 1:
            raise ValueError("max_candidates must be >= 1, min_inliers >= 0, min_inlier_ratio in [0, 1]")

    def verdict(self, labels: np.ndarray, tri_angles: np.ndarray) -> str | None:
        """None when a matched pair is kept, else why not."""
        inl = labels > 0
        n_in = int(inl.sum())
        if n_in < max(self.min_inliers, 1):
            return f"{n_in} labelled inliers < {self.min_inliers}"
        ratio = n_in / len(labels)
        if ratio < self.min_inlier_ratio:
            return f"inlier share {ratio:.3f} < {self.min_inlier_ratio}"
        tri = float(np.median(tri_angles[inl]))
        if tri < self.min_tri_angle_deg:
            return f"median triangulation angle {tri:.2f} deg < {self.min_tri_angle_deg}"
        return None


def covisibility(scene: Scene, a: str, b: str) -> float:
    """Shared 3-D points of two images over the smaller one's count (0 without points)."""
    pa, pb = scene.points.get(a), scene.points.get(b)
    if pa is None or pb is None or min(len(pa), len(pb)) == 0:
        return 0.0
    return len(np.intersect1d(pa, pb)) / min(len(pa), len(pb))


def candidate_pairs(scene: Scene, sel: PairSelection) -> list[tuple[str, str]]:
    """Image pairs within the rotation range (and the covisibility range, where the scene has
    3-D points), at most ``sel.max_candidates``, a seeded random sample, in a fixed order."""
    out = []
    lo, hi = sel.rotation_deg
    for i, a in enumerate(scene.images):
        for b in scene.images[i + 1 :]:
            ang = rotation_angle_deg(relative_pose(scene.T_cw[a], scene.T_cw[b])[0])
            if not lo <= ang <= hi:
                continue
            if scene.points and not sel.overlap[0] <= covisibility(scene, a, b) <= sel.overlap[1]:
                continue
            out.append((a, b))
    if len(out) > sel.max_candidates:
        rng = np.random.default_rng([sel.seed, *scene.name.encode()])
        out = [out[k] for k in sorted(rng.choice(len(out), sel.max_candidates, replace=False))]
    return out


def pair_name(scene: str, a: str, b: str) -> str:
    """The cache name of a pair: unique within a cache (``/`` of sub-folders becomes ``|``)."""
    return "__".join(s.replace("/", "|") for s in (scene, a, b))


_FEATURES: OrderedDict[tuple, tuple[dict[str, torch.Tensor], np.ndarray]] = OrderedDict()
_FEATURES_MAX = 160


def _features(
    path: Path, dist: np.ndarray | None, K: np.ndarray, conf: dict[str, Any], look: tuple | None = None
) -> tuple[dict[str, torch.Tensor], np.ndarray, np.ndarray, str]:
    """Keypoints, size ``(H, W)``, ``K`` and change of one image, cached per process; undistorted
    onto ``K`` with distortion coefficients; ``look``: ``(ImageLooks, key)`` changes it first."""
    names = ("detector", "num_features", "contrast_threshold", "weights", "resize_max")
    key = (str(path), *(conf.get(k) for k in names), look)
    if key in _FEATURES:
        _FEATURES.move_to_end(key)
        return _FEATURES[key]
    kw = {k: conf[k] for k in names if k in conf}
    img = read_gray(path)
    how = ""
    if look is not None:
        img, K, how = look[0].apply(img, K, look[1])
    attr = detect(img, **kw)
    if dist is not None and len(dist) and len(attr["xy"]):
        import cv2

        xy = cv2.undistortPoints(attr["xy"].numpy().reshape(-1, 1, 2).astype(np.float64), K, dist, P=K)
        attr["xy"] = torch.from_numpy(xy.reshape(-1, 2)).float()
    _FEATURES[key] = (attr, np.array(img.shape[:2]), K, how)
    if len(_FEATURES) > _FEATURES_MAX:
        _FEATURES.popitem(last=False)
    return _FEATURES[key]


def match_pair(
    scene: Scene,
    a: str,
    b: str,
    conf: dict[str, Any],
    sel: PairSelection,
    label_threshold_px: float,
    looks: ImageLooks | None = None,
) -> tuple[dict[str, Any] | None, str | None]:
    """The cache record of one candidate pair, or None and why it is not kept; ``looks``: images
    changed first (``look0``/``look1`` say how, ``K0``/``K1`` are theirs)."""
    lk = {n: None if looks is None else (looks, f"{scene.name}/{n}") for n in (a, b)}
    f0, hw0, K0, how0 = _features(scene.image_dir / a, scene.dist.get(a), scene.K[a], conf, lk[a])
    f1, hw1, K1, how1 = _features(scene.image_dir / b, scene.dist.get(b), scene.K[b], conf, lk[b])
    put = putatives(f0, f1, match_features(f0, f1, hw0, hw1, conf))
    R, t = relative_pose(scene.T_cw[a], scene.T_cw[b])
    px = put["pixels"].astype(np.float64)
    if len(px) == 0:
        return None, "no putative matches"
    labels = epipolar_labels(px, K0, K1, R, t, label_threshold_px)
    why = sel.verdict(labels, triangulation_angles_deg(px, K0, K1, R))
    if why is not None:
        return None, why
    out = {**put, "hw0": hw0, "hw1": hw1, "labels": labels, "K0": K0, "K1": K1, "R": R, "t": t}
    if looks is not None:
        out.update(look0=how0 or "none", look1=how1 or "none")
    return out, None


def _tuples(fields: dict[str, Any]) -> dict[str, Any]:
    """Config lists as tuples (dataclass fields of ranges)."""
    return {k: tuple(v) if isinstance(v, list | tuple) else v for k, v in dict(fields).items()}


class ScenesSource:
    """``prepare source=scenes``: posed scene folders (see the module docstring).

    Args:
        root: a scene folder or a folder of them.
        scenes: only these scene names (None: all); exclude_scenes: leave these out (e.g. the
            validation scenes of a training cache).
        selection: :class:`PairSelection` fields.
        label_threshold_px: epipolar label threshold.
        chunk: candidate pairs per job (jobs of one scene share its images' keypoints).
        augment: :class:`~lmc_kornia.data.datasets.looks.ImageLooks` fields: change each image
            (zoom/crop with ``K``, tones, JPEG) before detection; None: the images as stored.
    """

    name = "scenes"
    normalization = "intrinsics"

    def __init__(
        self,
        root: str,
        scenes: Sequence[str] | None = None,
        exclude_scenes: Sequence[str] | None = None,
        selection: dict[str, Any] | None = None,
        label_threshold_px: float = 5.0,
        chunk: int = 16,
        augment: dict[str, Any] | None = None,
    ) -> None:
        if root is None:
            raise ValueError("source=scenes needs root=<a scene folder or a folder of scene folders>")
        self.root = Path(root)
        self.scenes = list(scenes) if scenes else None
        self.exclude = set(exclude_scenes or ())
        self.selection = PairSelection(**_tuples(selection or {}))
        self.label_threshold_px = float(label_threshold_px)
        self.chunk = int(chunk)
        if augment is not None and not hasattr(augment, "keys"):
            raise ValueError(
                f"augment must be a mapping of ImageLooks fields (e.g. {{prob: 0.5}}), got {augment!r}"
            )
        self.looks = None if augment is None else ImageLooks(**_tuples(augment))

    def settings(self) -> dict[str, Any]:
        """What decides the cache's content (stored in it; a resume with other settings is refused)."""
        out = {"selection": asdict(self.selection), "label_threshold_px": self.label_threshold_px}
        if self.looks is not None:  # absent without it, so caches written before it still resume
            out["augment"] = asdict(self.looks)
        return out

    def load_scenes(self) -> list[Scene]:
        scenes = [read_scene(p) for p in find_scenes(self.root)]
        names = {s.name for s in scenes}
        unknown = sorted(set(self.scenes or ()) - names) + sorted(self.exclude - names)
        if unknown:
            raise ValueError(f"unknown scenes {unknown} under {self.root}; known: {sorted(names)}")
        return [
            s for s in scenes if (self.scenes is None or s.name in self.scenes) and s.name not in self.exclude
        ]

    def jobs(self) -> Iterator[dict[str, Any]]:
        """Chunks of candidate pairs, scene by scene; ``names`` are the pairs each job decides."""
        for scene in self.load_scenes():
            pairs = candidate_pairs(scene, self.selection)
            for s in range(0, len(pairs), self.chunk):
                part = pairs[s : s + self.chunk]
                yield {"scene": scene, "pairs": part, "names": [pair_name(scene.name, a, b) for a, b in part]}

    def compute(
        self, job: dict[str, Any], conf: dict[str, Any]
    ) -> list[tuple[str, dict[str, Any] | None, str | None]]:
        """``(name, record or None, why not)`` for every pair of the job (in a worker process)."""
        out = []
        for name, (a, b) in zip(job["names"], job["pairs"], strict=True):
            scene = job["scene"]
            data, why = match_pair(scene, a, b, conf, self.selection, self.label_threshold_px, self.looks)
            if data is not None:
                data.update(
                    scene=scene.name, image0=str(scene.image_dir / a), image1=str(scene.image_dir / b)
                )
            out.append((name, data, why))
        return out
