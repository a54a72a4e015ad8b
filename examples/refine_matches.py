"""Refine real matches with LMCRefiner, then estimate the relative pose with RANSAC.

On one pair of ``nerf_fox_a`` (``../shared/data`` beside the checkout, or ``--data``), or two
views of a posed scene folder (``--scene DIR --views A B``, the layout of ``train_scenes``):
SIFT + kornia ``DescriptorMatcher("nn")`` (raw nearest-neighbour putatives, as LMCNet is
trained on), ``LMCRefiner``, then ``cv2.findEssentialMat`` (RANSAC) on the kept matches.
Prints how many matches were kept and the pose error against the ground truth, and writes
a PNG of the matches coloured by inlier probability (green = inlier, red = outlier).

``--matcher loftr`` runs kornia ``LoFTR(pretrained=None)`` and ``--matcher lightglue`` kornia's
``LightGlueMatcher`` with random weights instead (no weights can be downloaded offline):
they prove the plumbing of LoFTR's flat outputs and of LightGlue's scores, not accuracy.

Usage::

    python examples/refine_matches.py --weights outputs/train/<run>/lmc_refiner.pt
    python examples/refine_matches.py --matcher loftr --out loftr.png
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import cv2
import kornia.feature as KF
import numpy as np
import torch

from lmc_kornia import LMCRefiner, tune_malloc
from lmc_kornia.data.datasets.scenes import read_scene, relative_pose
from lmc_kornia.evaluation.metrics import pose_error_deg
from lmc_kornia.twoview.drawing import draw_probabilities
from lmc_kornia.twoview.estimators import OpenCVEstimator
from lmc_kornia.twoview.geometry import normalize_matches
from lmc_kornia.twoview.io import PairEntry, read_gray, read_pairs_file

ROOT = Path(__file__).resolve().parents[1]


def read_pair(data: Path, index: int) -> PairEntry:
    """Line ``index`` of ``nerf_fox_a/pairs_with_gt.txt``: image paths, K0, K1, R, t."""
    folder = data / "nerf_fox_a"
    pairs = read_pairs_file(folder / "pairs_with_gt.txt", folder)
    if not 0 <= index < len(pairs):
        raise SystemExit(f"--pair {index}: {folder / 'pairs_with_gt.txt'} has pairs 0..{len(pairs) - 1}")
    return pairs[index]


def read_scene_pair(folder: Path, a: int, b: int) -> PairEntry:
    """Views ``a`` and ``b`` of a posed scene folder (``images/`` + ``cameras.json``, the
    layout of :mod:`lmc_kornia.data.datasets.scenes`)."""
    scene = read_scene(folder)
    n0, n1 = scene.images[a], scene.images[b]
    r, t = relative_pose(scene.T_cw[n0], scene.T_cw[n1])
    return PairEntry(f"{n0}-{n1}", scene.image_dir / n0, scene.image_dir / n1, scene.K[n0], scene.K[n1], r, t)


def resize(im: np.ndarray, k: np.ndarray, long_side: int) -> tuple[np.ndarray, np.ndarray]:
    s = long_side / max(im.shape)
    im = cv2.resize(im, (round(im.shape[1] * s), round(im.shape[0] * s)), interpolation=cv2.INTER_AREA)
    k = k.copy()
    k[:2] *= s
    return im, k


def sift_nn_matches(im0: np.ndarray, im1: np.ndarray) -> dict[str, torch.Tensor]:
    sift = cv2.SIFT_create(nfeatures=2000, contrastThreshold=1e-5)
    kp0, d0 = sift.detectAndCompute(im0, None)
    kp1, d1 = sift.detectAndCompute(im1, None)
    _, idx = KF.DescriptorMatcher("nn")(torch.from_numpy(d0), torch.from_numpy(d1))
    p0 = torch.tensor([k.pt for k in kp0], dtype=torch.float32)
    p1 = torch.tensor([k.pt for k in kp1], dtype=torch.float32)
    return {"keypoints0": p0[idx[:, 0]], "keypoints1": p1[idx[:, 1]]}


def loftr_matches(im0: np.ndarray, im1: np.ndarray) -> dict[str, torch.Tensor]:
    def t(im: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(im).float()[None, None] / 255.0

    loftr = KF.LoFTR(pretrained=None).eval()
    with torch.no_grad():
        return loftr({"image0": t(im0), "image1": t(im1)})


def offline_lightglue_matcher() -> KF.LightGlueMatcher:
    """kornia's ``LightGlueMatcher`` with random weights (its constructor downloads the trained ones)."""
    matcher = KF.LightGlueMatcher.__new__(KF.LightGlueMatcher)
    KF.GeometryAwareDescriptorMatcher.__init__(matcher, "sift")
    matcher.feature_name, matcher.params = "sift", {}
    matcher.matcher = KF.LightGlue(None, input_dim=128, filter_threshold=0.0)
    return matcher.eval()


