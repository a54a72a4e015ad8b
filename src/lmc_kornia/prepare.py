"""``python -m lmc_kornia.prepare``: images → SIFT → nearest-neighbour matches → labels → HDF5 cache.

Sources (``source=...``):

- ``detrac``: UA-DETRAC sequence folders ``MVI_xxxxx/img00001.jpg ...`` under ``root`` and one XML
  per sequence (``MVI_xxxxx*.xml`` anywhere under ``annotations``, default ``root``); pairs of
  frames ``gap`` apart; labels of :func:`lmc_kornia.data.detrac.detrac_labels`.
- ``pairs``: a SuperGlue-style pairs file (``name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)``)
  and ``image_dir``; label +1 when the mean point-to-epipolar-line distance under the true
  pose is below ``label_threshold_px`` pixels, else −1.
- ``warps``: real photographs (``images=[<glob>, ...]``) warped by known motions,
  ``pairs_per_image`` pairs each (:mod:`lmc_kornia.data.warps`): ``warp_mode=static`` (a
  homography, the pose setting, K stored) or ``dynamic`` (moving objects, labels {+1, −1, 0}).
- ``oanet_raw``: the raw OANet releases (``root=raw_data/yfcc100m``, ``split``, ``sequences``):
  images, ``calibration/*.h5`` (K, R, T) and visibility lists, the test pair lists
  (:func:`oanet_raw_jobs`); written as a ``pairs`` cache (K, R, t), LMCNet-F features included.
- ``davis``: DAVIS 2016 (``root`` with ``JPEGImages/480p/<seq>`` and ``Annotations/480p/<seq>``),
  frames ``gap`` apart; labels from the foreground masks (:func:`davis_labels`).

Features are OpenCV SIFT (``num_features`` 2000, ``contrast_threshold`` 1e-5, as the
reference; ``detector=kornia_sift`` for kornia's) matched by plain nearest neighbour (kornia
``match_nn``, no ratio test, as the reference), with the LMCNet-F features of
:mod:`lmc_kornia.features`. The cache (:mod:`lmc_kornia.data.cache`) is resumable: pairs
already written are skipped; a run interrupted (Ctrl-C) or terminated (SIGTERM: ``kill``,
``timeout``, a scheduler's preemption) at any moment, or killed (SIGKILL) between pairs, loses
nothing and leaves no half-written pair (see the cache module for a SIGKILL during a write).
``workers`` processes compute pairs in parallel; the main process writes them in order.
Eigenpairs are computed on the fly by the model unless ``cache_eigs={k_e: 128}`` (any
:func:`lmc_kornia.graph.laplacian_eigs` arguments) stores them with each pair.

Examples::

    python -m lmc_kornia.prepare source=detrac root=/data/DETRAC/Insight-MVT_Annotation_Train \\
        annotations=/data/DETRAC/DETRAC-Train-Annotations-XML output=/data/detrac_train.h5
    python -m lmc_kornia.prepare source=pairs pairs_file=pairs_with_gt.txt image_dir=. output=pairs.h5
    python -m lmc_kornia.prepare source=warps 'images=[photos/*.jpg]' pairs_per_image=20 \
        warp_mode=static output=warps_static.h5 workers=2
"""

from __future__ import annotations

import contextlib
import glob
import logging
import multiprocessing as mp
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from lmc_kornia.data.cache import open_cache, write_pair
from lmc_kornia.data.detrac import detrac_labels, read_detrac_xml
from lmc_kornia.data.geometry import epipolar_labels, normalize_matches
from lmc_kornia.data.warps import (
    dynamic_labels,
    dynamic_warp_pair,
    intrinsics_for,
    load_photo,
    owner_at,
    static_labels,
    static_warp_pair,
)
from lmc_kornia.graph import laplacian_eigs
from lmc_kornia.matching import DETECTORS, detect_and_match, read_gray
from lmc_kornia.runtime import tune_malloc

