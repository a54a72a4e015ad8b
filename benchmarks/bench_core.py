"""Benchmark of the core pipeline against the reference's way (run by ``nox -s bench``).

For each N, on the same machine in one run, median wall time of:

(a) ``laplacian_eigs`` (graph + our eigenpairs, k_e = 32);
(b) scipy ``eigsh(which='SA')`` on the same Laplacian (the reference's way; graph excluded);
(c) LMCNet forward with given eigenpairs (eval, no grad);
(d) end to end: graph + eigenpairs + network;
(e) LMF alone (k_e = 128, η = 10).

Prints one JSON document with the times (ms) and the ratios ``d / (b + c)`` (goal <= 0.6 at
N = 2000) and ``a / d`` (goal <= 0.25). Correspondences come from the synthetic generator.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import warnings
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import eigsh

from lmc_kornia import LMCNet, laplacian_eigs, laplacian_motion_fitting
from lmc_kornia.data import SyntheticConfig, sample_pair
from lmc_kornia.graph import graph_laplacian

warnings.filterwarnings("ignore", category=UserWarning)


def _time(fn: Callable[[], object], repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def _scipy_laplacian(xs: torch.Tensor) -> sp.csr_matrix:
    lap = graph_laplacian(xs, dtype=torch.float64)
    coo = lap.adj.to_sparse_coo().coalesce()
    n = xs.shape[1]
    adj = sp.csr_matrix((coo.values().numpy(), coo.indices().numpy()), shape=(n, n))
    return (sp.diags(lap.diag[0].numpy()) - adj).tocsr()


def _bench_size(net: LMCNet, n: int, repeat: int, device: str) -> dict:
    it = sample_pair(n, SyntheticConfig(n_range=(n, n)))
    xs = torch.from_numpy(it["xs"])[None].to(device)
    lap_sp = _scipy_laplacian(xs.cpu())
    vals, vecs = laplacian_eigs(xs, 32)

    def sync() -> None:
        if device == "cuda":
            torch.cuda.synchronize()

    def a() -> None:
        laplacian_eigs(xs, 32)
        sync()

    def b() -> None:
        eigsh(lap_sp, k=32, which="SA")

    def c() -> None:
        with torch.no_grad():
            net(xs, eigvals=vals, eigvecs=vecs)
        sync()

    def d() -> None:
        with torch.no_grad():
            net(xs)
        sync()

    def e() -> None:
        laplacian_motion_fitting(xs)
        sync()

    t = {k: _time(f, repeat) for k, f in zip("abcde", (a, b, c, d, e), strict=True)}
    return {
        "N": n,
        "ms": {
            "a_laplacian_eigs": round(t["a"], 2),
            "b_scipy_eigsh": round(t["b"], 2),
            "c_net_given_eigs": round(t["c"], 2),
            "d_end_to_end": round(t["d"], 2),
            "e_lmf": round(t["e"], 2),
        },
        "ratio_d_over_b_plus_c": round(t["d"] / (t["b"] + t["c"]), 3),
        "ratio_eigs_over_d": round(t["a"] / t["d"], 3),
        "ratio_a_over_b": round(t["a"] / t["b"], 3),
    }


def bench(sizes: list[int], repeat: int, device: str) -> dict:
    torch.manual_seed(0)
    net = LMCNet().eval().to(device)
    rows = [_bench_size(net, n, repeat, device) for n in sizes]
    return {
        "benchmark": "core",
        "device": device if device == "cpu" else torch.cuda.get_device_name(),
        "torch_threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "repeat": repeat,
        "results": rows,
        "goals_at_2000": "d <= 0.6 (b + c); a <= 0.25 d",
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000, 4000, 8000])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args()
    print(json.dumps(bench(args.sizes, args.repeat, args.device), indent=2))


if __name__ == "__main__":
    main()