def lightglue_matches(im0: np.ndarray, im1: np.ndarray) -> dict[str, torch.Tensor]:
    sift = cv2.SIFT_create(nfeatures=1000)
    kp0, d0 = sift.detectAndCompute(im0, None)
    kp1, d1 = sift.detectAndCompute(im1, None)

    def lafs(kps: list) -> torch.Tensor:
        xy = torch.tensor([k.pt for k in kps], dtype=torch.float32)[None]
        scale = torch.tensor([k.size for k in kps], dtype=torch.float32)[None, :, None, None]
        ori = torch.tensor([k.angle for k in kps], dtype=torch.float32)[None, :, None]
        return KF.laf_from_center_scale_ori(xy, scale, ori)

    lafs0, lafs1 = lafs(kp0), lafs(kp1)
    with torch.no_grad():
        scores, idxs = offline_lightglue_matcher()(
            torch.from_numpy(d0), torch.from_numpy(d1), lafs0, lafs1, hw1=im0.shape[:2], hw2=im1.shape[:2]
        )
    k0, k1 = KF.get_laf_center(lafs0)[0], KF.get_laf_center(lafs1)[0]
    # LightGlue's scores (higher is better) ride along as 'confidence'; the refiner never overwrites it
    return {"keypoints0": k0[idxs[:, 0]], "keypoints1": k1[idxs[:, 1]], "confidence": scores[:, 0]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--data", type=Path, default=Path(os.environ.get("LMC_KORNIA_DATA", ROOT.parent / "shared" / "data"))
    )
    p.add_argument("--pair", type=int, default=0, help="line of nerf_fox_a/pairs_with_gt.txt")
    p.add_argument("--scene", type=Path, default=None, help="a posed scene folder (images/, cameras.json)")
    p.add_argument("--views", type=int, nargs=2, default=(0, 1), help="the two images of --scene (indices)")
    p.add_argument(
        "--weights", default=None, help="LMCRefiner checkpoint (name or path); random weights if omitted"
    )
    p.add_argument("--matcher", choices=["sift", "loftr", "lightglue"], default="sift")
    p.add_argument("--long-side", type=int, default=960)
    p.add_argument("--out", type=Path, default=Path("refined_matches.png"))
    p.add_argument("--draw", type=int, default=None, help="draw at most this many matches (a random subset)")
    args = p.parse_args()
    tune_malloc()  # CPU: glibc keeps freed memory (fewer page faults), see docs/speed.md

    pair = read_scene_pair(args.scene, *args.views) if args.scene else read_pair(args.data, args.pair)
    im0, im1, k0, k1 = read_gray(pair.image0), read_gray(pair.image1), pair.K0, pair.K1
    long_side = min(args.long_side, 640) if args.matcher == "loftr" else args.long_side
    im0, k0 = resize(im0, k0, long_side)
    im1, k1 = resize(im1, k1, long_side)
    matches = {"sift": sift_nn_matches, "loftr": loftr_matches, "lightglue": lightglue_matches}[args.matcher](
        im0, im1
    )
    refiner = LMCRefiner.from_pretrained(args.weights) if args.weights else LMCRefiner()
    data = {**matches, "K0": torch.from_numpy(k0).float()[None], "K1": torch.from_numpy(k1).float()[None]}
    with torch.inference_mode():
        out = refiner(data)
    kept = out["inliers"].numpy()
    x0, x1 = out["keypoints0"].double().numpy(), out["keypoints1"].double().numpy()
    print(f"{args.matcher}: {len(kept)} putative matches, LMCRefiner kept {int(kept.sum())}")

    r_gt, t_gt = torch.from_numpy(pair.R)[None], torch.from_numpy(pair.t)[None]
    # OpenCV RANSAC on K^-1 coordinates, 1 px threshold, confidence 0.99999 (lmc_kornia.evaluate's estimator)
    ransac = OpenCVEstimator("ransac", threshold=float(1.0 / k0[0, 0]), confidence=0.99999, max_iters=1000)
    for name, sel in (("all putatives", np.ones_like(kept)), ("LMCRefiner inliers", kept)):
        if sel.sum() < 5:
            print(f"RANSAC on {name}: fewer than 5 matches, no pose")
            continue
        x = normalize_matches(np.c_[x0[sel], x1[sel]], k0, k1)
        res = ransac(x[:, :2], x[:, 2:])
        if not res["success"]:
            print(f"RANSAC on {name}: failed")
            continue
        r, t, inl = res["R"], res["t"], res["inliers"]
        err = pose_error_deg(torch.from_numpy(r)[None], torch.from_numpy(t)[None], r_gt, t_gt)
        print(f"RANSAC on {name}: {int(inl.sum())} inliers, pose error max(R, t) = {float(err):.2f} deg")

    title = f"{args.matcher} + LMCRefiner: {int(kept.sum())}/{len(kept)} kept (colour = inlier probability)"
    draw_probabilities(im0, im1, np.c_[x0, x1], out["inlier_probs"].numpy(), args.out, title, args.draw)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