log = logging.getLogger(__name__)

SOURCES = ("detrac", "pairs", "warps", "davis", "oanet_raw")


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM while :func:`prepare` writes its cache.

    A ``BaseException``, as ``KeyboardInterrupt``: library code that catches ``Exception``
    must not swallow it.
    """


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """SIGTERM (``kill``, ``timeout``, a scheduler's preemption) raised as :class:`Terminated`.

    Python's default action on SIGTERM ends the process at once, in the middle of an HDF5 write
    if it comes during one, and an HDF5 file appended in place can then be left unreadable, every
    pair in it lost. As an exception it unwinds like Ctrl-C: a pair being written stays a
    ``.partial`` group, dropped on the next open, and the file is closed consistently. A second
    SIGTERM during that unwinding is ignored. Only in the main thread (the only one that can
    set signal handlers); elsewhere SIGTERM keeps its previous handling.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        _TERMINATED.set()
        raise Terminated(f"terminated by signal {signum}")

    _TERMINATED.clear()
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


# set by the SIGTERM handler: prepare checks it after every pair, should the exception have been
# lost (raised inside a finaliser, e.g. of an h5py object being collected, Python only prints it)
_TERMINATED = threading.Event()


def _raise_if_terminated() -> None:
    if _TERMINATED.is_set():
        raise Terminated("terminated by SIGTERM")


def _write(f: Any, name: str, data: dict[str, np.ndarray]) -> None:
    write_pair(f, name, data)
    _raise_if_terminated()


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


def _oanet_calibration(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``K`` (principal point relative to the image centre), ``R``, ``T`` of one calibration file."""
    import h5py

    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    with h5py.File(path, "r") as f:
        for key in ("K", "R", "T"):
            if key not in f:
                raise KeyError(f"{path}: missing dataset {key!r} (expected K, R, T, imsize)")
        k, r, t = (np.asarray(f[key], np.float64) for key in ("K", "R", "T"))
        return k, r, t.reshape(3)


def oanet_raw_jobs(cfg: DictConfig) -> Iterator[dict[str, Any]]:
    """The raw OANet releases: ``root/<seq>/<split>/{images,calibration,visibility}.txt``.

    Pairs: the test list ``root/pairs/<seq>-te-<n>-pairs.pkl`` (index pairs) for ``split=test``
    when present, else every pair whose visibility (``visibility.txt`` lists one text file per
    image: its row of the co-visibility matrix) exceeds ``vis_threshold``, at most
    ``pairs_per_sequence`` per sequence (a seeded random subset). Relative pose from the
    world-to-camera ``R``, ``T``: ``R_01 = R_1 R_0^T``, ``t_01 = T_1 − R_01 T_0``.
    """
    import pickle

    root = Path(cfg.root)
    if not root.is_dir():
        raise FileNotFoundError(f"raw OANet root not found: {root}")
    seqs = cfg.sequences or sorted(p.name for p in root.iterdir() if (p / cfg.split / "images.txt").is_file())
    if not seqs:
        raise FileNotFoundError(f"{root}: no <seq>/{cfg.split}/images.txt")
    for seq in seqs:
        d = root / seq / cfg.split
        lists = {}
        for name in ("images", "calibration", "visibility"):
            path = d / f"{name}.txt"
            if not path.is_file():
                raise FileNotFoundError(f"raw OANet sequence {seq}: missing {path}")
            lists[name] = [line.strip() for line in path.read_text().splitlines() if line.strip()]
        n = len(lists["images"])
        if len(lists["calibration"]) != n or len(lists["visibility"]) != n:
            raise ValueError(
                f"{d}: images.txt ({n}), calibration.txt ({len(lists['calibration'])}) and "
                f"visibility.txt ({len(lists['visibility'])}) must list one entry per image"
            )
        test_list = sorted((root / "pairs").glob(f"{seq}-te-*-pairs.pkl")) if cfg.split == "test" else []
        if test_list:
            with open(test_list[0], "rb") as fh:
                pairs = [(int(i), int(j)) for i, j in pickle.load(fh)]
        else:
            vis = np.stack([np.loadtxt(d / v, ndmin=1) for v in lists["visibility"]])
            if vis.shape != (n, n):
                raise ValueError(f"{d}: visibility rows form a {vis.shape} matrix, expected ({n}, {n})")
            ii, jj = np.nonzero(np.triu(vis > cfg.vis_threshold, 1))
            pairs = list(zip(ii.tolist(), jj.tolist(), strict=True))
            if cfg.pairs_per_sequence and len(pairs) > cfg.pairs_per_sequence:
                rng = np.random.default_rng(cfg.seed)
                pick = rng.choice(len(pairs), cfg.pairs_per_sequence, replace=False)
                pairs = [pairs[k] for k in sorted(pick)]
        for i, j in pairs:
            k0, r0, t0 = _oanet_calibration(d / lists["calibration"][i])
            k1, r1, t1 = _oanet_calibration(d / lists["calibration"][j])
            r01 = r1 @ r0.T
            yield {
                "name": f"{seq}_{i:05d}_{j:05d}",
                "source": "oanet_raw",
                "img0": str(d / lists["images"][i]),
                "img1": str(d / lists["images"][j]),
                "K0": k0,
                "K1": k1,
                "R": r01,
                "t": t1 - r01 @ t0,
            }


def davis_jobs(cfg: DictConfig) -> Iterator[dict[str, Any]]:
    """DAVIS 2016: frames ``gap`` apart of ``JPEGImages/<res>/<seq>/`` with the masks of
    ``Annotations/<res>/<seq>/`` (``res`` 480p, or the first resolution folder found)."""
    root = Path(cfg.root)
    if not (root / "JPEGImages").is_dir() or not (root / "Annotations").is_dir():
        raise FileNotFoundError(f"DAVIS root must hold JPEGImages/ and Annotations/: {root}")
    res = (
        "480p"
        if (root / "JPEGImages" / "480p").is_dir()
        else sorted(p.name for p in (root / "JPEGImages").iterdir())[0]
    )
    for seq_dir in sorted(p for p in (root / "JPEGImages" / res).iterdir() if p.is_dir()):
        if cfg.sequences and seq_dir.name not in set(cfg.sequences):
            continue
        frames = sorted(seq_dir.glob("*.jpg"))
        for f0, f1 in zip(frames, frames[cfg.gap :], strict=False):
            m0 = root / "Annotations" / res / seq_dir.name / f"{f0.stem}.png"
            m1 = root / "Annotations" / res / seq_dir.name / f"{f1.stem}.png"
            for m in (m0, m1):
                if not m.is_file():
                    raise FileNotFoundError(f"DAVIS mask not found: {m}")
            yield {
                "name": f"{seq_dir.name}_{f0.stem}_{f1.stem}",
                "source": "davis",
                "img0": str(f0),
                "img1": str(f1),
                "mask0": str(m0),
                "mask1": str(m1),
            }


def davis_labels(pixels: np.ndarray, mask0: np.ndarray, mask1: np.ndarray) -> np.ndarray:
    """Foreground labels as the paper's dynamic rule: both ends on the (moving) foreground +1,
    foreground to background −1, background to background 0 (ignored)."""
    if len(pixels) == 0:
        return np.zeros(0)

    a = owner_at(pixels[:, :2], (mask0 > 127)[None]) == 0
    b = owner_at(pixels[:, 2:], (mask1 > 127)[None]) == 0
    return np.where(a & b, 1.0, np.where(a | b, -1.0, 0.0))


def warps_jobs(cfg: DictConfig) -> Iterator[dict[str, Any]]:
    """``pairs_per_image`` jobs per photograph matched by ``images`` (glob patterns)."""
    paths: list[str] = []
    for pattern in cfg.images or []:
        hits = sorted(glob.glob(str(pattern), recursive=True))
        if not hits:
            raise FileNotFoundError(f"images: pattern {pattern!r} matches no file")
        paths += hits
    if not paths:
        raise ValueError("source=warps needs images=[<glob>, ...] (photographs to warp)")
    if cfg.warp_mode not in ("static", "dynamic"):
        raise ValueError(f"warp_mode must be 'static' or 'dynamic', got {cfg.warp_mode!r}")
    for i, path in enumerate(paths):
        for k in range(cfg.pairs_per_image):
            seed = int(cfg.seed) * 1_000_003 + i * 1009 + k
            other = paths[
                (i + 1 + int(np.random.default_rng(seed).integers(max(len(paths) - 1, 1)))) % len(paths)
            ]
            stem = Path(path).parent.name + "_" + Path(path).stem
            yield {
                "name": f"{stem}_{k:03d}",
                "source": "warps",
                "img0": path,
                "other": other,
                "seed": seed,
            }


def _warp_pair(job: dict[str, Any], cfg: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    rng = np.random.default_rng(job["seed"])
    img = load_photo(job["img0"])
    if cfg["warp_mode"] == "static":
        img0, img1, info = static_warp_pair(rng, img, cfg["warp_strength"])
    else:
        img0, img1, info = dynamic_warp_pair(rng, img, load_photo(job["other"]))
    info["K"] = intrinsics_for(rng, img.shape[:2])
    return img0, img1, info


_SEQ_CACHE: dict[str, Any] = {}


def compute(job: dict[str, Any], cfg: dict[str, Any]) -> tuple[str, dict[str, np.ndarray]]:
    """Features, matches and labels of one job (runs in a worker process)."""
    if job["source"] == "warps":
        img0, img1, info = _warp_pair(job, cfg)
    else:
        img0, img1 = read_gray(job["img0"]), read_gray(job["img1"])
    if job["source"] == "oanet_raw":  # principal points relative to the image centre -> pixels
        job = dict(job, K0=job["K0"].copy(), K1=job["K1"].copy())
        for key, img in (("K0", img0), ("K1", img1)):
            job[key][0, 2] += (img.shape[1] - 1) * 0.5
            job[key][1, 2] += (img.shape[0] - 1) * 0.5
    # ratio / mutual are kept: the ratio, mutual and adalam pruners of evaluate read them
    out = detect_and_match(img0, img1, cfg)
    px = out["pixels"].astype(np.float64)
    data: dict[str, np.ndarray] = {**out, "hw0": np.array(img0.shape[:2]), "hw1": np.array(img1.shape[:2])}
    if job["source"] == "warps":
        if cfg["warp_mode"] == "static":
            data["labels"] = static_labels(px, info["H"], cfg["warp_threshold_px"])
            data.update(K0=info["K"], K1=info["K"])
        else:
            data["labels"] = dynamic_labels(px, info, cfg["warp_threshold_px"])
    elif job["source"] == "davis":
        data["labels"] = davis_labels(px, read_gray(job["mask0"]), read_gray(job["mask1"]))
    elif job["source"] == "detrac":
        seq = _SEQ_CACHE.get(job["xml"]) or _SEQ_CACHE.setdefault(job["xml"], read_detrac_xml(job["xml"]))
        data["labels"] = detrac_labels(seq, job["frame0"], job["frame1"], px)
    else:
        k0, k1, r, t = job["K0"], job["K1"], job["R"], job["t"]
        data["labels"] = epipolar_labels(px, k0, k1, r, t, cfg["label_threshold_px"])
        data.update(K0=k0, K1=k1, R=r, t=t)
    if cfg.get("cache_eigs"):
        data.update(_eigenpairs(data, cfg["cache_eigs"]))
    return job["name"], data


def _eigenpairs(data: dict[str, np.ndarray], eig: dict[str, Any]) -> dict[str, np.ndarray]:
    """``eigvals`` (k_e,), ``eigvecs`` (n, k_e) of the pair's normalised coordinates (as read back)."""
    px = data["pixels"].astype(np.float64)
    xs = normalize_matches(px, data.get("K0"), data.get("K1"), data["hw0"], data["hw1"])
    if len(xs) == 0:
        return {"eigvals": np.zeros(0), "eigvecs": np.zeros((0, 0))}
    vals, vecs = laplacian_eigs(torch.from_numpy(xs).float()[None], **eig)
    return {"eigvals": vals[0].numpy(), "eigvecs": vecs[0].numpy()}


def _compute_star(args: tuple[dict[str, Any], dict[str, Any]]) -> tuple[str, dict[str, np.ndarray]]:
    return compute(*args)


def prepare(cfg: DictConfig) -> dict[str, int]:
    """Run the preparation; returns ``{"written": ..., "skipped": ...}``."""
    if cfg.source not in SOURCES:
        raise ValueError(f"source must be one of {list(SOURCES)}, got {cfg.source!r}")
    if cfg.detector not in DETECTORS:
        raise ValueError(f"unknown detector {cfg.detector!r}; known: {list(DETECTORS)}")
    if not cfg.output:
        raise ValueError("output=<path of the HDF5 cache> is required")
    jobs = list(
        {
            "detrac": detrac_jobs,
            "pairs": pairs_jobs,
            "warps": warps_jobs,
            "davis": davis_jobs,
            "oanet_raw": oanet_raw_jobs,
        }[cfg.source](cfg)
    )
    if cfg.max_pairs:
        jobs = jobs[: cfg.max_pairs]
    conf = {
        "detector": cfg.detector,
        "weights": cfg.weights,
        "num_features": cfg.num_features,
        "contrast_threshold": cfg.contrast_threshold,
        "matcher": "nn",
        "label_threshold_px": cfg.label_threshold_px,
        "warp_mode": cfg.warp_mode,
        "warp_strength": cfg.warp_strength,
        "warp_threshold_px": cfg.warp_threshold_px,
        "cache_eigs": OmegaConf.to_container(cfg.cache_eigs) if cfg.cache_eigs else None,
    }
    # raw OANet pairs carry K, R, t exactly like a pairs file: one cache kind, read by data=pairs
    source = {"warps": f"warps_{cfg.warp_mode}", "oanet_raw": "pairs"}.get(cfg.source, cfg.source)
    with _sigterm_raises(), open_cache(cfg.output, source) as f:
        done = set(f["pairs"])
        todo = [j for j in jobs if j["name"] not in done]
        skipped = len(jobs) - len(todo)
        args = [(j, conf) for j in todo]
        bar = tqdm(total=len(todo), desc=f"prepare {cfg.source}", disable=not cfg.progress)
        if cfg.workers > 0 and len(todo) > 1:
            with mp.get_context("spawn").Pool(cfg.workers) as pool:
                for name, data in pool.imap(_compute_star, args):
                    _write(f, name, data)
                    bar.update()
        else:
            for a in args:
                name, data = compute(*a)
                _write(f, name, data)
                bar.update()
        bar.close()
        _raise_if_terminated()  # a SIGTERM after the last pair whose exception a finaliser swallowed
    log.info("prepared %d pairs into %s (%d already there)", len(todo), cfg.output, skipped)
    return {"written": len(todo), "skipped": skipped}


@hydra.main(version_base="1.3", config_path="conf", config_name="prepare")
def main(cfg: DictConfig) -> None:
    """Hydra entry point; exits with status 143 (128 + SIGTERM) when terminated, the cache intact."""
    tune_malloc()
    try:
        prepare(cfg)
    except Terminated:
        log.warning("terminated: %s holds every pair completed so far; the same command resumes", cfg.output)
        sys.exit(128 + signal.SIGTERM)


if __name__ == "__main__":
    main()
