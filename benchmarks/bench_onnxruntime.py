"""The network's forward in eager PyTorch against its ONNX export in onnxruntime, one run.

The exported graph (:mod:`lmc_kornia.model.export`) takes the kNN indices and eigenpairs as
inputs, so both sides get the same graph inputs (computed once) and only the network is timed:
``pose-v2`` at N = 2000 random matches, 1 and 2 threads, median of 7 alternated rounds. Prints
one JSON line per thread count with the times, their ratio and the largest logit difference.

Usage: ``python benchmarks/bench_onnxruntime.py [--n 2000]`` (needs the ``export`` extra).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from lmc_kornia import LMCRefiner
from lmc_kornia.model.export import export_onnx, graph_inputs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    import onnxruntime as ort

    torch.manual_seed(0)
    net = LMCRefiner.from_pretrained("pose-v2").net.eval()
    xs = torch.rand(1, args.n, 4) * 2 - 1
    inputs = (xs, *graph_inputs(net, xs))
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "lmcnet.onnx")
        export_onnx(net, path, inputs)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            opts = ort.SessionOptions()
            opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
            # its pool spins after a run by default, taking a core from the eager rounds between
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            sess = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
            feed = {i.name: t.numpy() for i, t in zip(sess.get_inputs(), inputs, strict=True)}
            with torch.no_grad():
                ref = net.forward_graph(*inputs).numpy()
            diff = float(np.abs(sess.run(None, feed)[0] - ref).max())
            eager, onnx = [], []
            for _ in range(args.rounds):
                t0 = time.perf_counter()
                with torch.no_grad():
                    net.forward_graph(*inputs)
                eager.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                sess.run(None, feed)
                onnx.append(time.perf_counter() - t0)
            e, o = 1000 * float(np.median(eager)), 1000 * float(np.median(onnx))
            row = {"n": args.n, "threads": threads, "eager_ms": round(e, 1), "onnxruntime_ms": round(o, 1)}
            print(json.dumps({**row, "ratio": round(e / o, 2), "max_abs_logit_diff": diff}))


if __name__ == "__main__":
    main()
