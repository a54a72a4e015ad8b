"""The shipped weights' fixed-pair check: one real pair per weight, run end to end.

:func:`fixed_pair_result` runs the pipeline of the model cards (``weights/MODEL_CARD.md``) on one
fixed real pair of ``../shared/data``: OpenCV SIFT 2000 + plain nearest neighbour
(:mod:`lmc_kornia.twoview.matching`), the named weight through :class:`lmc_kornia.LMCRefiner`, and for the
pose pair OpenCV RANSAC on the kept matches. The numbers recorded in ``weights/fixed_pairs.json``
(by ``python benchmarks/model_cards.py --data ../shared/data --write``) are compared by the test
suite, so a silent change of weights or preprocessing is caught.
"""

from __future__ import annotations

import argparse
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lmc_kornia.data.datasets.detrac import detrac_labels, read_detrac_xml
from lmc_kornia.refiner import LMCRefiner
from lmc_kornia.twoview.epipolar import pose_error_deg
from lmc_kornia.twoview.estimators import OpenCVEstimator
from lmc_kornia.twoview.geometry import epipolar_labels, normalize_matches
from lmc_kornia.twoview.io import read_gray, read_pairs_file
from lmc_kornia.twoview.matching import detect_and_match
from lmc_kornia.twoview.metrics import prf

#: weight -> the fixed pair it is checked on
FIXED_PAIRS = {
    "pose-v1": "nerf_fox_a:0",
    "pose-sift-v1": "nerf_fox_a:0",
    "dynamic-v1": "ua_detrac_MVI_20011:1-2",
    "pose-v2": "nerf_fox_a:0",
    "pose-sift-v2": "nerf_fox_a:0",
    "pose-v3": "nerf_fox_a:0",
    "pose-sift-v3": "nerf_fox_a:0",
}


#: the check's estimator: OpenCV RANSAC, SUN3D preset (1e-3, 0.99), OpenCV's default 1000 iterations
_RANSAC = OpenCVEstimator("ransac", threshold=1e-3, confidence=0.99, max_iters=1000)


def recorded() -> dict[str, Any]:
    """The numbers recorded for each weight (``weights/fixed_pairs.json``)."""
    path = resources.files("lmc_kornia") / "weights" / "fixed_pairs.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def fixed_pair_result(weight: str, data_dir: str | Path) -> dict[str, Any]:
    """``{"pair", "matches", "kept", "precision", "recall", "pose_err_deg"?}`` of ``weight`` on its pair."""
    data_dir = Path(data_dir)
    refiner = LMCRefiner.from_pretrained(weight).eval()
    uses_features = bool(refiner.net.conf.get("image_feats_dim"))
    pair = FIXED_PAIRS[weight]
    e = None
    if pair.startswith("nerf_fox_a"):
        root = data_dir / "nerf_fox_a"
        e = read_pairs_file(root / "pairs_with_gt.txt", root)[int(pair.split(":")[1])]
        img0, img1 = read_gray(e.image0), read_gray(e.image1)
        put = detect_and_match(img0, img1, {})
        px = put["pixels"].astype(np.float64)
        labels = epipolar_labels(px, e.K0, e.K1, e.R, e.t, 5.0)
        calib: dict[str, torch.Tensor] = {
            "K0": torch.from_numpy(e.K0)[None],
            "K1": torch.from_numpy(e.K1)[None],
        }
    else:
        root = data_dir / "ua_detrac_MVI_20011"
        f0, f1 = (int(v) for v in pair.split(":")[1].split("-"))
        img0, img1 = read_gray(root / f"img{f0:05d}.jpg"), read_gray(root / f"img{f1:05d}.jpg")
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
    side = {k: torch.from_numpy(np.asarray(put[k], dtype=np.float32))[None] for k in ("ratio", "mutual")}
    with torch.no_grad():
        logits = refiner.score(kp[..., :2], kp[..., 2:], **calib, **feats, **side)
    kept = (refiner.probabilities(logits) > refiner.threshold)[0].numpy()
    precision, recall, _ = prf(kept, labels)
    out: dict[str, Any] = {
        "pair": pair,
        "matches": len(px),
        "kept": int(kept.sum()),
        "precision": precision,
        "recall": recall,
    }
    if e is not None:
        x = normalize_matches(px[kept], e.K0, e.K1)
        res = _RANSAC(x[:, :2], x[:, 2:])
        if not res["success"]:
            raise RuntimeError(f"{weight}: RANSAC failed on the fixed pair {pair}")
        err = pose_error_deg(
            torch.from_numpy(res["R"])[None],
            torch.from_numpy(res["t"])[None],
            torch.from_numpy(e.R)[None],
            torch.from_numpy(e.t)[None],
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
        path = (
            Path(str(resources.files("lmc_kornia"))) / "weights" / "fixed_pairs.json"
        )  # the source tree (editable install)
        path.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
