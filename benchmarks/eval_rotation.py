"""Pose AUC when one photo of a pair is turned in-plane (90°, 180°: EXIF orientation not applied).

Each pair of a prepared ``K^{-1}`` cache is scored as prepared (raw nearest-neighbour putatives with
their Lowe ratios and mutual flags) and with image 1 rolled about its optical axis by each
``--angles`` value (:func:`lmc_kornia.data.pipeline.augment.roll_matrix`; the ground-truth pose
rolled alike, the labels unchanged). Pruners: each ``--weights`` (its own pre-filter and
threshold), OpenCV RANSAC alone on the mutual subset and on all putatives. The pose comes from
OpenCV RANSAC (SUN3D preset, threshold 1e-3) on the kept matches, ``--repeats`` draws (seeds
0..n-1), AUC@5/10/20 averaged over the draws. A rotation-invariant pruner scores the same at
every angle (RANSAC does, up to its draws). ``--weights-only`` leaves the RANSAC-alone rows out
(to select checkpoints). ``--turn-search`` adds each weight with ``turn_search=True``
(:mod:`lmc_kornia.model.turns`) as ``<weight> + turn search``.

Usage::

    python benchmarks/eval_rotation.py --cache outputs/prepared/v3_val_internet.h5 \
        --weights pose-v3 <run>/lmc_refiner.pt --angles 0 90 180 --repeats 3 --out <dir>
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from lmc_kornia import LMCRefiner
from lmc_kornia.data.pipeline.augment import roll_matrix
from lmc_kornia.data.pipeline.prepared import PreparedPairs
from lmc_kornia.twoview.epipolar import pose_error_deg
from lmc_kornia.twoview.estimators import OpenCVEstimator
from lmc_kornia.twoview.metrics import pose_auc

#: the RANSAC-alone rows: on the mutual subset and on all putatives
ALONE = ("ransac alone (mutual)", "ransac alone (all)")


def pose_error(res: dict, r: np.ndarray, t: np.ndarray) -> float:
    """:func:`~lmc_kornia.twoview.epipolar.pose_error_deg` of an estimate; inf where it failed."""
    if not res["success"]:
        return float("inf")
    est = (torch.from_numpy(np.asarray(res["R"], np.float64))[None], torch.from_numpy(res["t"])[None])
    return float(pose_error_deg(*est, torch.from_numpy(r)[None], torch.from_numpy(t)[None])[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", nargs="+", required=True, help="prepared K^-1 caches (source=scenes)")
    ap.add_argument("--weights", nargs="+", default=["pose-v3"])
    ap.add_argument("--angles", nargs="+", type=float, default=[0, 90, 180])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None, help="a folder for rotation_eval.json")
    ap.add_argument("--weights-only", action="store_true", help="no RANSAC-alone rows (to select)")
    ap.add_argument("--turn-search", action="store_true", help="also each weight with turn_search=True")
    args = ap.parse_args()
    torch.set_num_threads(1)
    refiners = {Path(w).stem: LMCRefiner.from_pretrained(w) for w in args.weights}
    if args.turn_search:
        refiners |= {
            f"{k} + turn search": LMCRefiner.from_pretrained(w, turn_search=True)
            for k, w in zip(list(refiners), args.weights, strict=True)
        }
    table: dict[str, dict[str, list[float]]] = {}
    for cache in args.cache:
        ds = PreparedPairs(cache)
        if ds.normalization != "intrinsics":
            raise SystemExit(f"{cache}: a K^-1 cache is needed (this one is {ds.normalization!r})")
        errors: dict[tuple[float, str], list[list[float]]] = {}
        for i in range(len(ds)):
            item = ds[i]
            if "R" not in item:
                continue
            xs = item["xs"].astype(np.float64)
            cues = {k: torch.from_numpy(item[k])[None] for k in ("ratio", "mutual") if k in item}
            mutual = item["mutual"] > 0.5 if "mutual" in item else np.ones(len(xs), bool)
            for angle in args.angles:
                z = roll_matrix(angle)
                x1 = xs[:, 2:] @ z[:2, :2].T
                xr = np.c_[xs[:, :2], x1]
                r, t = z @ item["R"].astype(np.float64), z @ item["t"].astype(np.float64)
                alone = (mutual, np.ones(len(xs), bool))
                kept = {} if args.weights_only else dict(zip(ALONE, alone, strict=True))
                for name, ref in refiners.items():
                    with torch.no_grad():
                        logits = ref.score_normalized(torch.tensor(xr, dtype=torch.float32)[None], **cues)[0]
                    kept[name] = ref.probabilities(logits).numpy() > ref.threshold
                for name, keep in kept.items():
                    errs = errors.setdefault((angle, name), [[] for _ in range(args.repeats)])
                    for s in range(args.repeats):
                        est = OpenCVEstimator("ransac", threshold=1e-3, seed=s)
                        errs[s].append(pose_error(est(xr[keep, :2], xr[keep, 2:]), r, t))
        label = Path(cache).stem
        for (angle, name), per_seed in errors.items():
            auc = np.mean([pose_auc(e) for e in per_seed], axis=0)
            table.setdefault(label, {})[f"{name} @ {angle:g}"] = [round(100 * float(a), 1) for a in auc]
        names = list(refiners) + ([] if args.weights_only else list(ALONE))
        print(
            f"\n### {label} ({len(errors[(args.angles[0], names[0])][0])} pairs), AUC@10 by turn of image 1"
        )
        print("| pruner | " + " | ".join(f"{a:g}°" for a in args.angles) + " |")
        print("|---|" + "---|" * len(args.angles))
        for name in names:
            cells = [f"{table[label][f'{name} @ {a:g}'][1]:.1f}" for a in args.angles]
            print(f"| {name} | " + " | ".join(cells) + " |")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "rotation_eval.json").write_text(json.dumps(table, indent=2) + "\n")


if __name__ == "__main__":
    main()
