"""Scoring pruners on records, and reporting it: per-pair rows, summaries, tables, JSON, figures.

:func:`score_pruners` runs every pruner on every record and scores its kept matches: the kept
count, precision/recall/F1 against the labels (:func:`~lmc_kornia.twoview.metrics.prf`; a
0-match pair is counted apart, not scored), and for pairs with a pose the pose error of a
robust estimate on the kept matches (:class:`~lmc_kornia.twoview.estimators.PairPose`; a failed
estimate is an infinite error). :func:`summarize` averages the rows and turns the pose errors
into AUC@5/10/20 (exact) and OANet's mAP.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from lmc_kornia.data.pipeline.jobs import partition_gaps
from lmc_kornia.files import atomic_path
from lmc_kornia.twoview.epipolar import pose_error_deg
from lmc_kornia.twoview.estimators import PairPose, calibrated
from lmc_kornia.twoview.metrics import pose_auc, pose_map, prf
from lmc_kornia.twoview.pruners import Pruner, Record


def pose_error(rec: Record, estimate: dict[str, Any] | None) -> float:
    """``max(R, t)`` error of an estimate in degrees against the record's pose (inf when it failed)."""
    if estimate is None or not estimate["success"]:
        return float("inf")
    return float(
        pose_error_deg(
            torch.from_numpy(np.asarray(estimate["R"], dtype=np.float64))[None],
            torch.from_numpy(np.asarray(estimate["t"], dtype=np.float64))[None],
            torch.from_numpy(np.asarray(rec["R"], dtype=np.float64))[None],
            torch.from_numpy(np.asarray(rec["t"], dtype=np.float64).reshape(3))[None],
        )[0]
    )


def score_pruners(
    records: list[Record], pruners: Mapping[str, Pruner], pose: PairPose | None = None, progress: bool = False
) -> dict[str, dict[str, list]]:
    """Kept masks and per-pair rows of every pruner on every record (see the module docstring).

    Returns:
        ``{name: {"per_pair": [row, ...], "kept_masks": [(N,) bool, ...]}}``.
    """
    out: dict[str, dict[str, list]] = {name: {"per_pair": [], "kept_masks": []} for name in pruners}
    for rec in tqdm(records, desc="pruners", disable=not progress):
        for name, fn in pruners.items():
            t0 = time.perf_counter()
            kept = np.asarray(fn(rec), dtype=bool)
            ms = 1000 * (time.perf_counter() - t0)
            if kept.shape != (len(rec["xs"]),):
                raise RuntimeError(
                    f"pruner {name!r} returned shape {kept.shape} for {len(rec['xs'])} matches"
                )
            row: dict[str, Any] = {
                "name": rec["name"],
                "index": rec.get("index"),
                "n": len(kept),
                "kept": int(kept.sum()),
                "time_ms": ms,
            }
            if len(kept) and "labels" in rec:  # a 0-match pair is counted apart, not scored 1.0
                row["precision"], row["recall"], row["f1"] = prf(kept, np.asarray(rec["labels"]))
            if pose is not None and "R" in rec and calibrated(rec) is not None:
                t0 = time.perf_counter()
                errs = [pose_error(rec, pose(rec, kept, seed=s)) for s in pose.seeds()]
                row["pose_err"] = errs[0]
                if len(errs) > 1:
                    row["pose_errs"] = errs
                row["estimator_ms"] = 1000 * (time.perf_counter() - t0)
            out[name]["per_pair"].append(row)
            out[name]["kept_masks"].append(kept)
    return out


