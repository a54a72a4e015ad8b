"""What a fixed-step training run learned: weights scored on held-out synthetic pairs.

A speed change of the training path must not change what the default command learns. This
scores ``lmc_refiner.pt`` files (the default command's output, e.g. from this checkout and from
an earlier commit, or float32 against ``trainer.precision=bf16-mixed``) on the same held-out
pairs: ``--pairs`` (256) static synthetic pairs of 200-600 matches drawn with seed ``--seed``
(777; the training stream uses seed 1 and validation seed 0, so none of them was seen), at
full precision. Reported per weight: the mean per-pair F1 at the best threshold of a grid
(the threshold chosen for all pairs), the mean per-pair AUROC of the inlier probabilities, and
the mean per-pair F1 at the weight's own threshold.

Prints one JSON document. Example::

    python benchmarks/learn_check.py outputs/a/lmc_refiner.pt outputs/b/lmc_refiner.pt
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from torchmetrics.functional.classification import binary_auroc

from lmc_kornia import LMCRefiner
from lmc_kornia.data import SyntheticConfig
from lmc_kornia.data.datasets.synthetic_module import SyntheticStream
from lmc_kornia.data.pipeline.stream import Draw
from lmc_kornia.evaluation.metrics import PairF1

GRID = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


def held_out_pairs(n_pairs: int, seed: int) -> list[dict]:
    stream = SyntheticStream(SyntheticConfig(n_range=(200, 600)))
    return [stream[Draw(0, i, 0, seed)] for i in range(n_pairs)]


def score(path: str, pairs: list[dict]) -> dict:
    """The weight's scores on ``pairs``, F1 by :class:`~lmc_kornia.evaluation.metrics.PairF1`
    (the validation's and the evaluation's per-pair F1)."""
    refiner = LMCRefiner.from_pretrained(path).eval()
    grid = sorted({*GRID, refiner.threshold})
    f1 = PairF1(grid)
    aurocs = []
    for pair in pairs:
        xs = torch.as_tensor(pair["xs"], dtype=torch.float32)[None]
        labels = torch.as_tensor(pair["labels"])[None]
        with torch.inference_mode():
            prob = torch.sigmoid(refiner.net(xs))
        f1.update(prob, labels, torch.ones_like(labels, dtype=torch.bool))
        true = labels[0] > 0
        if 0 < int(true.sum()) < len(true):
            aurocs.append(float(binary_auroc(prob[0], true.long())))
    per_t = f1.compute()["f1"]
    best = int(per_t.argmax())
    return {
        "f1_best": round(float(per_t[best]), 4),
        "threshold_best": grid[best],
        "f1_at_own_threshold": round(float(per_t[grid.index(refiner.threshold)]), 4),
        "auroc": round(float(np.mean(aurocs)), 4),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("weights", nargs="+", help="lmc_refiner.pt files or weight names")
    ap.add_argument("--pairs", type=int, default=256)
    ap.add_argument("--seed", type=int, default=777)
    args = ap.parse_args()
    pairs = held_out_pairs(args.pairs, args.seed)
    doc = {"pairs": args.pairs, "seed": args.seed, "scores": {w: score(w, pairs) for w in args.weights}}
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
