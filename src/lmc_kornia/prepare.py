"""``python -m lmc_kornia.prepare``: images → SIFT → nearest-neighbour matches → labels → HDF5 cache.

Sources (``source=...``):

- ``detrac``: UA-DETRAC sequence folders ``MVI_xxxxx/img00001.jpg ...`` under ``root`` and one XML
  per sequence (``MVI_xxxxx*.xml`` anywhere under ``annotations``, default ``root``); pairs of
  frames ``gap`` apart; labels of :func:`lmc_kornia.data.detrac.detrac_labels`.
- ``pairs``: a SuperGlue-style pairs file (``name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)``)
  and ``image_dir``; label +1 when the mean point-to-epipolar-line distance under the true
  pose is below ``label_threshold_px`` pixels, else −1.

Features are OpenCV SIFT (``num_features`` 2000, ``contrast_threshold`` 1e-5, as the
reference) matched by plain nearest neighbour (kornia ``DescriptorMatcher("nn")``, no ratio
test, as the reference), with the LMCNet-F features of :mod:`lmc_kornia.features`. The cache
(:mod:`lmc_kornia.data.cache`) is resumable: pairs already written are skipped, an
interrupted run loses nothing and leaves no half-written pair. ``workers`` processes compute
pairs in parallel; the main process writes them in order. Eigenpairs are not cached: the
model computes them on the fly.

Examples::

    python -m lmc_kornia.prepare source=detrac root=/data/DETRAC/Insight-MVT_Annotation_Train \\
        annotations=/data/DETRAC/DETRAC-Train-Annotations-XML output=/data/detrac_train.h5
    python -m lmc_kornia.prepare source=pairs pairs_file=pairs_with_gt.txt image_dir=. output=pairs.h5
"""

from __future__ import annotations

import logging
import multiprocessing as mp
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import hydra
import numpy as np
import torch
from kornia.feature import DescriptorMatcher
from omegaconf import DictConfig
from tqdm import tqdm

from lmc_kornia.data.cache import open_cache, write_pair
from lmc_kornia.data.detrac import detrac_labels, read_detrac_xml
from lmc_kornia.data.geometry import essential_from_pose
from lmc_kornia.data.oanet import point_to_line_distance
from lmc_kornia.features import features_for_matches, opencv_sift_attributes

log = logging.getLogger(__name__)


def _read_gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return img


def sift_nn(
    img0: np.ndarray, img1: np.ndarray, num_features: int, contrast_threshold: float
) -> dict[str, np.ndarray]:
    """OpenCV SIFT on both images and plain nearest-neighbour matches from image 0 to image 1."""
    sift = cv2.SIFT_create(nfeatures=num_features, contrastThreshold=contrast_threshold)  # type: ignore[attr-defined]
    kp0, d0 = sift.detectAndCompute(img0, None)
    kp1, d1 = sift.detectAndCompute(img1, None)
    if d0 is None or d1 is None or len(kp0) < 2 or len(kp1) < 2:
        return {"pixels": np.zeros((0, 4)), "image_feats": np.zeros((0, 134)), "geom_feats": np.zeros((0, 2))}
    _, idx = DescriptorMatcher("nn")(torch.from_numpy(d0), torch.from_numpy(d1))
    a0, a1 = opencv_sift_attributes(kp0, d0), opencv_sift_attributes(kp1, d1)
    i0, i1 = idx[:, 0], idx[:, 1]
    img_f, geo_f = features_for_matches(a0, a1, i0, i1)
    pixels = torch.cat([a0["xy"][i0], a1["xy"][i1]], 1)
    return {"pixels": pixels.numpy(), "image_feats": img_f.numpy(), "geom_feats": geo_f.numpy()}


def detrac_jobs(cfg: DictConfig) -> Iterator[dict[str, Any]]:
    """One job per frame pair ``gap`` apart, for every annotated sequence under ``cfg.root``."""
    root = Path(cfg.root)
    ann_root = Path(cfg.annotations or cfg.root)
    if not root.is_dir():
        raise FileNotFoundError(f"DETRAC root folder not found: {root}")
    seq_dirs = sorted({p.parent for p in root.rglob("img*.jpg")})
    xmls = sorted(ann_root.rglob("*.xml"))
    for seq_dir in seq_dirs:
        # MVI_20011/ pairs with MVI_20011.xml or MVI_20011_v3.xml; a folder holding one XML uses it
        local = sorted(seq_dir.glob("*.xml"))
        xml = next((x for x in xmls if x.stem == seq_dir.name or x.stem.startswith(seq_dir.name + "_")), None)
        xml = xml or (local[0] if len(local) == 1 else None)
        if xml is None:
            raise FileNotFoundError(f"no annotation XML for sequence folder {seq_dir} under {ann_root}")
        name = read_detrac_xml(xml).name
        if cfg.sequences and name not in set(cfg.sequences):
            continue
        frames = sorted(int(p.stem[3:]) for p in seq_dir.glob("img*.jpg"))
        have = set(frames)
        for f0 in frames:
            f1 = f0 + cfg.gap
            if f1 in have:
                yield {
                    "name": f"{name}_{f0:05d}_{f1:05d}",
                    "source": "detrac",
                    "xml": str(xml),
                    "img0": str(seq_dir / f"img{f0:05d}.jpg"),
                    "img1": str(seq_dir / f"img{f1:05d}.jpg"),
                    "frame0": f0,
                    "frame1": f1,
                }


