"""The AUC@10 difference of two evaluations of the same pairs, with a paired bootstrap interval.

Two ``results.json`` of ``python -m lmc_kornia.evaluate`` (or of ``benchmarks/eval_regimes.py``'s
runs) on the same pairs: the AUC@10 of pruner ``--pruner`` in each (averaged over the RANSAC
draws of ``estimator.repeats``), B minus A, and a 90 % interval from resampling the pairs
(the same resample for both, so the pairs' difficulty cancels). Usage::

    python benchmarks/paired_auc.py outputs/runs/val_scenes_raw_r3_pose-v3/results.json \\
        outputs/runs/val_scenes_raw_r3_sift2000_t6/results.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from lmc_kornia.twoview.metrics import pose_auc


def pose_errors(path: str | Path, pruner: str) -> tuple[list[str], np.ndarray]:
    """Pair names and pose errors (pairs, draws) of a pruner; a failed estimate is +inf."""
    rows = json.loads(Path(path).read_text())["results"][pruner]["per_pair"]
    errs = [r.get("pose_errs") or [r.get("pose_err")] for r in rows]
    return [r["name"] for r in rows], np.array([[np.inf if e is None else e for e in x] for x in errs])


def auc10(errs: np.ndarray) -> float:
    """AUC@10 of errors (pairs, draws), averaged over the draws."""
    return float(np.mean([pose_auc(errs[:, d], (10,))[0] for d in range(errs.shape[1])]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--pruner", default="lmcnet")
    ap.add_argument("--resamples", type=int, default=1000)
    args = ap.parse_args()
    (na, a), (nb, b) = pose_errors(args.a, args.pruner), pose_errors(args.b, args.pruner)
    if na != nb or a.shape != b.shape:
        raise SystemExit(
            f"not the same pairs and draws: {len(na)} x {a.shape[1]} vs {len(nb)} x {b.shape[1]}"
        )
    rng = np.random.default_rng(0)
    diffs = [
        auc10(b[i]) - auc10(a[i]) for i in (rng.integers(0, len(a), len(a)) for _ in range(args.resamples))
    ]
    lo, hi = np.percentile(diffs, [5, 95])
    print(
        f"{len(a)} pairs, {a.shape[1]} draws: AUC@10 A {100 * auc10(a):.1f}, B {100 * auc10(b):.1f}, "
        f"B - A {100 * (auc10(b) - auc10(a)):+.1f}, 90 % interval [{100 * lo:+.1f}, {100 * hi:+.1f}]"
    )


if __name__ == "__main__":
    main()
