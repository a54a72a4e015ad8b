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
from typing import Any

import numpy as np

from lmc_kornia.evaluation.report import summarize


def per_pair(path: str | Path, pruner: str) -> list[dict[str, Any]]:
    """A pruner's per-pair rows of a ``results.json``."""
    return json.loads(Path(path).read_text())["results"][pruner]["per_pair"]


def auc10(rows: list[dict[str, Any]]) -> float:
    """AUC@10 of per-pair rows, averaged over their draws: :func:`summarize`'s, as evaluate reports it."""
    return float(summarize(rows).get("auc@10", 0.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--pruner", default="lmcnet")
    ap.add_argument("--resamples", type=int, default=1000)
    args = ap.parse_args()
    a, b = per_pair(args.a, args.pruner), per_pair(args.b, args.pruner)
    draws = [[len(r.get("pose_errs") or [0]) for r in rows] for rows in (a, b)]
    n = max(draws[0], default=0)
    if [r["name"] for r in a] != [r["name"] for r in b] or draws[0] != draws[1]:
        raise SystemExit(
            f"not the same pairs and draws: {len(a)} x {n} vs {len(b)} x {max(draws[1], default=0)}"
        )
    rng = np.random.default_rng(0)
    diffs = []
    for _ in range(args.resamples):
        i = rng.integers(0, len(a), len(a))
        diffs.append(auc10([b[j] for j in i]) - auc10([a[j] for j in i]))
    lo, hi = np.percentile(diffs, [5, 95])
    print(
        f"{len(a)} pairs, {n} draws: AUC@10 A {100 * auc10(a):.1f}, B {100 * auc10(b):.1f}, "
        f"B - A {100 * (auc10(b) - auc10(a)):+.1f}, 90 % interval [{100 * lo:+.1f}, {100 * hi:+.1f}]"
    )


if __name__ == "__main__":
    main()
