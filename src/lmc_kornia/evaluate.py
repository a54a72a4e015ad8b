"""``python -m lmc_kornia.evaluate`` (or ``lmc-eval``): compare pruners on the same matches.

This first version evaluates on pairs from a DataModule (the synthetic generator by default,
or ``data=mismatch data.root=...`` for labelled putative sets) with exact ground truth. For each
pruner (``none``, ``oracle`` = the labels, ``lmf``, ``lmcnet``) it reports
precision, recall and F1 of the kept matches against the labels, and the relative-pose AUC
of OpenCV's RANSAC essential matrix (``cv2.findEssentialMat`` on normalised coordinates,
threshold 1e-3, confidence 0.99: the reference's SUN3D setting) on the kept matches, plus
the pruner's run time per pair. Results go to ``results.json`` in ``output_dir`` and a
markdown table is printed.

Examples::

    python -m lmc_kornia.evaluate checkpoint=outputs/train/<run>/lmc_refiner.pt
    python -m lmc_kornia.evaluate pruners=[none,lmf] data.mode=static data.val_size=50
    python -m lmc_kornia.evaluate data=mismatch data.root=../shared/data/rs_mismatch_sift \\
        pruners=[none,oracle,lmf]
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import cv2
import hydra
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from lmc_kornia.lmf import laplacian_motion_fitting
from lmc_kornia.metrics import pose_auc, pose_error_deg, pose_map
from lmc_kornia.refiner import LMCRefiner

log = logging.getLogger(__name__)

PRUNERS = ("none", "oracle", "lmf", "lmcnet")


def ransac_pose(
    x0: np.ndarray, x1: np.ndarray, threshold: float, confidence: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """``cv2.findEssentialMat`` + ``cv2.recoverPose`` on normalised coordinates; None if it fails."""
    if len(x0) < 5:
        return None
    e, inl = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=confidence, threshold=threshold)
    if e is None or e.shape != (3, 3):
        return None
    _, r, t, _ = cv2.recoverPose(e, x0, x1, np.eye(3), mask=inl)
    return r, t.ravel()


def _prf(kept: np.ndarray, labels: np.ndarray) -> tuple[float, float, float]:
    scored = labels != 0
    k, pos = kept[scored], labels[scored] > 0
    tp = float((k & pos).sum())
    p = tp / max(float(k.sum()), 1.0)
    r = tp / max(float(pos.sum()), 1.0)
    return p, r, (2 * p * r / (p + r) if p + r > 0 else 0.0)


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Run every pruner of ``cfg.pruners`` on the pairs of ``cfg.data``; write ``results.json``."""
    unknown = [p for p in cfg.pruners if p not in PRUNERS]
    if unknown:
        raise ValueError(f"unknown pruners {unknown}; known: {list(PRUNERS)}")
    refiner = None
    if "lmcnet" in cfg.pruners:
        if not cfg.checkpoint:
            raise ValueError("pruner 'lmcnet' needs checkpoint=<name or path> (e.g. a run's lmc_refiner.pt)")
        refiner = LMCRefiner.from_pretrained(cfg.checkpoint)
    dm = instantiate(cfg.data)
    if refiner is not None and getattr(dm, "normalization", refiner.normalization) != refiner.normalization:
        log.warning(
            "the checkpoint expects %r coordinates but data gives %r; lmcnet results will be poor",
            refiner.normalization,
            dm.normalization,
        )
    res: dict[str, dict[str, list[float]]] = {
        p: {"precision": [], "recall": [], "f1": [], "pose_err": [], "time_ms": []} for p in cfg.pruners
    }
    for batch in dm.test_dataloader():  # held-out pairs, never used for model selection
        for i in range(batch["xs"].shape[0]):
            m = batch["mask"][i]
            xs = batch["xs"][i, m][None]
            labels = batch["labels"][i, m].numpy()
            for name in cfg.pruners:
                t0 = time.perf_counter()
                if name == "none":
                    kept = np.ones(len(labels), dtype=bool)
                elif name == "oracle":  # the labels themselves: the upper bound of any pruner
                    kept = labels > 0
                elif name == "lmf":
                    kept = laplacian_motion_fitting(xs, **cfg.lmf)["inliers"][0].numpy()
                else:
                    assert refiner is not None
                    with torch.no_grad():
                        logits = refiner.net(xs.to(next(refiner.parameters()).dtype))
                    kept = (refiner.probabilities(logits) > refiner.threshold)[0].numpy()
                res[name]["time_ms"].append(1000 * (time.perf_counter() - t0))
                p, r, f = _prf(kept, labels)
                res[name]["precision"].append(p)
                res[name]["recall"].append(r)
                res[name]["f1"].append(f)
                if bool(batch["has_pose"][i]):
                    x = xs[0].double().numpy()
                    est = ransac_pose(x[kept, :2], x[kept, 2:], cfg.ransac.threshold, cfg.ransac.confidence)
                    if est is None:
                        err = float("inf")
                    else:
                        err = float(
                            pose_error_deg(
                                torch.from_numpy(est[0])[None],
                                torch.from_numpy(est[1])[None],
                                batch["R"][i][None].double(),
                                batch["t"][i][None].double(),
                            )[0]
                        )
                    res[name]["pose_err"].append(err)
    summary: dict[str, Any] = {}
    for name, lists in res.items():
        row: dict[str, Any] = {k: float(np.mean(v)) for k, v in lists.items() if k != "pose_err" and v}
        if lists["pose_err"]:
            for t, v in zip((5, 10, 20), pose_auc(lists["pose_err"]), strict=True):
                row[f"auc@{t}"] = v
            for t, v in zip((5, 10, 20), pose_map(lists["pose_err"]), strict=True):
                row[f"map@{t}"] = v
        row["per_pair_pose_err"] = lists["pose_err"]
        summary[name] = row
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(
        json.dumps({"config": OmegaConf.to_container(cfg, resolve=True), "results": summary}, indent=2)
    )
    cols = [
        c
        for c in ("precision", "recall", "f1", "auc@5", "auc@10", "auc@20", "time_ms")
        if c in summary[cfg.pruners[0]]
    ]
    lines = ["| pruner | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, s in summary.items():
        lines.append(f"| {name} | " + " | ".join(f"{s.get(c, float('nan')):.3f}" for c in cols) + " |")
    table = "\n".join(lines)
    print(table)
    (out / "results.md").write_text(table + "\n")
    return summary


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (console script ``lmc-eval``)."""
    evaluate(cfg)


if __name__ == "__main__":
    main()
