"""The outlier study (``+eval_experiment=robustness``): pruners with more and more random outliers added.

Labelled pairs get ``fraction x N`` extra random matches (label −1, uniform in the bounding box of
each image's matches, paired at random); each pruner's precision, recall and F1 are reported per
fraction and binned by the resulting outlier ratio, as the paper's Fig. 5.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from lmc_kornia.evaluation.report import score_pruners
from lmc_kornia.files import atomic_path, write_text_atomic
from lmc_kornia.twoview.geometry import normalize_matches
from lmc_kornia.twoview.pruners import Pruner, Record

log = logging.getLogger(__name__)


def with_extra_outliers(rec: Record, fraction: float, rng: np.random.Generator) -> Record:
    """``rec`` plus ``round(fraction * N)`` random outliers (label −1): uniform points in the
    bounding box of each image's matches, paired at random (pixels too when known)."""
    n = len(rec["xs"])
    m = int(round(fraction * n))
    if m == 0 or n == 0:
        return rec
    out = {k: v for k, v in rec.items() if k in ("name", "norm", "R", "t", "K0", "K1", "hw0", "hw1")}
    u = rng.random((m, 4))
    if "pixels" in rec:
        px = rec["pixels"]
        lo, hi = px.min(0), px.max(0)
        new_px = lo + u * (hi - lo)
        out["pixels"] = np.r_[px, new_px]
        if rec["norm"] == "intrinsics" and "K0" in rec:
            new = normalize_matches(new_px, rec["K0"], rec["K1"])
        elif rec["norm"] == "image" and "hw0" in rec:
            new = normalize_matches(new_px, hw0=rec["hw0"], hw1=rec["hw1"])
        else:
            lo, hi = rec["xs"].min(0), rec["xs"].max(0)
            new = lo + u * (hi - lo)
    else:
        lo, hi = rec["xs"].min(0), rec["xs"].max(0)
        new = lo + u * (hi - lo)
    out["xs"] = np.r_[rec["xs"], new]
    out["labels"] = np.r_[rec["labels"], -np.ones(m)]
    return out


def robustness(
    records: list[Record],
    pruners: Mapping[str, Pruner],
    out_dir: str | Path,
    extra_outliers: Sequence[float] = (0.0, 0.5, 1.0, 2.0, 4.0),
    ratio_bins: Sequence[float] = (0.0, 0.5, 0.7, 0.8, 0.9, 0.95, 1.0),
    seed: int = 0,
) -> dict:
    """The outlier study: each pruner's P/R/F1 with ``extra_outliers`` (fractions of N) random
    outliers added to the fixed labelled pairs, and binned by the resulting outlier ratio
    (``ratio_bins``). Writes ``robustness.json`` and ``robustness.png`` into ``out_dir``.

    Pruners that need what an added outlier cannot have (its descriptor cues: ratio, mutual flag,
    LMCNet-F features) are left out, as their declared needs say.
    """
    out_dir = Path(out_dir)
    labelled = [r for r in records if "labels" in r]
    if not labelled:
        raise ValueError("robustness needs pairs with labels")
    probe = with_extra_outliers(labelled[0], 0.5, np.random.default_rng(0))
    usable = {k: v for k, v in pruners.items() if not v.missing(probe)}
    skipped = sorted(set(pruners) - set(usable))
    if skipped:
        log.info("robustness: %s need descriptors of the added outliers and are left out", skipped)
    rng = np.random.default_rng(seed)
    by_fraction: dict[str, dict[str, dict[str, float]]] = {name: {} for name in usable}
    points: dict[str, list[tuple[float, float, float, float]]] = {name: [] for name in usable}
    for frac in extra_outliers:
        recs = [with_extra_outliers(r, float(frac), rng) for r in labelled]
        res = score_pruners(recs, usable)
        for name in usable:
            pp = res[name]["per_pair"]
            by_fraction[name][str(frac)] = {
                k: float(np.mean([p[k] for p in pp])) for k in ("precision", "recall", "f1")
            }
            for rec, p in zip(recs, pp, strict=True):
                lab = rec["labels"][rec["labels"] != 0]
                points[name].append(
                    (float((lab < 0).mean()) if len(lab) else 0.0, p["precision"], p["recall"], p["f1"])
                )
    edges = np.asarray(ratio_bins, dtype=float)
    by_ratio: dict[str, list[dict[str, float]]] = {}
    for name, pts in points.items():
        arr = np.asarray(pts)
        rows = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = (arr[:, 0] >= lo) & (arr[:, 0] < hi)
            if sel.any():
                rows.append(
                    {
                        "ratio_lo": lo,
                        "ratio_hi": hi,
                        "pairs": int(sel.sum()),
                        **{
                            k: float(arr[sel, j].mean())
                            for j, k in ((1, "precision"), (2, "recall"), (3, "f1"))
                        },
                    }
                )
        by_ratio[name] = rows
    result = {"extra_outliers": by_fraction, "by_outlier_ratio": by_ratio, "pairs": len(labelled)}
    write_text_atomic(out_dir / "robustness.json", json.dumps(result, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    fr = [float(f) for f in extra_outliers]
    for name in usable:
        axes[0].plot(fr, [by_fraction[name][str(f)]["f1"] for f in extra_outliers], "o-", label=name)
        rows = by_ratio[name]
        axes[1].plot(
            [(r["ratio_lo"] + r["ratio_hi"]) / 2 for r in rows], [r["f1"] for r in rows], "o-", label=name
        )
    axes[0].set_xlabel("extra random outliers (fraction of N)")
    axes[1].set_xlabel("outlier ratio")
    for ax in axes:
        ax.set_ylabel("F1")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    with atomic_path(out_dir / "robustness.png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return result
