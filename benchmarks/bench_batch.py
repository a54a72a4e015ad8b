"""Inference benchmark of ``LMCRefiner`` (run by ``nox -s bench``): batching, and time and memory vs N.

1. **Batched against single calls**: ``LMCRefiner`` (the shipped ``pose-v1``, eval, under
   ``torch.inference_mode``) on ``--pairs`` synthetic pairs of N matches each, once as one call
   with ``batch_indexes`` (one padded batch: one batched eigen-solve, one network forward) and
   once as that many single calls, timed in turns over ``--repeat`` rounds. Reported: median
   seconds of each, pairs/s and their ratio (goal: batched faster per pair), and the ratio of
   every round (the VM's phases change within a run; a round's two timings share one).
2. **Time and memory against N** (``--sizes``): one pair per call, in a fresh subprocess per N
   so that the peak resident memory (``ru_maxrss``) is that of the call alone: median latency
   (ms) and the peak memory above the process's footprint after importing and loading the
   weight (MB).

Prints one JSON document. Example::

    python benchmarks/bench_batch.py --pairs 16 --n 2000
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

from lmc_kornia import LMCRefiner, tune_malloc
from lmc_kornia.data import SyntheticConfig, sample_pair


def _pairs(count: int, n: int) -> list[dict]:
    """``count`` synthetic pairs with exactly ``n`` matches each, as refiner inputs (pixels, K)."""
    cfg = SyntheticConfig(n_range=(n, n))
    out = []
    for seed in range(count):
        p = sample_pair(seed, cfg)
        px = torch.from_numpy(np.asarray(p["pixels"], dtype=np.float32))
        out.append(
            {
                "keypoints0": px[:, :2],
                "keypoints1": px[:, 2:],
                "K0": torch.from_numpy(np.asarray(p["K0"], dtype=np.float32))[None],
                "K1": torch.from_numpy(np.asarray(p["K1"], dtype=np.float32))[None],
            }
        )
    return out


def _batched(pairs: list[dict]) -> dict:
    return {
        "keypoints0": torch.cat([p["keypoints0"] for p in pairs]),
        "keypoints1": torch.cat([p["keypoints1"] for p in pairs]),
        "batch_indexes": torch.cat(
            [torch.full((len(p["keypoints0"]),), i, dtype=torch.long) for i, p in enumerate(pairs)]
        ),
        "K0": torch.cat([p["K0"] for p in pairs]),
        "K1": torch.cat([p["K1"] for p in pairs]),
    }


def batched_vs_single(count: int, n: int, repeat: int, backend: str = "torch") -> dict:
    refiner = LMCRefiner.from_pretrained("pose-v1", backend=backend).eval()
    pairs = _pairs(count, n)
    batch = _batched(pairs)
    with torch.inference_mode():
        one = refiner(batch)["inlier_logits"]
        alone = torch.cat([refiner(p)["inlier_logits"] for p in pairs])
        times: dict[str, list[float]] = {"batched": [], "single": []}
        for _ in range(repeat):
            t = time.perf_counter()
            refiner(batch)
            times["batched"].append(time.perf_counter() - t)
            t = time.perf_counter()
            for p in pairs:
                refiner(p)
            times["single"].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "pairs": count,
        "n": n,
        "rounds": repeat,
        "s": {k: round(v, 4) for k, v in med.items()},
        "pairs_per_s": {k: round(count / v, 2) for k, v in med.items()},
        "batched_speedup_per_pair": round(med["single"] / med["batched"], 2),
        # the two alternate within each round, so a round's ratio sees one phase of the VM
        "speedup_per_round": [round(s / b, 2) for b, s in zip(times["batched"], times["single"])],
        "max_abs_logit_diff_batched_vs_single": float((one - alone).abs().max()),
    }


def _status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key + ":"))


def _one_size(n: int, repeat: int) -> dict:
    """Run in a subprocess: latency and peak memory of single calls at ``n``.

    Peak memory: Linux's high-water mark of the resident set (``VmHWM``), reset before the calls
    (``/proc/self/clear_refs``), minus the resident set then; elsewhere ``ru_maxrss``.
    """
    refiner = LMCRefiner.from_pretrained("pose-v1").eval()
    pair = _pairs(1, n)[0]
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        base, peak_of = _status_kb("VmRSS"), lambda: _status_kb("VmHWM")
    except OSError:
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        peak_of = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # noqa: E731
    ts = []
    with torch.inference_mode():
        for _ in range(repeat + 1):
            t = time.perf_counter()
            refiner(pair)
            ts.append(time.perf_counter() - t)
    peak = peak_of()
    return {"ms": round(1000 * statistics.median(ts[1:]), 1), "peak_mb": round((peak - base) / 1024, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--sizes", type=int, nargs="*", default=[500, 1000, 2000, 4000, 8000])
    ap.add_argument("--one-size", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument(
        "--backend", default="torch", choices=["torch", "onnxruntime"], help="of batched_vs_single"
    )
    args = ap.parse_args()
    tuned = tune_malloc()
    if args.one_size is not None:
        print(json.dumps(_one_size(args.one_size, args.repeat)))
        return
    doc: dict = {
        "host": platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "malloc_tuned": tuned,
        "backend": args.backend,
        "batched_vs_single": batched_vs_single(args.pairs, args.n, args.repeat, args.backend),
        "single_pair": {},
    }
    for n in args.sizes:
        res = subprocess.run(
            [sys.executable, __file__, "--one-size", str(n), "--repeat", str(args.repeat)],
            capture_output=True,
            text=True,
            check=True,
        )
        doc["single_pair"][str(n)] = json.loads(res.stdout.strip().splitlines()[-1])
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
