"""Evaluate the shipped weights on every real set of ``../shared/data`` (``nox -s eval_weights``).

Runs ``python -m lmc_kornia.evaluate`` (through :func:`lmc_kornia.evaluate.evaluate`) on each set
with the baselines and the three named weights, writes ``docs/weights_eval.json`` and the one
table of ``docs/weights_eval.md`` (rows pruners, one column group per set), and prints it.

Sets and inputs:

- ``nerf_fox_a``, ``kitti_odometry_00_first5``: ``pairs_file=`` (OpenCV SIFT 2000 + NN, computed
  and cached here), pose AUC with RANSAC (SUN3D preset) and P/R/F1 against the GT epipolar geometry;
- ``rs_mismatch_sift``, ``retina_mismatch_surf``, ``dtu_mismatch_sift``: ``data=mismatch``, F1
  against the benchmark labels (positions only: no descriptors, so ``ratio``/``mutual``/LMCNet-F
  do not apply); ``rs_mismatch_sift_1.5``: RS's clean ``<id>_1.5.mat`` sets (72-99 % inliers);
- ``ua_detrac_MVI_20011`` and DAVIS ``motocross-jump``: caches of ``python -m lmc_kornia.prepare``
  (``source=detrac`` / ``source=davis``), foreground F1 (background-to-background ignored).
  ``motocross-jump`` is the DAVIS sequence not used for training textures.

Usage::

    python benchmarks/eval_weights.py --data ../shared/data --prepared outputs/prepared --out docs
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

import lmc_kornia
from lmc_kornia.cli.evaluate import evaluate
from lmc_kornia.cli.prepare import prepare
from lmc_kornia.model.weights import known_weights

CONF = Path(lmc_kornia.__file__).parent / "conf"
WEIGHTS = {
    "pose-v1": "lmcnet pose-v1",
    "pose-sift-v1": "lmcnet-F pose-sift-v1",
    "dynamic-v1": "lmcnet dynamic-v1",
    "pose-v2": "lmcnet pose-v2",
    "pose-sift-v2": "lmcnet-F pose-sift-v2",
}
POSE = ["pose-v1", "pose-v2"]
POSE_SIFT = ["pose-sift-v1", "pose-sift-v2"]


def _run(name: str, overrides: list[str], out: Path, reuse: bool = False) -> dict[str, Any]:
    done = out / name / "results.json"
    if reuse and done.is_file():  # a finished run of an earlier invocation
        res = json.loads(done.read_text())["results"]
        return {p: {k: v for k, v in r.items() if k != "per_pair"} for p, r in res.items()}
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("eval", overrides=[*overrides, f"output_dir={out / name}", "progress=false"])
    return evaluate(cfg)


def _prepared(cfg: list[str]) -> None:
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        prepare(compose("prepare", overrides=[*cfg, "progress=false"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--prepared", default="outputs/prepared")
    ap.add_argument("--out", default="docs")
    ap.add_argument("--runs", default="outputs/eval_weights")
    ap.add_argument("--max-pairs", type=int, default=None)
    ap.add_argument("--reuse", action="store_true", help="read finished runs in --runs, do not redo them")
    args = ap.parse_args()
    data, prep, runs = Path(args.data), Path(args.prepared), Path(args.runs)
    prep.mkdir(parents=True, exist_ok=True)
    detrac, davis = prep / "detrac_eval.h5", prep / "davis_motocross.h5"
    _prepared(["source=detrac", f"root={data / 'ua_detrac_MVI_20011'}", f"output={detrac}"])
    _prepared(
        ["source=davis", f"root={data / 'davis2016_subset'}", "sequences=[motocross-jump]", f"output={davis}"]
    )
    limit = [f"max_pairs={args.max_pairs}"] if args.max_pairs else []
    base = ["pruners=[none,ratio,mutual,adalam,ransac_only,lmf]", *limit]
    no_desc = ["pruners=[none,adalam,ransac_only,lmf]", *limit]
    sets: dict[str, tuple[list[str], list[str], list[str]]] = {}
    for name, folder in (("nerf_fox_a", "nerf_fox_a"), ("kitti_00", "kitti_odometry_00_first5")):
        inp = [
            f"pairs_file={data / folder / 'pairs_with_gt.txt'}",
            f"image_dir={data / folder}",
            f"cache_dir={runs / 'cache'}",
        ]
        sets[name] = (inp, base, [*POSE, *POSE_SIFT])
    for name in ("rs_mismatch_sift", "retina_mismatch_surf", "dtu_mismatch_sift"):
        inp = ["data=mismatch", f"data.root={data / name}"]
        sets[name] = (inp, no_desc, [*POSE, "dynamic-v1"])
    inp = ["data=mismatch", f"data.root={data / 'rs_mismatch_sift'}", "data.variant=small"]
    sets["rs_mismatch_sift_1.5"] = (inp, no_desc, [*POSE, "dynamic-v1"])
    for name, path in (("ua_detrac_MVI_20011", detrac), ("davis_motocross", davis)):
        inp = ["data=detrac", f"data.test={path}", "data.features=true"]
        sets[name] = (inp, base, ["dynamic-v1", *POSE, *POSE_SIFT])
    known = set(known_weights())
    missing = sorted({w for _, _, ws in sets.values() for w in ws} - known)
    if missing:
        print(f"not shipped (left out): {missing}")
    table: dict[str, dict[str, dict[str, float]]] = {}
    for name, (inp, pruners, weights) in sets.items():
        res = dict(_run(name, [*inp, *pruners, f"name={name}"], runs, args.reuse))
        for w in (w for w in weights if w in known):
            r = _run(
                f"{name}_{w}",
                [*inp, "pruners=[lmcnet]", f"checkpoint={w}", f"name={name}", *limit],
                runs,
                args.reuse,
            )
            res[WEIGHTS[w]] = r["lmcnet"]
        table[name] = res
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "weights_eval.json").write_text(json.dumps(table, indent=2, default=str))
    md = render(table)
    (out / "weights_eval.md").write_text(md)
    print(md)


def render(table: dict[str, dict[str, dict[str, float]]]) -> str:
    """One markdown table: rows pruners, per set AUC@10 (pose sets) or F1 (label sets)."""
    rows = sorted({p for res in table.values() for p in res}, key=_order)
    head = ["pruner"]
    for name, res in table.items():
        first = next(iter(res.values()))
        head += (
            [f"{name} AUC@5", f"{name} AUC@10", f"{name} AUC@20", f"{name} F1"]
            if "auc@10" in first
            else [f"{name} F1"]
        )
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for p in rows:
        cells = [p]
        for _, res in table.items():
            first = next(iter(res.values()))
            keys = ("auc@5", "auc@10", "auc@20", "f1") if "auc@10" in first else ("f1",)
            cells += [f"{res[p][k]:.3f}" if p in res and k in res[p] else "n/a" for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _order(p: str) -> tuple[int, str]:
    known = ["none", "ratio", "mutual", "gms", "adalam", "ransac_only", "lmf"]
    return (known.index(p), p) if p in known else (len(known), p)


if __name__ == "__main__":
    main()
