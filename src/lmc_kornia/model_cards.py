"""The shipped weights' fixed-pair check: one real pair per weight, run end to end.

:func:`fixed_pair_result` runs the pipeline of the model cards (``weights/MODEL_CARD.md``) on one
fixed real pair of ``../shared/data``: OpenCV SIFT 2000 + plain nearest neighbour
(:mod:`lmc_kornia.matching`), the named weight through :class:`lmc_kornia.LMCRefiner`, and for the
pose pair OpenCV RANSAC on the kept matches. The numbers recorded in ``weights/fixed_pairs.json``
(by ``python -m lmc_kornia.model_cards --data ../shared/data --write``) are compared by the test
suite, so a silent change of weights or preprocessing is caught.
"""

from __future__ import annotations

import argparse
import json
from importlib import resources
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from lmc_kornia.data.detrac import detrac_labels, read_detrac_xml
from lmc_kornia.data.geometry import essential_from_pose
from lmc_kornia.data.oanet import point_to_line_distance
from lmc_kornia.matching import detect_and_match
from lmc_kornia.metrics import pose_error_deg
from lmc_kornia.refiner import LMCRefiner

#: weight -> the fixed pair it is checked on
FIXED_PAIRS = {
    "pose-v1": "nerf_fox_a:0",
    "pose-sift-v1": "nerf_fox_a:0",
    "dynamic-v1": "ua_detrac_MVI_20011:1-2",
}


def recorded() -> dict[str, Any]:
    """The numbers recorded for each weight (``weights/fixed_pairs.json``)."""
    path = resources.files("lmc_kornia") / "weights" / "fixed_pairs.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return img


def fixed_pair_result(weight: str, data_dir: str | Path) -> dict[str, Any]:
    """``{"pair", "matches", "kept", "precision", "recall", "pose_err_deg"?}`` of ``weight`` on its pair."""
    data_dir = Path(data_dir)
    refiner = LMCRefiner.from_pretrained(weight).eval()
    uses_features = bool(refiner.net.conf.get("image_feats_dim"))
    pair = FIXED_PAIRS[weight]
    if pair.startswith("nerf_fox_a"):
        root = data_dir / "nerf_fox_a"
        line = (root / "pairs_with_gt.txt").read_text().splitlines()[int(pair.split(":")[1])].split()
        vals = np.array(line[4:], dtype=np.float64)
        k0, k1, t01 = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:].reshape(4, 4)
        img0, img1 = _gray(root / line[0]), _gray(root / line[1])
        put = detect_and_match(img0, img1, {})
        px = put["pixels"].astype(np.float64)
        f = np.linalg.inv(k1).T @ essential_from_pose(t01[:3, :3], t01[:3, 3]) @ np.linalg.inv(k0)
        labels = np.where(point_to_line_distance(px, f) < 5.0, 1.0, -1.0)
        calib: dict[str, torch.Tensor] = {"K0": torch.from_numpy(k0)[None], "K1": torch.from_numpy(k1)[None]}
    else:
        root = data_dir / "ua_detrac_MVI_20011"
        f0, f1 = (int(v) for v in pair.split(":")[1].split("-"))
        img0, img1 = _gray(root / f"img{f0:05d}.jpg"), _gray(root / f"img{f1:05d}.jpg")
        put = detect_and_match(img0, img1, {})
        px = put["pixels"].astype(np.float64)
        labels = detrac_labels(read_detrac_xml(root / "MVI_20011_v3.xml"), f0, f1, px)
        calib = {"hw0": torch.tensor(img0.shape[:2]), "hw1": torch.tensor(img1.shape[:2])}
    kp = torch.from_numpy(px).float()[None]
    feats: dict[str, torch.Tensor] = {}
    if uses_features:
        feats = {
            "image_feats": torch.from_numpy(put["image_feats"]).float()[None],
            "geom_feats": torch.from_numpy(put["geom_feats"]).float()[None],
        }
    with torch.no_grad():
        logits = refiner.score(kp[..., :2], kp[..., 2:], **calib, **feats)
    kept = (refiner.probabilities(logits) > refiner.threshold)[0].numpy()
    scored = labels != 0
    tp = float((kept & (labels > 0))[scored].sum())
    out: dict[str, Any] = {
        "pair": pair,
        "matches": len(px),
        "kept": int(kept.sum()),
        "precision": tp / max(float(kept[scored].sum()), 1.0),
        "recall": tp / max(float((labels > 0).sum()), 1.0),
    }
    if "K0" in calib:
        x0 = cv2.undistortPoints(px[kept, None, :2], k0, None).reshape(-1, 2)
        x1 = cv2.undistortPoints(px[kept, None, 2:], k1, None).reshape(-1, 2)
        e, inl = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=0.99, threshold=1e-3)
        _, r, t, _ = cv2.recoverPose(e[:3], x0, x1, np.eye(3), mask=inl)
        err = pose_error_deg(
            torch.from_numpy(r)[None],
            torch.from_numpy(t.ravel())[None],
            torch.from_numpy(t01[:3, :3])[None],
            torch.from_numpy(t01[:3, 3])[None],
        )
        out["pose_err_deg"] = float(err[0])
    return out


def main() -> None:
    """Print (``--write``: record into the package) every weight's fixed-pair result."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    res = {w: fixed_pair_result(w, args.data) for w in FIXED_PAIRS}
    print(json.dumps(res, indent=2))
    if args.write:
        path = Path(__file__).parent / "weights" / "fixed_pairs.json"
        path.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