def summarize(per_pair: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean of every per-pair value, and AUC/mAP of the pose errors."""
    row: dict[str, Any] = {}
    empty = sum(1 for p in per_pair if p.get("n", 1) == 0)
    if empty:
        row["empty_pairs"] = empty  # no putative matches: not in P/R/F1, a failed pose
    for key in ("precision", "recall", "f1", "kept", "time_ms", "estimator_ms"):
        vals = [p[key] for p in per_pair if key in p]
        if vals:
            row[key] = float(np.mean(vals))
    errs = [p.get("pose_errs", [p["pose_err"]]) for p in per_pair if "pose_err" in p]
    if errs:
        # one error list per RANSAC draw (estimator.repeats): AUC and mAP are their means
        runs = np.array(errs, dtype=np.float64).T
        auc = np.array([pose_auc(r) for r in runs])  # (draws, thresholds 5, 10, 20)
        mean_ap = np.mean([pose_map(r) for r in runs], axis=0)
        for i, t in enumerate((5, 10, 20)):
            row[f"auc@{t}"], row[f"map@{t}"] = float(auc[:, i].mean()), float(mean_ap[i])
        if len(runs) > 1:
            row["pose_repeats"] = len(runs)
            row["auc@10_std"] = float(auc[:, 1].std())
    return row


#: config keys that differ between the shards of one evaluation
_PER_SHARD = ("shard", "output_dir", "progress", "merge", "hydra", "visualize", "plots", "cache_dir")


def _shard_settings(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A shard's config flattened to ``a.b`` keys, without those that may differ per shard."""
    out: dict[str, Any] = {}
    for k, v in config.items():
        if not prefix and k in _PER_SHARD:
            continue
        if isinstance(v, dict):
            out.update(_shard_settings(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def merge_shard_results(docs: list[dict[str, Any]]) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any]]:
    """The per-pair rows of the ``results.json`` of ``evaluate shard=i/n`` runs, joined in pair order.

    A failed estimate's pose error, written as null, is read back as infinite, so
    :func:`summarize` of the joined rows equals that of one unsharded run.

    Args:
        docs: the parsed ``results.json`` of the shards ``0/n ... n-1/n`` (in any order).

    Returns:
        ``({pruner: [row, ...]}, {"dataset", "pairs", "shards"})``.

    Raises:
        ValueError: shards of different evaluations (dataset, pruners, shard count), a shard
            missing or given twice, or a file that is not a shard's result.
    """
    if not docs:
        raise ValueError("merge needs the results.json of at least one shard")
    shards = [d.get("shard") for d in docs]
    if any(s is None for s in shards):
        raise ValueError("merge takes results of evaluate shard=i/n runs; one has no shard")
    counts = {int(n) for _, n in shards}
    if len(counts) != 1:
        raise ValueError(f"the shards split the pairs differently: {sorted({f'{i}/{n}' for i, n in shards})}")
    (n,) = counts
    missing, twice = partition_gaps([int(i) for i, _ in shards], n)
    if missing or twice:
        raise ValueError(f"shards of {n}: missing {missing}, given twice {twice}")
    for key in ("dataset",):
        vals = {d[key] for d in docs}
        if len(vals) != 1:
            raise ValueError(f"the shards evaluated different {key}s: {sorted(vals)}")
    pruners = [list(d["results"]) for d in docs]
    if any(p != pruners[0] for p in pruners):
        raise ValueError(f"the shards ran different pruners: {pruners}")
    settings = [_shard_settings(d.get("config") or {}) for d in docs]
    for d, s in zip(docs[1:], settings[1:]):
        diff = sorted(k for k in set(s) | set(settings[0]) if s.get(k) != settings[0].get(k))
        if diff:
            shown = "; ".join(f"{k}: {settings[0].get(k)!r} vs {s.get(k)!r}" for k in diff[:5])
            raise ValueError(
                f"shard {d['shard'][0]}/{n} ran with other settings than shard {docs[0]['shard'][0]}/{n} "
                f"({shown}): merge only shards of one evaluation"
            )
    rows: dict[str, list[dict[str, Any]]] = {}
    for name in pruners[0]:
        joined = [r for d in docs for r in d["results"][name]["per_pair"]]
        for r in joined:
            if "pose_err" in r and r["pose_err"] is None:
                r["pose_err"] = float("inf")
        rows[name] = sorted(joined, key=lambda r: r.get("index") or 0)
    info = {"dataset": docs[0]["dataset"], "pairs": sum(d["pairs"] for d in docs), "shards": n}
    return rows, info


def markdown_table(summary: dict[str, dict[str, Any]]) -> str:
    """Rows pruners, columns metrics (the paper's layout)."""
    order = (
        "auc@5",
        "auc@10",
        "auc@20",
        "map@5",
        "map@10",
        "map@20",
        "precision",
        "recall",
        "f1",
        "kept",
        "time_ms",
        "empty_pairs",
    )
    cols = [c for c in order if any(c in s for s in summary.values())]
    lines = ["| pruner | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, s in summary.items():
        cells = [
            (
                f"{s[c]:.1f}"
                if c in ("kept", "time_ms")
                else f"{s[c]:d}"
                if c == "empty_pairs"
                else f"{s[c]:.3f}"
            )
            if c in s
            else ("0" if c == "empty_pairs" else "n/a")
            for c in cols
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_pose_accuracy(results: dict[str, list[float]], path: Path, max_deg: float = 30.0) -> None:
    """Accuracy (fraction of pairs with pose error below the threshold) against the threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ths = np.linspace(0, max_deg, 121)
    fig, ax = plt.subplots(figsize=(5, 4))
    for name, errs in results.items():
        e = np.asarray(errs)
        ax.plot(ths, [(e < t).mean() for t in ths], label=name)
    ax.set_xlabel("pose error threshold (deg)")
    ax.set_ylabel("accuracy")
    ax.set_xlim(0, max_deg)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def finite_json(v: Any) -> Any:
    """Strict JSON: a failed estimate's infinite pose error is written as null."""
    if isinstance(v, dict):
        return {k: finite_json(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [finite_json(x) for x in v]
    if isinstance(v, float | np.floating) and not math.isfinite(float(v)):
        return None
    return v


def json_default(v: Any) -> Any:
    """``json.dumps``' fallback: NumPy scalars as Python numbers, anything else as its string."""
    if isinstance(v, np.generic):
        return v.item()
    return str(v)
