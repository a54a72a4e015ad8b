"""End-to-end time per pair of LMCNet against kornia's AdaLAM on real pairs (run by ``nox -s bench``).

The same putatives for both (OpenCV SIFT 2000, plain nearest neighbours, with their Lowe ratios,
mutual flags, orientations and scales), the same thread count, timed in turns over ``--rounds``
rounds (median):

- ``adalam``: ``kornia.feature.adalam.AdalamFilter`` as ``evaluate``'s pruner calls it (ratios²
  as seed scores, orientations and scales, the mutual flags);
- ``lmcnet <weight>``: ``LMCRefiner.score`` end to end (normalisation, kNN graph, eigen-solve,
  network) under ``torch.inference_mode``, for each ``--weights``; ``lmcnet <weight> onnxruntime``
  the same with ``backend="onnxruntime"`` (the network in onnxruntime; ``--backends``), and
  ``... prefilter=none`` with every match scored (``--prefilters``; the default ``auto`` scores
  the mutual nearest neighbours only for weights that read the mutual flag); ``--turn-search``
  adds ``... turn search``: each weight and backend with ``turn_search=True`` (four turns of
  image 1 scored, :mod:`lmc_kornia.model.turns`).

Pairs: ``nerf_fox_a`` (its first ``--pairs`` pairs; about 20 % inliers) and the internet-photo
training scenes of ``train_scenes`` (``pt_brandenburg_gate_nerfw14``, ``vggsfm_british_museum``:
consecutive images, 5-12 % inliers). Reported at 1 and 2 threads: ms per pair of each and the
ratio LMCNet / AdaLAM of every weight, measured in one run. Prints one JSON document::

    python benchmarks/bench_adalam.py --data ../shared/data
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from lmc_kornia import LMCRefiner, tune_malloc
from lmc_kornia.twoview.features import detect
from lmc_kornia.twoview.geometry import normalize_matches
from lmc_kornia.twoview.io import read_gray, read_pairs_file
from lmc_kornia.twoview.matching import match_attributes, putatives
from lmc_kornia.twoview.pruners import AdaLAM

INTERNET = ("pt_brandenburg_gate_nerfw14", "vggsfm_british_museum")


def _record(img0: np.ndarray, img1: np.ndarray, K0: np.ndarray, K1: np.ndarray) -> dict:
    a0, a1 = detect(img0), detect(img1)
    m = match_attributes(a0, a1, "nn")
    put = putatives(a0, a1, m)
    idx = torch.from_numpy(m["idx"])
    px = put["pixels"].astype(np.float64)
    return {
        "xs": normalize_matches(px, K0, K1),
        "norm": "intrinsics",
        "pixels": px,
        "K0": K0,
        "K1": K1,
        "hw0": np.array(img0.shape[:2]),
        "hw1": np.array(img1.shape[:2]),
        "ratio": put["ratio"],
        "mutual": put["mutual"] > 0,
        "angle0": a0["angle"][idx[:, 0]].numpy(),
        "angle1": a1["angle"][idx[:, 1]].numpy(),
        "size0": a0["size"][idx[:, 0]].numpy(),
        "size1": a1["size"][idx[:, 1]].numpy(),
    }


def _sets(data: Path, pairs: int) -> dict[str, list[dict]]:
    fox = data / "nerf_fox_a"
    out = {"nerf_fox_a": []}
    for e in read_pairs_file(fox / "pairs_with_gt.txt", fox)[:pairs]:
        out["nerf_fox_a"].append(_record(read_gray(e.image0), read_gray(e.image1), e.K0, e.K1))
    out["internet_photos"] = []
    for scene in INTERNET:
        root = data / "train_scenes" / scene
        cams = json.loads((root / "cameras.json").read_text())
        names = sorted(cams)[: pairs + 1]
        for n0, n1 in zip(names[:-1], names[1:]):
            K0, K1 = (np.asarray(cams[n]["K"], dtype=np.float64) for n in (n0, n1))
            out["internet_photos"].append(
                _record(read_gray(root / "images" / n0), read_gray(root / "images" / n1), K0, K1)
            )
    return out


def _lmcnet(refiner: LMCRefiner):
    side = set(refiner.net.conf["side_info"])

    def run(rec: dict) -> None:
        px = torch.from_numpy(rec["pixels"]).float()[None]
        cues = {
            k: torch.from_numpy(np.asarray(rec[k], dtype=np.float32))[None]
            for k in ("ratio", "mutual")
            if k in side
        }
        with torch.inference_mode():
            refiner.score(
                px[..., :2],
                px[..., 2:],
                K0=torch.from_numpy(rec["K0"]),
                K1=torch.from_numpy(rec["K1"]),
                **cues,
            )

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--weights", nargs="+", default=["pose-v2", "pose-v3"])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    backends = ["torch", "onnxruntime"]
    ap.add_argument("--backends", nargs="+", default=backends, choices=backends)
    ap.add_argument("--prefilters", nargs="+", default=["auto"], choices=["auto", "none", "mutual"])
    ap.add_argument("--turn-search", action="store_true", help="add each weight with turn_search=True")
    args = ap.parse_args()
    tune_malloc()
    sets = _sets(Path(args.data), args.pairs)
    adalam = AdaLAM()
    methods = {"adalam": adalam}
    for w in args.weights:
        for backend in args.backends:
            for pre in args.prefilters:
                refiner = LMCRefiner.from_pretrained(w, backend=backend, prefilter=pre).eval()
                name = f"lmcnet {w}" + ("" if backend == "torch" else f" {backend}")
                methods[name + ("" if pre == "auto" else f" prefilter={pre}")] = _lmcnet(refiner)
            if args.turn_search:
                refiner = LMCRefiner.from_pretrained(w, backend=backend, turn_search=True).eval()
                methods[name + " turn search"] = _lmcnet(refiner)
    result: dict = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "rounds": args.rounds,
        "putatives": {k: [len(r["pixels"]) for r in v] for k, v in sets.items()},
        "results": {},
    }
    before = torch.get_num_threads()
    for threads in args.threads:
        torch.set_num_threads(threads)
        for name, recs in sets.items():
            for fn in methods.values():  # warm-up: the first call pays for lazy initialisations
                fn(recs[0])
            times: dict[str, list[float]] = {m: [] for m in methods}
            for _ in range(args.rounds):
                for m, fn in methods.items():  # in turns: a round's timings share the VM's phase
                    start = time.perf_counter()
                    for rec in recs:
                        fn(rec)
                    times[m].append((time.perf_counter() - start) / len(recs) * 1e3)
            ms = {m: statistics.median(t) for m, t in times.items()}
            result["results"][f"{name} @ {threads} thread(s)"] = {
                "ms_per_pair": {m: round(v, 1) for m, v in ms.items()},
                "ratio_to_adalam": {m: round(v / ms["adalam"], 2) for m, v in ms.items() if m != "adalam"},
            }
    torch.set_num_threads(before)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