def pairs_jobs(cfg: DictConfig) -> Iterator[dict[str, Any]]:
    """One job per line of a SuperGlue-style pairs file."""
    path = Path(cfg.pairs_file)
    if not path.is_file():
        raise FileNotFoundError(f"pairs file not found: {path}")
    image_dir = Path(cfg.image_dir or path.parent)
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 38:
            raise ValueError(
                f"{path}:{lineno}: expected 38 fields (name0 name1 rot0 rot1 K0[9] K1[9] T[16]), "
                f"got {len(parts)}"
            )
        try:
            vals = np.array(parts[4:], dtype=np.float64)
        except ValueError as err:
            raise ValueError(f"{path}:{lineno}: non-numeric calibration or pose ({err})") from err
        t01 = vals[18:].reshape(4, 4)
        yield {
            "name": f"{Path(parts[0]).stem}__{Path(parts[1]).stem}",
            "source": "pairs",
            "img0": str(image_dir / parts[0]),
            "img1": str(image_dir / parts[1]),
            "K0": vals[:9].reshape(3, 3),
            "K1": vals[9:18].reshape(3, 3),
            "R": t01[:3, :3],
            "t": t01[:3, 3],
        }


_SEQ_CACHE: dict[str, Any] = {}


def compute(job: dict[str, Any], cfg: dict[str, Any]) -> tuple[str, dict[str, np.ndarray]]:
    """Features, matches and labels of one job (runs in a worker process)."""
    img0, img1 = _read_gray(Path(job["img0"])), _read_gray(Path(job["img1"]))
    out = sift_nn(img0, img1, cfg["num_features"], cfg["contrast_threshold"])
    px = out["pixels"].astype(np.float64)
    data: dict[str, np.ndarray] = {**out, "hw0": np.array(img0.shape[:2]), "hw1": np.array(img1.shape[:2])}
    if job["source"] == "detrac":
        seq = _SEQ_CACHE.get(job["xml"]) or _SEQ_CACHE.setdefault(job["xml"], read_detrac_xml(job["xml"]))
        data["labels"] = detrac_labels(seq, job["frame0"], job["frame1"], px)
    else:
        k0, k1, r, t = job["K0"], job["K1"], job["R"], job["t"]
        f = np.linalg.inv(k1).T @ essential_from_pose(r, t) @ np.linalg.inv(k0)
        dist = point_to_line_distance(px, f) if len(px) else np.zeros(0)
        data["labels"] = np.where(dist < cfg["label_threshold_px"], 1.0, -1.0)
        data.update(K0=k0, K1=k1, R=r, t=t)
    return job["name"], data


def _compute_star(args: tuple[dict[str, Any], dict[str, Any]]) -> tuple[str, dict[str, np.ndarray]]:
    return compute(*args)


def prepare(cfg: DictConfig) -> dict[str, int]:
    """Run the preparation; returns ``{"written": ..., "skipped": ...}``."""
    if cfg.source not in ("detrac", "pairs"):
        raise ValueError(f"source must be 'detrac' or 'pairs', got {cfg.source!r}")
    if not cfg.output:
        raise ValueError("output=<path of the HDF5 cache> is required")
    jobs = list(detrac_jobs(cfg) if cfg.source == "detrac" else pairs_jobs(cfg))
    if cfg.max_pairs:
        jobs = jobs[: cfg.max_pairs]
    conf = {
        "num_features": cfg.num_features,
        "contrast_threshold": cfg.contrast_threshold,
        "label_threshold_px": cfg.label_threshold_px,
    }
    with open_cache(cfg.output, cfg.source) as f:
        done = set(f["pairs"])
        todo = [j for j in jobs if j["name"] not in done]
        skipped = len(jobs) - len(todo)
        args = [(j, conf) for j in todo]
        bar = tqdm(total=len(todo), desc=f"prepare {cfg.source}", disable=not cfg.progress)
        if cfg.workers > 0 and len(todo) > 1:
            with mp.get_context("spawn").Pool(cfg.workers) as pool:
                for name, data in pool.imap(_compute_star, args):
                    write_pair(f, name, data)
                    bar.update()
        else:
            for a in args:
                name, data = compute(*a)
                write_pair(f, name, data)
                bar.update()
        bar.close()
    log.info("prepared %d pairs into %s (%d already there)", len(todo), cfg.output, skipped)
    return {"written": len(todo), "skipped": skipped}


@hydra.main(version_base="1.3", config_path="conf", config_name="prepare")
def main(cfg: DictConfig) -> None:
    """Hydra entry point."""
    prepare(cfg)


if __name__ == "__main__":
    main()
